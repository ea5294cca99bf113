"""GRPO-style objective of R2SE (Eq. 11) as pure functions.

For each scene a group of G candidates y_g is sampled from the member's old policy pi_old; each
gets the reward R_g = PDMS(y_g) and the cost C_g = sum_{m in NC, DAC, EP, TTC, C} (1 - F^m(y_g))
from non-reactive log replay (the score cache). With the importance weight
IS_g = pi_new(y_g) / pi_old(y_g):

    A_g  = w_reward (R_g - mean_G R) / (std_G R + eps)   -  lam (C_g - mean_G C)
    L_RL = - mean_{scenes, g} IS_g A_g

``dense_loss`` is the same objective with the group made of *all* M vocabulary candidates and the
expectation taken exactly instead of by sampling (the paper: "GRPO enables dense optimization over
all candidate policies"; AlgEngine's RL head also weights every vocabulary entry). With the
importance weight taken against the frozen generalist pi_gen, as the paper writes it
(IS = pi_{theta + Delta theta} / pi_theta), and candidates distributed as the generalist's policy,

    E_{y ~ pi_gen}[ IS(y) A(y) ] = sum_m pi_gen,m (pi_m / pi_gen,m) A_m = sum_m pi_m A_m

so the dense loss L_RL = - mean_scenes sum_m pi_m A_m needs no ratio and no clip, and its
gradient is the exact policy gradient sum_m A_m grad pi_m. The planner acts by the argmax of pi, not
by a draw from it, and pi is diffuse (on the mined hard cases the generalist's largest candidate
probability has median 0.10): E_pi[A] can rise while the argmax stays on a failing plan. With
``temperature`` T < 1 the expectation is taken under pi_T = softmax(log pi / T) instead, which tends
to the argmax's advantage as T -> 0 (``refine.rl_temperature``). A_m is standardised over the M
candidates of the scene (uniform weights); a scene whose candidates all score alike (e.g. every
candidate is perfect) gives no gradient.

``target_loss`` ("dense_target") is the same objective with the KL to the generalist kept
(GRPO's beta term, here tau): its optimum pi* = pi_gen exp(A / tau) / Z is known in closed form
over the M candidates, and the member is fitted to it by cross-entropy (as AWR / MPO do). Its
gradient pi - pi* moves probability to good candidates that the generalist rates unlikely, which
the exact policy gradient (proportional to pi) barely does.

``reference_kl`` is GRPO's beta term with the frozen generalist as the reference policy:
KL(pi_k || pi_gen) = sum_m pi_m (log pi_m - log pi_gen,m), exact over the M candidates (TRL estimates
it per sampled completion). Weighted by ``refine.beta`` it is a trust region that keeps the member
near the generalist where the reward does not pay for a change.

Group statistics as TRL's GRPO (unbiased std over the G rewards); a group whose rewards are all
equal has zero reward advantage (and counts in the logged "zero-variance" fraction). The cost is
centred within the group so that it acts as a constraint on the relative choice, not a uniform
push-down of every sampled candidate. Clipping (PPO) is omitted as in the paper; IS is bounded by
``is_clip`` for numerical safety.
"""

from __future__ import annotations

import torch
from torch import Tensor

# score-cache columns: NC, DAC, DDC, TTC, EP, C, PDMS
PDMS_COL = 6
COST_COLS = (0, 1, 4, 3, 5)  # NC, DAC, EP, TTC, C


def group_advantages(rewards: Tensor, eps: float = 1e-4) -> Tensor:
    """(R - mean) / (std + eps) per group, rewards [S, G] -> [S, G] (unbiased std, as TRL)."""
    mean = rewards.mean(dim=1, keepdim=True)
    std = rewards.std(dim=1, keepdim=True)
    return (rewards - mean) / (std + eps)


def cost(subscores: Tensor) -> Tensor:
    """C = sum of the shortfalls (1 - F^m) over NC, DAC, EP, TTC, C; subscores [..., 5] -> [...]."""
    return (1.0 - subscores).sum(dim=-1)


def advantages(rewards: Tensor, costs: Tensor, w_reward: float, lam: float) -> Tensor:
    """A = w_reward (R - mean R) / (std R + eps) - lam (C - mean C) over the group axis 1: [S, G] -> [S, G]."""
    return w_reward * group_advantages(rewards) - lam * (costs - costs.mean(dim=1, keepdim=True))


