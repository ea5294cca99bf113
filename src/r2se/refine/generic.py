"""Refinement of any planner of the contract (the generic path of :mod:`r2se.refine.trainer`).

Same objective as r2se's generalist refinement with ``objective: dense``: for each member k and RL
scene, L = L_RL(pi_k; rewards and costs of every candidate) + alpha k KL(pi_expert || pi_k)
(masked as AlgEngine does), no sub-score BCE (a generic planner has no sub-score heads). The
rewards are read from the vocabulary score cache, so the planner's candidates must be the
vocabulary the cache was built for (any categorical planner over that vocabulary: checked on the
first batch); planners that generate their own candidates need online scoring (not built yet).

With ``out_dir`` it is a pipeline stage like :func:`r2se.refine.trainer.refine`: a checkpoint
after every epoch (resumed when its key matches: config, planner weights, RL set, data), the
gradient norm of each term once per epoch, ``adapters.safetensors`` at the end.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import torch

from r2se.adapters.generic import GenericEnsemble
from r2se.adapters.lora import adapter_view, stacked
from r2se.config import RefineConfig, from_dict, refine_key, to_dict, to_json_dict
from r2se.planner.base import Planner
from r2se.planner.checkpoint import compute_platform, read_checkpoint, save_checkpoint
from r2se.planner.features import FeatureSet
from r2se.planner.imitation import observation
from r2se.planner.losses import kl_divergence, soft_target
from r2se.refine.grpo import COST_COLS, PDMS_COL, cost, dense_loss, reference_kl
from r2se.refine.trainer import (expert_target_pdms, gradient_shares, imitation_weights, member_orders,
                                 resume_adapters)

log = logging.getLogger("r2se.refine")
FORMAT = "r2se.generic_adapters/1"


def _digest(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def refine_any(cfg: RefineConfig, planner: Planner, fs: FeatureSet, rl_index: np.ndarray, scores: np.ndarray,
               vocabulary: np.ndarray, hard_index: np.ndarray | None = None, sigma: float = 0.5,
               progress: bool = False, out_dir: str | Path | None = None, planner_path: str | Path | None = None,
               stop_after_epochs: int | None = None) -> tuple[GenericEnsemble, list[dict]]:
    """K = cfg.adapters.k LoRA members on ``planner`` (its ``adapter_targets``), trained on the RL set.

    ``scores`` [N, M, 7] is the score cache of ``fs`` over ``vocabulary`` [M, 8, 3]; ``sigma`` the
    soft imitation target's temperature (as in pretraining). ``out_dir``: checkpoint and resume
    there and write ``adapters.safetensors`` (``planner_path`` is recorded in it). Returns the
    ensemble and the history."""
    from tqdm import tqdm

    if cfg.objective != "dense":
        raise ValueError(f"refine.objective = {cfg.objective!r}: the generic path implements 'dense' only")
    torch.set_num_threads(cfg.threads)
    k = cfg.adapters.k
    ens = GenericEnsemble(planner, k, cfg.adapters.rank, cfg.adapters.seed)
    params = ens.adapter_parameters()
    torch.manual_seed(cfg.seed)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    view = adapter_view(ens.planner)
    voc = torch.as_tensor(np.asarray(vocabulary), dtype=torch.float32)
    is_hard = np.zeros(len(fs), dtype=bool)
    if hard_index is not None:
        is_hard[np.asarray(hard_index, dtype=np.int64)] = True
    w_imi = imitation_weights(expert_target_pdms(vocabulary, fs.expert, scores), is_hard, cfg)
    w_ref = np.where(is_hard & (not cfg.beta_on_hard), 0.0, 1.0).astype(np.float32)  # the trust region's mask
    rl_index = np.asarray(rl_index, dtype=np.int64)
    s_b = cfg.batch_size
    steps = int(np.ceil(len(rl_index) / s_b))
    name = type(planner).__name__

    # the candidates must be the score cache's vocabulary (rewards are read from it)
    probe = rl_index[: min(8, len(rl_index))]
    with torch.no_grad():
        cand = ens.planner(observation(fs, probe)).candidates[0]
    if cand.shape != voc.shape or not torch.allclose(cand, voc):
        raise ValueError(f"{name}: its candidates are not the score cache's vocabulary ({list(cand.shape)} vs "
                         f"{list(voc.shape)}); the generic path reads rewards from the cache (online scoring is not "
                         "built yet)")
    # the frozen prefix of every RL scene, once (when the planner offers the split)
    pre, row_of = None, None
    if ens.has_prefix:
        ens.check_prefix(observation(fs, probe))
        uniq = np.unique(rl_index)
        row_of = np.full(len(fs), -1, dtype=np.int64)
        row_of[uniq] = np.arange(len(uniq))
        pre = torch.cat([ens.prefix(observation(fs, uniq[i:i + 256])) for i in range(0, len(uniq), 256)])
        log.info("refine %s: frozen prefix %s precomputed for %d RL scenes", name, list(pre.shape[1:]), len(uniq))

    start, history = 0, []
    key = None
    if out_dir is not None:
        out_dir, start, history, key = resume_or_start(out_dir, cfg, planner, ens, fs, rl_index, hard_index, view, opt,
                                                       f"refinement of {name}", sigma=sigma)
    rl_w = w_imi[rl_index]
    log.info("refine %s: %d RL scenes, imitation kept on %d (%.0f %%), adapters on %s", name, len(rl_index),
             int(rl_w.sum()), 100 * rl_w.mean(), ens.targets)
    bar = tqdm(total=cfg.epochs * steps, initial=start * steps, desc=f"refine {name} K={k}", unit="step",
               disable=not progress)
    for epoch in range(start, cfg.epochs):
        if stop_after_epochs is not None and epoch >= stop_after_epochs:
            break
        orders = member_orders(rl_index, k, epoch, cfg)  # [K, n_rl]
        sums: dict[str, float] = {}
        shares: dict[str, float] = {}
        for step in range(steps):
            idx = orders[:, step * s_b:(step + 1) * s_b]  # [K, S]
            s = idx.shape[1]
            flat = idx.reshape(-1)
            # K + 1 blocks of S rows (the LoRA layers' member-major layout): block k >= 1 holds member k's
            # own S scenes; block 0 (the frozen planner, no adapter) repeats member 1's, for the layout only
            rows = np.concatenate([idx[0], flat])
            if pre is not None:
                with stacked(ens.planner):
                    out = ens.planner.forward_from_prefix(pre[torch.from_numpy(row_of[rows])])
            else:
                with stacked(ens.planner):
                    out = ens.planner(observation(fs, rows))
            lp_m = out.log_probs[s:]  # [K S, M] member rows
            sub = torch.from_numpy(scores[flat]).float()  # [K S, M, 7]
            rewards, costs = sub[..., PDMS_COL], cost(sub[..., list(COST_COLS)])
            temp = cfg.rl_temperature
            l_rl, st = dense_loss(lp_m, rewards, costs, cfg.w_reward, cfg.lam, temp)
            target = soft_target(voc, torch.from_numpy(fs.expert[flat]), sigma)  # [K S, M]
            l_kl = (torch.from_numpy(w_imi[flat]) * kl_divergence(target, lp_m)).mean()
            l_ref = torch.zeros(())
            if cfg.beta > 0:  # GRPO's KL to the frozen planner (outside ``stacked`` the LoRA layers are off)
                with torch.no_grad():
                    ref = (ens.planner.forward_from_prefix(pre[torch.from_numpy(row_of[flat])]) if pre is not None
                           else ens.planner(observation(fs, flat))).log_probs  # [K S, M]
                l_ref = (torch.from_numpy(w_ref[flat]) * reference_kl(lp_m, ref)).mean()
            loss = k * (l_rl + cfg.alpha_pretrain * l_kl + cfg.beta * l_ref)
            if step == 0:  # each term's share of the adapters' gradient, once per epoch
                shares = gradient_shares({"reward": k * dense_loss(lp_m, rewards, costs, cfg.w_reward, 0.0, temp)[0],
                                          "cost": k * dense_loss(lp_m, rewards, costs, 0.0, cfg.lam, temp)[0],
                                          "imitation_kl": k * cfg.alpha_pretrain * l_kl,
                                          "reference_kl": k * cfg.beta * l_ref}, params)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for n, v in {"loss": float(loss.detach()), "rl": float(l_rl.detach()), "kl": float(l_kl.detach()),
                         "reference_kl": float(l_ref.detach()),
                         "reward_mean": float(rewards.mean()), **st}.items():
                sums[n] = sums.get(n, 0.0) + v
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, reward=f"{st.get('expected_reward', float(rewards.mean())):.3f}")
        end_epoch(history, epoch, sums, steps, shares, "generic", out_dir, view, key, opt)
    bar.close()
    save_adapters(out_dir, view, cfg, history, key, ens.targets, planner_path)
    ens.planner.eval()
    return ens, history


def resume_or_start(out_dir, cfg: RefineConfig, planner: Planner, ens: GenericEnsemble, fs: FeatureSet,
                    rl_index: np.ndarray, hard_index, view, opt, what: str, **key_extra):
    """(out_dir, first epoch, history, key): the resume key of a refinement (its config, the planner's
    exact weights, the adapted modules, the RL set, the data and the hard cases, plus ``key_extra``)
    and the state of ``out_dir/last.safetensors`` when it matches (r2se.refine.trainer.resume_adapters)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = hashlib.sha256(b"".join(v.detach().numpy().tobytes() for v in planner.state_dict().values()
                                      if isinstance(v, torch.Tensor))).hexdigest()[:16]
    key = to_json_dict({"refine": refine_key(cfg), "planner": weights, "targets": ens.targets,
                        "rl": _digest(rl_index), "data": fs.fingerprint, **key_extra,
                        "hard": None if hard_index is None else _digest(np.asarray(hard_index, dtype=np.int64))})
    start, history = resume_adapters(out_dir / "last.safetensors", key, view, opt, cfg.epochs, what)
    return out_dir, start, history, key


