r"""Refinement of the diffusion generalist: GRPO over its own sampled plans, scored online.

The paper: for a diffusion policy "the RL objective is used to optimize the conditional guidance",
with pi_theta(y^0 | z) = int p(y^T) prod_i pi_theta(y^{i-1} | y^i, z). Here, per member k and RL
scene, G stochastic chains (:meth:`DiffusionGeneralist.sample_chain_from`, DDIM with eta) give
G x A plans y_ga (one per anchor a and draw g), their logits and their chain log-probabilities
log pi_k(y_ga | z) (a sum of Gaussian step densities). Plans are scored by the PDM scorer in log
replay (``scorer``, e.g. :class:`r2se.eval.online.OnlineScorer`): R = PDMS, C = the cost of
r2se.refine.grpo. Draw 0 is scored for every mode; draws 1 .. G-1 only for the member's T
likeliest modes (``plan_modes``; scoring is most of the step's time, and the modes a member is
unlikely to play matter least).

Two terms, as DiffusionDriveV2 splits them:

* the choice among the modes, dense over the A anchors as for the vocabulary planner, with each
  mode's reward the mean over its scored draws:
  L_mode = - sum_a softmax(logits)_a A_a,
  A_a = w_reward (Rbar_a - mean Rbar) / (std Rbar + eps) - lam (Cbar_a - mean Cbar)
* the plans themselves, GRPO within each of the T anchors (intra-anchor: the G draws of one mode
  form the group, so the advantage says which perturbation of *this* mode scored better, not which
  mode is better; across modes the advantage is mostly the anchor's, and pushing a mode's plan
  towards its own random draw because the mode is good is noise):
  L_plan = - mean_{a in T, g} A_ga s^2 log pi_k(y_ga | z)   (on-policy: IS = 1),
  A_ga = w_reward (R_ga - mean_g R_.a) / (std_g R_.a + eps) - lam (C_ga - mean_g C_.a)

    L = K (L_mode + w_plan L_plan + alpha mean_b w_b L_imitation,b)

``s`` is the largest step std of the chain: the score function of a Gaussian step is
(y - mean) / std^2, so scaling by s^2 keeps L_plan's gradient O(1) against L_mode's (a positive
constant: the same ascent direction). L_imitation is DiffusionDrive's own loss (focal on the
anchor nearest the expert + L1 to the expert), kept with AlgEngine's masks (off on hard cases and
where the vocabulary entry nearest the expert scores <= ``imitation_min_pdms``).

The encoder is frozen and not adapted: its output is computed once per RL scene, and only the
denoiser (adapters on its output heads) runs per member and step, K + 1 blocks in one pass (the
LoRA layers' member-major layout; block 0 is the frozen planner, unused).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Iterable, Protocol

import numpy as np
import torch

from r2se.adapters.generic import GenericEnsemble
from r2se.adapters.lora import adapter_view, stacked
from r2se.config import RefineConfig
from r2se.planner.features import FeatureSet
from r2se.planner.imitation import observation
from r2se.refine.generic import end_epoch, resume_or_start, save_adapters
from r2se.refine.grpo import COST_COLS, PDMS_COL, cost, dense_loss, grpo_loss
from r2se.refine.trainer import expert_target_pdms, gradient_shares, imitation_weights, member_orders

log = logging.getLogger("r2se.refine")


class PlanScorer(Protocol):
    """What refinement needs of a scorer (r2se.eval.online.OnlineScorer is one; refinement itself
    knows nothing of the simulator): scores [B, A, 7] in the score cache's columns of plans
    [B, A, 8, 3], row b in the scene ``tokens[b]``."""

    def score_batch(self, tokens: Iterable[str], plans: np.ndarray) -> np.ndarray: ...


def chain_scale(planner, eta: float) -> float:
    """s: the largest std of the sampling chain's Gaussian steps (normalised plan units)."""
    from r2se.planner.diffusion import ddim_timesteps

    dc = planner.cfg.diffusion
    ts = ddim_timesteps(dc.start_t, dc.steps) + [0]
    a = planner.abar.double()
    stds = [eta * float(((1 - a[n]) / (1 - a[t]) * (1 - a[t] / a[n])).sqrt()) for t, n in zip(ts[:-1], ts[1:])]
    return max(stds)