def sharpen(log_probs: Tensor, temperature: float) -> Tensor:
    """log softmax(log pi / T) over the candidate axis 1: [S, M] -> [S, M]. T = 1 is pi itself; T -> 0
    puts all mass on the argmax, the plan the planner acts with."""
    return log_probs if temperature == 1 else torch.log_softmax(log_probs / temperature, dim=1)


def dense_loss(log_probs: Tensor, rewards: Tensor, costs: Tensor, w_reward: float = 1.0,
               lam: float = 0.5, temperature: float = 1.0) -> tuple[Tensor, dict[str, float]]:
    """L_RL = - mean_S sum_M pi_T A for a member's log-probs [S, M] and every candidate's rewards and costs [S, M],
    with pi_T = softmax(log pi / T) (``sharpen``). Its gradient in the logits is -(1/T) pi_T,j (A_j - sum pi_T A).
    The logged ``expected_reward`` is taken under pi_T too."""
    p = sharpen(log_probs, temperature).exp()
    adv = advantages(rewards, costs, w_reward, lam).detach()
    loss = -(p * adv).sum(dim=1).mean()
    stats = {"expected_reward": float((p.detach() * rewards).sum(1).mean()),
             "zero_var_frac": float((rewards.std(dim=1) < 1e-6).float().mean())}
    return loss, stats


def target_loss(log_probs: Tensor, log_probs_gen: Tensor, rewards: Tensor, costs: Tensor, w_reward: float = 1.0,
                lam: float = 0.5, tau: float = 1.0) -> tuple[Tensor, dict[str, float]]:
    """Cross-entropy of the member's log-probs [S, M] to the KL-regularised optimum
    pi* = softmax(log pi_gen + A / tau) over all M candidates (the closed-form maximiser of
    E_pi[A] - tau KL(pi || pi_gen)); gradient in the logits: pi - pi*."""
    adv = advantages(rewards, costs, w_reward, lam).detach()
    target = torch.softmax(log_probs_gen.detach() + adv / tau, dim=1)
    loss = -(target * log_probs).sum(dim=1).mean()
    p = log_probs.detach().exp()
    stats = {"expected_reward": float((p * rewards).sum(1).mean()),
             "target_reward": float((target * rewards).sum(1).mean()),
             "zero_var_frac": float((rewards.std(dim=1) < 1e-6).float().mean())}
    return loss, stats


def mixed_loss(log_probs: Tensor, log_probs_gen: Tensor, rewards: Tensor, costs: Tensor, target_mask: Tensor,
               w_reward: float = 1.0, lam: float = 0.5, temperature: float = 1.0, tau: float = 1.0) -> Tensor:
    """Per scene, :func:`dense_loss`'s term - sum_M pi_T A where ``target_mask`` [S] is False and :func:`target_loss`'s
    cross-entropy to pi* = softmax(log pi_gen + A / tau) where it is True; the mean over the S scenes. The dense term's
    gradient reaches only the plans pi_T already weighs, the target's reaches every plan with a high advantage, also
    the rare good plans that the generalist all but rules out (online hard cases, docs/closedloop.md)."""
    p = sharpen(log_probs, temperature).exp()
    adv = advantages(rewards, costs, w_reward, lam).detach()
    dense = -(p * adv).sum(dim=1)
    target = torch.softmax(log_probs_gen.detach() + adv / tau, dim=1)
    return torch.where(target_mask, -(target * log_probs).sum(dim=1), dense).mean()


def reference_kl(log_probs: Tensor, log_probs_ref: Tensor) -> Tensor:
    """KL(pi || pi_ref) per scene [S] for log-probs [S, M] over the same M candidates (pi_ref is not trained)."""
    return (log_probs.exp() * (log_probs - log_probs_ref.detach())).sum(dim=1)


def grpo_loss(logp_new: Tensor, logp_old: Tensor, rewards: Tensor, costs: Tensor, w_reward: float = 1.0,
              lam: float = 0.5, is_clip: float = 5.0) -> tuple[Tensor, dict[str, float]]:
    """L_RL for log-probs [S, G] of the sampled candidates under the new and the old policy."""
    ratio = torch.exp(logp_new - logp_old.detach()).clamp(max=is_clip)  # IS [S, G]
    adv = advantages(rewards, costs, w_reward, lam)
    loss = -(ratio * adv.detach()).mean()
    stats = {"is_mean": float(ratio.detach().mean()), "is_max": float(ratio.detach().max()),
             "is_min": float(ratio.detach().min()),
             "zero_var_frac": float((rewards.std(dim=1) < 1e-6).float().mean())}
    return loss, stats
