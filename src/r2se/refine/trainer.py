"""Stage 3: reinforced refinement of the K adapter members on the RL set (Algorithm 1, step 4).

Every step, each member k takes its own batch of S RL scenes (its own bootstrap resample and
order) and reads the rewards and costs of its candidates from the score cache: with
``objective = "dense"`` all M vocabulary candidates, in the exact expectation under the member's
policy (one gradient step per batch); with "sampled", G candidates drawn from its current policy
(``torch.Generator`` seeded by (seed, epoch, step)) and ``inner_steps`` gradient steps of

    L = L_RL (GRPO, :mod:`r2se.refine.grpo`) + alpha_pretrain * (m_imi KL(pi_exp || pi_k) + w_subscore sub-score BCE)
        + beta * m_ref KL(pi_k || pi_gen)

on its adapters only. m_imi is AlgEngine's imitation mask (``imitation_weights``): off on the hard
cases and where the imitation target itself fails; m_ref keeps GRPO's KL to the frozen generalist
off the hard cases when ``beta_on_hard`` is false. Once per epoch the gradient norm of each term
(reward, cost, imitation KL, sub-score BCE) is logged, so the history shows what drives the update. The generalist (encoder, heads, base weights) is frozen; the perception
loss has no gradient with respect to planning-head adapters and is therefore not recomputed.
One batched head pass evaluates all members. Checkpoint after every epoch (resumable).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path

import numpy as np
import torch

from r2se.adapters.ensemble import AdapterEnsemble
from r2se.adapters.lora import adapter_view, stacked
from r2se.config import ConfigError, PretrainConfig, RefineConfig, from_dict, refine_key, to_dict, to_json_dict
from r2se.planner.checkpoint import compute_platform, optimizer_state, read_checkpoint, same_kernels, save_checkpoint
from r2se.planner.device import module_device
from r2se.planner.features import FeatureSet
from r2se.planner.imitation import load_planner, observation
from r2se.planner.losses import CACHE_TO_HEADS, kl_divergence, soft_target, subscore_loss
from r2se.planner.model import Generalist
from r2se.refine.grpo import COST_COLS, PDMS_COL, cost, dense_loss, grpo_loss, mixed_loss, reference_kl, target_loss

log = logging.getLogger("r2se.refine")


def member_orders(rl_index: np.ndarray, k: int, epoch: int, cfg: RefineConfig) -> np.ndarray:
    """Scene order [K, len(rl)] of every member in ``epoch``: a fixed bootstrap resample per member
    (if ``bootstrap``), shuffled per epoch; deterministic in (seed, member, epoch)."""
    out = []
    for m in range(k):
        base = rl_index
        if cfg.bootstrap:
            base = np.random.default_rng([cfg.seed, m, 7]).choice(rl_index, size=len(rl_index), replace=True)
        out.append(np.random.default_rng([cfg.seed, m, epoch]).permutation(base))
    return np.stack(out)


def precompute(generalist: Generalist, fs: FeatureSet, idx: np.ndarray, batch: int = 128):
    """(tokens [n, T, d], ego [n, d], head prefix [n, M, d] or None) of the scenes ``idx``, no grad,
    on the generalist's device."""
    toks, egos, qs = [], [], []
    dev = module_device(generalist)
    with torch.no_grad():
        for s in range(0, len(idx), batch):
            t, e, _ = generalist.encode(observation(fs, idx[s:s + batch]).to(dev))
            q = generalist.plan_prefix(t, e)
            toks.append(t)
            egos.append(e)
            qs.append(q)
    return torch.cat(toks), torch.cat(egos), (None if qs[0] is None else torch.cat(qs))


def _adapter_module(ens: AdapterEnsemble) -> torch.nn.Module:
    return adapter_view(ens.generalist)


