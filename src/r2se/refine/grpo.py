"""GRPO-style objective of R2SE (Eq. 11) as pure functions.

For each scene a group of G candidates y_g is sampled from the member's old policy pi_old; each
gets the reward R_g = PDMS(y_g) and the cost C_g = sum_{m in NC, DAC, EP, TTC, C} (1 - F^m(y_g))
from non-reactive log replay (the score cache). With the importance weight
IS_g = pi_new(y_g) / pi_old(y_g):

    A_g  = w_reward (R_g - mean_G R) / (std_G R + eps)   -  lam (C_g - mean_G C)
    L_RL = - mean_{scenes, g} IS_g A_g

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


def grpo_loss(logp_new: Tensor, logp_old: Tensor, rewards: Tensor, costs: Tensor, w_reward: float = 1.0,
              lam: float = 0.5, is_clip: float = 5.0) -> tuple[Tensor, dict[str, float]]:
    """L_RL for log-probs [S, G] of the sampled candidates under the new and the old policy."""
    ratio = torch.exp(logp_new - logp_old.detach()).clamp(max=is_clip)  # IS [S, G]
    adv = w_reward * group_advantages(rewards) - lam * (costs - costs.mean(dim=1, keepdim=True))
    loss = -(ratio * adv.detach()).mean()
    stats = {"is_mean": float(ratio.detach().mean()), "is_max": float(ratio.detach().max()),
             "is_min": float(ratio.detach().min()),
             "zero_var_frac": float((rewards.std(dim=1) < 1e-6).float().mean())}
    return loss, stats
