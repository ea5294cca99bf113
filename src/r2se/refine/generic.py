"""Refinement of any planner of the contract (the generic path of :mod:`r2se.refine.trainer`).

Same objective as r2se's generalist refinement with ``objective: dense``: for each member k and RL
scene, L = L_RL(pi_k; rewards and costs of every candidate) + alpha k KL(pi_expert || pi_k)
(masked as AlgEngine does), no sub-score BCE (a generic planner has no sub-score heads). The
rewards are read from the vocabulary score cache, so the planner's candidates must be the
vocabulary the cache was built for (any categorical planner over that vocabulary: checked on the
first batch); planners that generate their own candidates need online scoring (not built yet).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from r2se.adapters.generic import GenericEnsemble
from r2se.adapters.lora import stacked
from r2se.config import RefineConfig
from r2se.planner.base import Planner
from r2se.planner.features import FeatureSet
from r2se.planner.imitation import observation
from r2se.planner.losses import kl_divergence, soft_target
from r2se.refine.grpo import COST_COLS, PDMS_COL, cost, dense_loss
from r2se.refine.trainer import imitation_weights, member_orders

log = logging.getLogger("r2se.refine")


def refine_any(cfg: RefineConfig, planner: Planner, fs: FeatureSet, rl_index: np.ndarray, scores: np.ndarray,
               vocabulary: np.ndarray, hard_index: np.ndarray | None = None, sigma: float = 0.5,
               progress: bool = False) -> tuple[GenericEnsemble, list[dict]]:
    """K = cfg.adapters.k LoRA members on ``planner`` (its ``adapter_targets``), trained on the RL set.

    ``scores`` [N, M, 7] is the score cache of ``fs`` over ``vocabulary`` [M, 8, 3]; ``sigma`` the
    soft imitation target's temperature (as in pretraining). Returns the ensemble and the history."""
    from tqdm import tqdm

    if cfg.objective != "dense":
        raise ValueError(f"refine.objective = {cfg.objective!r}: the generic path implements 'dense' only")
    torch.set_num_threads(cfg.threads)
    k = cfg.adapters.k
    ens = GenericEnsemble(planner, k, cfg.adapters.rank, cfg.adapters.seed)
    params = ens.adapter_parameters()
    torch.manual_seed(cfg.seed)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    voc = torch.as_tensor(np.asarray(vocabulary), dtype=torch.float32)
    near = ((np.asarray(vocabulary)[None] - fs.expert[:, None]) ** 2).sum(axis=(2, 3)).argmin(axis=1)
    is_hard = np.zeros(len(fs), dtype=bool)
    if hard_index is not None:
        is_hard[np.asarray(hard_index, dtype=np.int64)] = True
    w_imi = imitation_weights(scores[np.arange(len(fs)), near, PDMS_COL], is_hard, cfg)
    rl_index = np.asarray(rl_index)
    s_b = cfg.batch_size
    steps = int(np.ceil(len(rl_index) / s_b))
    history: list[dict] = []
    checked = False
    bar = tqdm(total=cfg.epochs * steps, desc=f"refine {type(planner).__name__} K={k}", disable=not progress)
    for epoch in range(cfg.epochs):
        orders = member_orders(rl_index, k, epoch, cfg)  # [K, n_rl]
        sums: dict[str, float] = {}
        for step in range(steps):
            idx = orders[:, step * s_b:(step + 1) * s_b]  # [K, S]
            s = idx.shape[1]
            flat = idx.reshape(-1)
            # K + 1 blocks of S rows (the LoRA layers' member-major layout): block k >= 1 holds member k's
            # own S scenes; block 0 (the frozen planner, no adapter) repeats member 1's, for the layout only
            obs = observation(fs, np.concatenate([idx[0], flat]))
            with stacked(ens.planner):
                out = ens.planner(obs)
            if not checked:
                cand = out.candidates[0]
                if cand.shape != voc.shape or not torch.allclose(cand, voc):
                    raise ValueError(f"{type(planner).__name__}: its candidates are not the score cache's vocabulary "
                                     f"({list(cand.shape)} vs {list(voc.shape)}); the generic path reads rewards "
                                     "from the cache (online scoring is not built yet)")
                checked = True
            lp_m = out.log_probs[s:]  # [K S, M] member rows
            sub = torch.from_numpy(scores[flat]).float()  # [K S, M, 7]
            l_rl, st = dense_loss(lp_m, sub[..., PDMS_COL], cost(sub[..., list(COST_COLS)]), cfg.w_reward, cfg.lam)
            target = soft_target(voc, torch.from_numpy(fs.expert[flat]), sigma)  # [K S, M]
            l_kl = (torch.from_numpy(w_imi[flat]) * kl_divergence(target, lp_m)).mean()
            loss = k * (l_rl + cfg.alpha_pretrain * l_kl)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for n, v in {"loss": float(loss.detach()), "rl": float(l_rl.detach()), "kl": float(l_kl.detach()),
                         **st}.items():
                sums[n] = sums.get(n, 0.0) + v
            bar.update(1)
        rec = {"epoch": epoch + 1, **{n: round(v / steps, 5) for n, v in sums.items()}}
        history.append(rec)
        log.info("refine (generic) epoch %s", rec)
    bar.close()
    ens.planner.eval()
    return ens, history