def imitation_weights(expert_nearest_pdms: np.ndarray, is_hard: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """Per-scene weight [N] of the imitation KL (AlgEngine's masks): 0 on hard cases unless
    ``imitation_on_hard``, 0 where the imitation target (the vocabulary entry nearest the expert)
    scores <= ``imitation_min_pdms`` (with the threshold 0 nothing is masked), else 1."""
    w = np.ones(len(expert_nearest_pdms), dtype=np.float32)
    if cfg.imitation_min_pdms > 0:
        w[np.asarray(expert_nearest_pdms) <= cfg.imitation_min_pdms] = 0.0
    if not cfg.imitation_on_hard:
        w[np.asarray(is_hard, dtype=bool)] = 0.0
    return w


def expert_target_pdms(vocabulary: np.ndarray, expert: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """PDMS [N] of each scene's imitation target: the vocabulary entry [M, 8, 3] nearest its expert plan
    [N, 8, 3], read from the score cache [N, M, 7] (what ``imitation_weights`` masks on)."""
    near = ((np.asarray(vocabulary)[None] - expert[:, None]) ** 2).sum(axis=(2, 3)).argmin(axis=1)  # [N]
    return scores[np.arange(len(expert)), near, PDMS_COL]


def resume_adapters(last: Path, key, view: torch.nn.Module, opt: torch.optim.Optimizer, epochs: int,
                    what: str = "refinement") -> tuple[int, list]:
    """(start epoch, history) from ``last`` when its key matches (adapters and optimizer restored), else
    (0, []); a damaged checkpoint means starting over, with a warning."""
    if not last.exists():
        return 0, []
    meta: dict = {}
    try:
        sd, optim_t, meta = read_checkpoint(last)
    except ValueError as exc:  # a damaged resume checkpoint: start over rather than stop
        log.warning("cannot resume from %s (%s): starting from scratch", last, exc)
    if meta.get("key") != key:
        return 0, []
    view.load_state_dict(sd)
    opt.load_state_dict(optimizer_state(optim_t, meta["optim_param_groups"]))
    start = int(meta["epoch"])
    log.info("resuming %s at epoch %d/%d", what, start, epochs)
    if not same_kernels(meta.get("platform"), compute_platform()):
        log.warning("%s was written on another compute platform: the resumed adapters will not be "
                    "bit-identical to an uninterrupted run", last)
    return start, list(meta["history"])


def gradient_shares(terms: dict[str, torch.Tensor], params: list[torch.Tensor]) -> dict[str, float]:
    """The global gradient norm of each loss term over ``params`` (one backward per term; the graph is kept)."""
    out = {}
    for name, t in terms.items():
        if not t.requires_grad:
            out[f"gradnorm_{name}"] = 0.0
            continue
        gs = torch.autograd.grad(t, params, retain_graph=True, allow_unused=True)
        out[f"gradnorm_{name}"] = float(torch.sqrt(sum((g.detach() ** 2).sum() for g in gs if g is not None)))
    return out


def refine(cfg: RefineConfig, generalist_path: str | Path, fs: FeatureSet, rl_index: np.ndarray, scores: np.ndarray,
           out_dir: str | Path, progress: bool = True, stop_after_epochs: int | None = None,
           tensorboard: bool = True, hard_index: np.ndarray | None = None,
           target_index: np.ndarray | None = None) -> AdapterEnsemble:
    """Train the adapters; ``scores`` [N, M, 7] aligned with ``fs``; writes ``adapters.safetensors``.

    ``hard_index``: which scenes are the mined hard cases (for ``imitation_on_hard``). ``target_index`` (with
    ``objective: dense`` only): scenes whose RL term is the target objective's cross-entropy to the KL-regularised
    optimum (``refine.tau``) instead of the dense term (:func:`r2se.refine.grpo.mixed_loss`; the online hard cases
    with ``r2se refine --online --online-objective target``). A checkpoint of
    any other planner (``ego_mlp``, ``module:Class``) is refined by the generic path."""
    from tqdm import tqdm

    from r2se.planner.device import autocast, resolve_device
    from r2se.planner.distributed import rank_device, world_from_env

    dev = resolve_device(cfg.device)
    world = world_from_env(dev)  # under torchrun: each process takes its part of every member's batch
    dev = rank_device(dev, world)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    generalist, gmeta = load_planner(generalist_path)
    pcfg = from_dict(PretrainConfig, gmeta["config"])
    if target_index is not None and (cfg.objective != "dense" or not isinstance(generalist, Generalist)):
        raise ConfigError("refine: a target objective on some scenes (target_index) needs refine.objective=dense "
                          "and r2se's generalist")
    if not isinstance(generalist, Generalist):  # any other planner: the generic path (r2se.refine.generic)
        from r2se.refine.generic import refine_any

        if world.distributed or dev.type != "cpu":
            raise ConfigError("refinement of a planner other than r2se's generalist runs in one process on the "
                              "CPU; start it without torchrun and with refine.device=cpu")
        return refine_any(cfg, generalist, fs, rl_index, scores, generalist.vocabulary.numpy(), hard_index, pcfg.sigma,
                          progress, out_dir=out_dir, planner_path=generalist_path,
                          stop_after_epochs=stop_after_epochs)[0]
    ens = AdapterEnsemble(generalist, cfg.adapters).to(dev)  # the generalist and its adapters on the device
    params = ens.adapter_parameters()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    view = _adapter_module(ens)
    k, s_b, g_n = cfg.adapters.k, cfg.batch_size, cfg.group_size
    steps = math.ceil(len(rl_index) / s_b)
    if world.distributed and min(s_b, len(rl_index) - (steps - 1) * s_b) < world.size:
        raise ConfigError(f"refine: {world.size} processes need at least {world.size} RL scenes in every batch "
                          f"(batch_size {s_b}, {len(rl_index)} RL scenes); use fewer processes")
    # what a resumable checkpoint must match, as it reads back from JSON: the config, the generalist's
    # exact weights (a retrained generalist, e.g. on another CPU, invalidates the adapters), the RL set, the data
    key = to_json_dict({"refine": refine_key(cfg),
                        "generalist": hashlib.sha256(Path(generalist_path).read_bytes()).hexdigest()[:16],
                        "rl": hashlib.sha256(np.asarray(rl_index, dtype=np.int64).tobytes()).hexdigest()[:16],
                        "data": fs.fingerprint,
                        "hard": None if hard_index is None else hashlib.sha256(
                            np.asarray(hard_index, dtype=np.int64).tobytes()).hexdigest()[:16],
                        **({} if target_index is None else {"target": hashlib.sha256(
                            np.asarray(target_index, dtype=np.int64).tobytes()).hexdigest()[:16]})})
    last = out_dir / "last.safetensors"
    start, history = resume_adapters(last, key, view, opt, cfg.epochs)
    writer = None
    if tensorboard and world.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "tensorboard"), purge_step=start * steps)
    vocab = generalist.vocabulary
    # the frozen part (encoder and the head up to the first adapter) never changes: compute it once
    uniq = np.unique(np.asarray(rl_index))
    row_of = np.full(len(fs), -1, dtype=np.int64)
    row_of[uniq] = np.arange(len(uniq))
    pre_tokens, pre_ego, pre_q = precompute(generalist, fs, uniq)
    pre_lp_gen = None
    is_target = np.zeros(len(fs), dtype=bool)  # scenes whose RL term is the target objective's (target_index)
    if target_index is not None:
        is_target[np.asarray(target_index, dtype=np.int64)] = True
    if cfg.objective == "dense_target" or cfg.beta > 0 or is_target.any():  # the generalist's own policy on the RL scenes
        # (outside ``stacked`` the LoRA layers are the generalist alone, also after a resume)
        with torch.no_grad():
            pre_lp_gen = torch.cat([generalist.plan_suffix(None if pre_q is None else pre_q[i:i + 256],
                                                           pre_tokens[i:i + 256], pre_ego[i:i + 256])[0]
                                    for i in range(0, len(uniq), 256)])
    w_sc = torch.tensor(pcfg.w_subscores, device=dev)
    # imitation masks: the PDMS of each scene's imitation target (the vocabulary entry nearest the expert)
    is_hard = np.zeros(len(fs), dtype=bool)
    if hard_index is not None:
        is_hard[np.asarray(hard_index, dtype=np.int64)] = True
    w_imi = imitation_weights(expert_target_pdms(vocab.numpy(), fs.expert, scores), is_hard, cfg)  # [N]
    rl_w = w_imi[np.asarray(rl_index)]
    w_ref = np.ones(len(fs), dtype=np.float32)  # the trust region's mask: off the hard cases unless beta_on_hard
    if not cfg.beta_on_hard:
        w_ref[is_hard] = 0.0
    log.info("refine: %d RL scenes, imitation kept on %d (%.0f %%)", len(rl_index), int(rl_w.sum()), 100 * rl_w.mean())
    inner_steps = 1 if cfg.objective != "sampled" else cfg.inner_steps  # no sampling: one step per batch
    bar = tqdm(total=cfg.epochs * steps, initial=start * steps, desc=f"refine K={k}", unit="step",
               disable=not progress or not world.main)
    for epoch in range(start, cfg.epochs):
        if stop_after_epochs is not None and epoch >= stop_after_epochs:
            break
        orders = member_orders(np.asarray(rl_index), k, epoch, cfg)  # [K, n_rl]
        sums: dict[str, float] = {}
        shares_epoch: dict[str, float] = {}
        for step in range(steps):
            idx_all = orders[:, step * s_b:(step + 1) * s_b]  # [K, S] every member's batch
            idx = idx_all[:, world.rank::world.size]  # [K, S'] this process's part (all of it in one process)
            s = idx.shape[1]
            share = s / idx_all.shape[1]
            flat = idx.reshape(-1)
            rows = torch.from_numpy(row_of[flat]).to(dev)
            tokens, ego = pre_tokens[rows], pre_ego[rows]  # [K S, T, d], [K S, d]
            q = None if pre_q is None else pre_q[rows]  # [K S, M, d]
            tokens, ego = torch.cat([tokens[:s], tokens]), torch.cat([ego[:s], ego])  # block 0: layout only
            q = None if q is None else torch.cat([q[:s], q])
            gen = torch.Generator().manual_seed(int(np.random.default_rng([cfg.seed, epoch, step]).integers(2 ** 62)))
            expert = torch.from_numpy(fs.expert[flat]).to(dev)
            target = soft_target(vocab, expert, pcfg.sigma)  # [K S, M]
            sc_t = torch.from_numpy(scores[flat][..., list(CACHE_TO_HEADS)]).float().to(dev)  # [K S, M, 5]
            kl_w = torch.from_numpy(w_imi[flat]).to(dev)  # [K S] imitation mask
            cand = logp_old = None
            shares: dict[str, float] = {}
            for inner in range(inner_steps):
                with stacked(generalist), autocast(dev, cfg.amp):
                    lp, heads = generalist.plan_suffix(q, tokens, ego, members=1)  # [(K+1) S, M]
                lp_m = lp[s:]  # [K S, M] member rows
                if cfg.objective == "dense":  # every cached candidate, exact expectation under the member
                    sub = torch.from_numpy(scores[flat]).float().to(dev)  # [K S, M, 7]
                    rewards, costs = sub[..., PDMS_COL], cost(sub[..., list(COST_COLS)])  # [K S, M]

                    mask_t = torch.from_numpy(is_target[flat]).to(dev) if is_target[flat].any() else None

                    def rl_terms(w_r, lam_):
                        loss_rl, st_rl = dense_loss(lp_m, rewards, costs, w_r, lam_, cfg.rl_temperature)
                        if mask_t is not None:  # the target_index scenes take the target objective's term instead
                            loss_rl = mixed_loss(lp_m, pre_lp_gen[rows], rewards, costs, mask_t, w_r, lam_,
                                                 cfg.rl_temperature, cfg.tau)
                        return loss_rl, st_rl
                elif cfg.objective == "dense_target":
                    sub = torch.from_numpy(scores[flat]).float().to(dev)  # [K S, M, 7]
                    rewards, costs = sub[..., PDMS_COL], cost(sub[..., list(COST_COLS)])  # [K S, M]
                    lp_gen = pre_lp_gen[rows]  # [K S, M]

                    def rl_terms(w_r, lam_):
                        return target_loss(lp_m, lp_gen, rewards, costs, w_r, lam_, cfg.tau)
                else:
                    if cand is None:
                        # [K S, G], drawn on the CPU (the seeded generator lives there)
                        cand = torch.multinomial(lp_m.detach().exp().cpu(), g_n, replacement=True, generator=gen)
                        sub = torch.from_numpy(np.take_along_axis(scores[flat], cand.numpy()[..., None], 1)).float()
                        cand, sub = cand.to(dev), sub.to(dev)
                        logp_old = torch.gather(lp_m, 1, cand).detach()
                        rewards = sub[..., PDMS_COL]  # [K S, G]
                        costs = cost(sub[..., list(COST_COLS)])
                    logp_new = torch.gather(lp_m, 1, cand)

                    def rl_terms(w_r, lam_):
                        return grpo_loss(logp_new, logp_old, rewards, costs, w_r, lam_, cfg.is_clip)
                l_rl, st = rl_terms(cfg.w_reward, cfg.lam)
                l_rl = l_rl * k  # mean over members' scenes -> sum over members (disjoint parameters)
                imi = torch.log_softmax(heads["imi_logits"][s:], dim=1)
                l_kl = (kl_w * kl_divergence(target, imi)).mean()
                l_sc = subscore_loss(heads["subscore_logits"][s:], sc_t, w_sc) if "subscore_logits" in heads \
                    else torch.zeros(())
                # the BCE as trained (at weight 1 the product is left out: the same floats as before the weight)
                l_sc_w = l_sc if cfg.w_subscore == 1.0 else cfg.w_subscore * l_sc
                l_ref = torch.zeros(())
                if cfg.beta > 0:  # GRPO's KL to the reference policy (the frozen generalist), exact over M
                    ref_w = torch.from_numpy(w_ref[flat]).to(dev)  # [K S]
                    l_ref = (ref_w * reference_kl(lp_m, pre_lp_gen[rows])).mean()
                loss = l_rl + cfg.alpha_pretrain * k * (l_kl + l_sc_w) + cfg.beta * k * l_ref
                if step == 0 and inner == 0:  # each term's share of the adapters' gradient, once per epoch
                    shares = gradient_shares({"reward": rl_terms(cfg.w_reward, 0.0)[0] * k,
                                              "cost": rl_terms(0.0, cfg.lam)[0] * k,
                                              "imitation_kl": cfg.alpha_pretrain * k * l_kl,
                                              "subscore_bce": cfg.alpha_pretrain * k * l_sc_w,
                                              "reference_kl": cfg.beta * k * l_ref}, params)
                opt.zero_grad(set_to_none=True)
                (loss * share if world.distributed else loss).backward()
                world.sum_gradients(params)  # the gradient of the global batch mean (no-op in one process)
                opt.step()
            parts = {"loss": float(loss.detach()), "rl": float(l_rl.detach()) / k, "kl": float(l_kl.detach()),
                     "subscore_bce": float(l_sc.detach()), "reference_kl": float(l_ref.detach()),
                     "reward_mean": float(rewards.mean()),
                     **st, **{f"sample_{n}": float(sub[..., c].mean()) for n, c in
                              zip(("NC", "DAC", "DDC", "TTC", "EP", "C"), range(6))}}
            if world.distributed:  # batch means over all processes (gradient norms stay rank 0's own)
                parts = world.sum_floats({n: v * share for n, v in parts.items()})
            for n, v in parts.items():
                sums[n] = sums.get(n, 0.0) + v
            if shares:
                shares_epoch = shares
            if writer is not None:
                for n, v in parts.items():
                    writer.add_scalar(f"refine/{n}", v, epoch * steps + step)
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, reward=f"{parts.get('expected_reward', parts['reward_mean']):.3f}")
        rec = {"epoch": epoch + 1, **{n: round(v / steps, 5) for n, v in sums.items()},
               **{n: round(v, 5) for n, v in shares_epoch.items()}}
        history.append(rec)
        if world.main:
            log.info("refine epoch %s", json.dumps(rec))
            save_checkpoint(last, view, {"key": key, "epoch": epoch + 1, "history": history,
                                         "platform": compute_platform()}, opt)
        world.barrier()
    bar.close()
    if writer is not None:
        writer.close()
    if len(history) == cfg.epochs and world.main:
        save_checkpoint(out_dir / "adapters.safetensors", view,
                        {"key": key, "epoch": cfg.epochs, "history": history, "refine": to_dict(cfg),
                         "generalist": str(generalist_path), "platform": compute_platform()})
    world.barrier()
    return ens.cpu()


def load_ensemble(generalist_path: str | Path, adapters_path: str | Path):
    """The refined ensemble from a planner checkpoint and an ``adapters.safetensors``: an
    :class:`AdapterEnsemble` for r2se's generalist, a :class:`r2se.adapters.generic.GenericEnsemble`
    for any other planner. Both have ``members(obs)`` whose first item is log_probs [K + 1, B, M]."""
    sd, _, meta = read_checkpoint(adapters_path)
    if meta.get("adapter_format") == "r2se.generic_adapters/1":
        from r2se.refine.generic import load_generic_ensemble

        return load_generic_ensemble(load_planner(generalist_path)[0], adapters_path)
    cfg = from_dict(RefineConfig, meta["refine"], f"{adapters_path}: metadata refine")
    generalist, _ = load_planner(generalist_path)
    ens = AdapterEnsemble(generalist, cfg.adapters)
    _adapter_module(ens).load_state_dict(sd)
    return ens.eval(), meta
