"""Ensemble disagreement (Eq. 17): U = sum_m (1/K) sum_k (pi_k,m - pi_mean,m)^2.

The statistic: the variance across the K members of each candidate's probability, summed over
the M candidates (the squared distance of the members' distributions to their mean). U is 0 when
all members agree and at most 1 - 1/K (one-hot members that all disagree).
"""

from __future__ import annotations

from torch import Tensor


def ensemble_uncertainty(member_probs: Tensor) -> Tensor:
    """U [B] from member probabilities [K, B, M]."""
    mean = member_probs.mean(dim=0, keepdim=True)
    return ((member_probs - mean) ** 2).mean(dim=0).sum(dim=-1)