def end_epoch(history: list[dict], epoch: int, sums: dict[str, float], steps: int, shares: dict[str, float],
              label: str, out_dir: Path | None, view, key, opt) -> None:
    """Append the epoch's record (the step means and the gradient shares) to ``history``, log it and
    write the resumable checkpoint ``last.safetensors``."""
    rec = {"epoch": epoch + 1, **{n: round(v / steps, 5) for n, v in sums.items()},
           **{n: round(v, 5) for n, v in shares.items()}}
    history.append(rec)
    log.info("refine (%s) epoch %s", label, json.dumps(rec))
    if out_dir is not None:
        save_checkpoint(out_dir / "last.safetensors", view, {"key": key, "epoch": epoch + 1, "history": history,
                                                              "platform": compute_platform()}, opt)


def save_adapters(out_dir: Path | None, view, cfg: RefineConfig, history: list[dict], key, targets, planner_path,
                  **meta) -> None:
    """``adapters.safetensors`` in the generic adapter format, once every epoch is done."""
    if out_dir is not None and len(history) == cfg.epochs:
        save_checkpoint(out_dir / "adapters.safetensors", view,
                        {"adapter_format": FORMAT, "key": key, "epoch": cfg.epochs, "history": history,
                         "refine": to_dict(cfg), "targets": list(targets), "planner": str(planner_path or ""),
                         "platform": compute_platform(), **meta})


def load_generic_ensemble(planner: Planner, adapters_path: str | Path) -> tuple[GenericEnsemble, dict]:
    """The refined ensemble of a planner from an ``adapters.safetensors`` written by :func:`refine_any`."""
    from r2se.planner.checkpoint import CheckpointError

    sd, _, meta = read_checkpoint(adapters_path)
    if meta.get("adapter_format") != FORMAT:
        raise CheckpointError(f"{adapters_path}: not a generic-planner adapter file (adapter_format {meta.get('adapter_format')!r})")
    cfg = from_dict(RefineConfig, meta["refine"], f"{adapters_path}: metadata refine")
    ens = GenericEnsemble(planner, cfg.adapters.k, cfg.adapters.rank, cfg.adapters.seed, tuple(meta["targets"]))
    try:
        adapter_view(ens.planner).load_state_dict(sd)
    except RuntimeError as exc:
        raise CheckpointError(f"{adapters_path}: adapters do not fit this planner ({' '.join(str(exc).split())[:200]})") \
            from None
    return ens.eval(), meta