def encode_all(planner, fs: FeatureSet, idx: np.ndarray, batch: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens [n, T, d], ego [n, d]) of the scenes ``idx``, no grad."""
    toks, egos = [], []
    with torch.no_grad():
        for s in range(0, len(idx), batch):
            t, e, _ = planner.encode(observation(fs, idx[s:s + batch]))
            toks.append(t)
            egos.append(e)
    return torch.cat(toks), torch.cat(egos)


def refine_diffusion(cfg: RefineConfig, planner, fs: FeatureSet, rl_index: np.ndarray, scorer: PlanScorer,
                     vocabulary: np.ndarray, mask_scores: np.ndarray, hard_index: np.ndarray | None = None,
                     progress: bool = False, out_dir: str | Path | None = None, planner_path: str | Path | None = None,
                     stop_after_epochs: int | None = None) -> tuple[GenericEnsemble, list[dict]]:
    """K LoRA members on the diffusion planner's output heads, trained on the RL set by the objective above.

    ``scorer`` scores the RL scenes' plans online; ``vocabulary`` [M, 8, 3] and ``mask_scores``
    [N, M, 7] (the vocabulary score cache of ``fs``) give the imitation mask. ``out_dir``: checkpoint
    and resume there (after every epoch; the key holds the config, the planner's weights, the RL set
    and the data) and write ``adapters.safetensors`` (the generic adapter format)."""
    from tqdm import tqdm

    from r2se.config import ConfigError

    if cfg.objective != "dense":
        raise ConfigError(f"refine.objective = {cfg.objective!r}: the diffusion planner's refinement implements "
                          "'dense' only (the mode term over every mode; the plan term samples its own chains)")
    if cfg.device != "cpu":
        raise ConfigError(f"refine.device = {cfg.device!r}: the diffusion planner's refinement runs on the CPU "
                          "(its plans are scored on the CPU at every step); use refine.device=cpu")
    if cfg.beta > 0:  # validated for the vocabulary planners only (docs/refinement.md)
        log.warning("refine.beta = %g: the diffusion planner's refinement has no trust region yet; it runs "
                    "without the KL to the generalist", cfg.beta)
        cfg = replace(cfg, beta=0.0, beta_on_hard=True)
    torch.set_num_threads(cfg.threads)
    k, s_b = cfg.adapters.k, cfg.batch_size
    ens = GenericEnsemble(planner, k, cfg.adapters.rank, cfg.adapters.seed)
    params = ens.adapter_parameters()
    torch.manual_seed(cfg.seed)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    view = adapter_view(ens.planner)
    is_hard = np.zeros(len(fs), dtype=bool)
    if hard_index is not None:
        is_hard[np.asarray(hard_index, dtype=np.int64)] = True
    w_imi = imitation_weights(expert_target_pdms(vocabulary, fs.expert, mask_scores), is_hard, cfg)
    rl_index = np.asarray(rl_index, dtype=np.int64)
    steps = int(np.ceil(len(rl_index) / s_b))
    scale2 = chain_scale(planner, cfg.diffusion.eta) ** 2
    g_n = cfg.diffusion.samples
    uniq = np.unique(rl_index)
    row_of = np.full(len(fs), -1, dtype=np.int64)
    row_of[uniq] = np.arange(len(uniq))
    tok_all, ego_all = encode_all(ens.planner, fs, uniq)
    log.info("refine diffusion: encoder output %s precomputed for %d RL scenes", list(tok_all.shape[1:]), len(uniq))

    start, history, key = 0, [], None
    if out_dir is not None:
        out_dir, start, history, key = resume_or_start(out_dir, cfg, planner, ens, fs, rl_index, hard_index, view, opt,
                                                       "refinement of the diffusion planner", objective="diffusion")
    rl_w = w_imi[rl_index]
    log.info("refine diffusion: %d RL scenes, imitation kept on %d (%.0f %%), adapters on %s, eta %.2f", len(rl_index),
             int(rl_w.sum()), 100 * rl_w.mean(), ens.targets, cfg.diffusion.eta)
    bar = tqdm(total=cfg.epochs * steps, initial=start * steps, desc=f"refine diffusion K={k}", unit="step",
               disable=not progress)
    for epoch in range(start, cfg.epochs):
        if stop_after_epochs is not None and epoch >= stop_after_epochs:
            break
        orders = member_orders(rl_index, k, epoch, cfg)  # [K, n_rl]
        sums: dict[str, float] = {}
        shares: dict[str, float] = {}
        for step in range(steps):
            # the noise of this step's chains and imitation draws: fixed by (seed, epoch, step), so a resumed
            # run draws what an uninterrupted one does
            gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + epoch * 10_007 + step)
            idx = orders[:, step * s_b:(step + 1) * s_b]  # [K, S]
            s = idx.shape[1]
            flat = idx.reshape(-1)
            blocks = np.concatenate([idx[0], flat])  # K + 1 blocks of S scenes (block 0: the frozen planner)
            rows = torch.from_numpy(row_of[np.repeat(blocks, g_n)])  # each scene G times: K + 1 blocks of S G rows
            with stacked(ens.planner):
                plans, logits, logp = ens.planner.sample_chain_from(tok_all[rows], ego_all[rows], gen,
                                                                    cfg.diffusion.eta)
                b_rows = torch.from_numpy(row_of[blocks])
                w_rows = torch.cat([torch.zeros(s), torch.from_numpy(w_imi[flat])])
                imi = ens.planner.imitation_from(tok_all[b_rows], ego_all[b_rows], torch.from_numpy(fs.expert[blocks]),
                                                 gen, weights=w_rows).aux["imitation_loss"] * (k + 1) / k
            m0 = s * g_n  # member rows [K S G, A, ...] after block 0
            a_n = logits.shape[1]
            plans_m = plans[m0:].detach().reshape(-1, g_n, a_n, *plans.shape[2:])  # [K S, G, A, 8, 3]
            logp_m = logp[m0:].reshape(-1, g_n, a_n)  # [K S, G, A]
            lsm = torch.log_softmax(logits[m0:], dim=1)  # [K S G, A]
            # draw 0: every mode scored (the mode term); draws 1 .. G-1: only the member's T likeliest modes
            t_n = min(cfg.diffusion.plan_modes, a_n)
            sel = lsm.detach().reshape(-1, g_n, a_n)[:, 0].topk(t_n, dim=1).indices  # [K S, T]
            ar = torch.arange(len(sel))[:, None]
            # [K S, G-1, T, 8, 3]: the selected modes of draws 1 .. G-1
            extra = plans_m[:, 1:][ar[:, None], torch.arange(g_n - 1)[None, :, None], sel[:, None]]
            todo = torch.cat([plans_m[:, 0], extra.flatten(1, 2)], dim=1)  # [K S, A + (G-1) T, 8, 3]
            sc = torch.from_numpy(scorer.score_batch([str(fs.tokens[i]) for i in flat], todo.double().numpy()))
            r_all, c_all = sc[..., PDMS_COL].float(), cost(sc[..., list(COST_COLS)].float())
            r0, c0 = r_all[:, :a_n], c_all[:, :a_n]  # [K S, A]
            r_grp = torch.cat([r0[ar, sel][:, None], r_all[:, a_n:].reshape(-1, g_n - 1, t_n)], dim=1)  # [K S, G, T]
            c_grp = torch.cat([c0[ar, sel][:, None], c_all[:, a_n:].reshape(-1, g_n - 1, t_n)], dim=1)
            lp_grp = logp_m[ar[:, None], torch.arange(g_n)[None, :, None], sel[:, None]]  # [K S, G, T]
            # each mode's reward for the mode term: the mean of its scored draws
            r_bar, c_bar = r0.clone(), c0.clone()
            r_bar[ar, sel], c_bar[ar, sel] = r_grp.mean(1), c_grp.mean(1)
            r_bar, c_bar = r_bar.repeat_interleave(g_n, 0), c_bar.repeat_interleave(g_n, 0)  # [K S G, A]

            def plan_term(w_reward: float, lam: float):  # intra-anchor GRPO: groups [K S T, G]
                lp = (scale2 * lp_grp).transpose(1, 2).reshape(-1, g_n)
                return grpo_loss(lp, lp.detach(), r_grp.transpose(1, 2).reshape(-1, g_n),
                                 c_grp.transpose(1, 2).reshape(-1, g_n), w_reward, lam, is_clip=float("inf"))

            l_mode, st = dense_loss(lsm, r_bar, c_bar, cfg.w_reward, cfg.lam)
            l_plan, st2 = plan_term(cfg.w_reward, cfg.lam)
            loss = k * (l_mode + cfg.diffusion.w_plan * l_plan + cfg.alpha_pretrain * imi)
            if step == 0:  # each term's share of the adapters' gradient, once per epoch
                shares = gradient_shares({
                    "reward": k * (dense_loss(lsm, r_bar, c_bar, cfg.w_reward, 0.0)[0]
                                   + cfg.diffusion.w_plan * plan_term(cfg.w_reward, 0.0)[0]),
                    "cost": k * (dense_loss(lsm, r_bar, c_bar, 0.0, cfg.lam)[0]
                                 + cfg.diffusion.w_plan * plan_term(0.0, cfg.lam)[0]),
                    "imitation": k * cfg.alpha_pretrain * imi}, params)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for n, v in {"loss": float(loss.detach()), "mode": float(l_mode.detach()), "plan": float(l_plan.detach()),
                         "imitation": float(imi.detach()), "reward_mean": float(r0.mean()),
                         "reward_best": float(r_bar.max(1).values.mean()), **st,
                         "zero_var_frac": st2["zero_var_frac"]}.items():
                sums[n] = sums.get(n, 0.0) + v
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, reward=f"{float(r0.mean()):.3f}")
        end_epoch(history, epoch, sums, steps, shares, "diffusion", out_dir, view, key, opt)
    bar.close()
    save_adapters(out_dir, view, cfg, history, key, ens.targets, planner_path, objective="diffusion")
    ens.planner.eval()
    return ens, history


def members_plans(ens: GenericEnsemble, fs: FeatureSet, batch: int = 128) -> dict[str, np.ndarray]:
    """Per scene of ``fs``: the generalist's plan, the specialist's plan and U, in eval mode (deterministic).

    The generalist (block 0) plays its most likely mode. The specialist takes the mode a* of the
    ensemble's mean policy over the A modes (modes are aligned across members: one per anchor) and
    plays the members' mean plan of that mode. U is the members' disagreement on the mode policy
    (:func:`r2se.expansion.uncertainty.ensemble_uncertainty`), as for the vocabulary planner."""
    from r2se.adapters.ensemble import ensemble_mean
    from r2se.expansion.uncertainty import ensemble_uncertainty

    from r2se.planner.device import module_device

    gp, sp, gc, sc, u = [], [], [], [], []
    ens.planner.eval()
    dev = module_device(ens.planner)  # the ensemble's device (the run's pretraining device); results on the CPU
    with torch.no_grad():
        for s0 in range(0, len(fs), batch):
            idx = np.arange(s0, min(s0 + batch, len(fs)))
            b = len(idx)
            lp, cand = ens.member_plans(observation(fs, idx).to(dev))  # [K + 1, B, A], [K + 1, B, A, 8, 3]
            lp, cand = lp.cpu(), cand.cpu()
            g = lp[0].argmax(1)
            a = ensemble_mean(lp[1:]).argmax(1)
            ar = torch.arange(b)
            gp.append(cand[0, ar, g].double().numpy())
            sp.append(cand[1:, ar, a].mean(0).double().numpy())
            gc.append(g.numpy())
            sc.append(a.numpy())
            u.append(ensemble_uncertainty(lp[1:].exp()).double().numpy())
    return {"generalist_plan": np.concatenate(gp), "specialist_plan": np.concatenate(sp),
            "generalist_choice": np.concatenate(gc), "specialist_choice": np.concatenate(sc),
            "uncertainty": np.concatenate(u)}
