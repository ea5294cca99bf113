"""Ensemble disagreement (Eq. 17): U = sum_m (1/K) sum_k (pi_k,m - pi_mean,m)^2; the plan doubt D; the
specialist's preference margin.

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


def predicted_pdms(subscore_logits: Tensor) -> Tensor:
    """PDMS predicted by a sub-score head, NC DAC (5 TTC + 2 C + 5 EP) / 12 with each sub-score its
    sigmoid probability; logits [..., 5] in the head's order NC, DAC, TTC, C, EP -> [...]."""
    p = subscore_logits.sigmoid()
    return p[..., 0] * p[..., 1] * (5 * p[..., 2] + 2 * p[..., 3] + 5 * p[..., 4]) / 12


def plan_doubt(member_subscore_logits: Tensor, choice: Tensor) -> Tensor:
    """D [B] = 1 - the members' mean predicted PDMS of candidate ``choice`` [B] (the generalist's plan), from
    member sub-score logits [K, B, M, 5]: large where the specialist judges that plan poor."""
    k, _, _, c = member_subscore_logits.shape
    idx = choice.long()[None, :, None, None].expand(k, -1, 1, c)  # [K, B, 1, 5]
    chosen = member_subscore_logits.gather(2, idx).squeeze(2)  # [K, B, 5] the logits of that one candidate
    return 1.0 - predicted_pdms(chosen).mean(dim=0)


def rank_under(log_probs: Tensor, choice: Tensor) -> Tensor:
    """1-based rank [B] of candidate ``choice`` [B] under ``log_probs`` [B, M] (1: its argmax; ties count
    for the chosen candidate, so a candidate tied with the top is rank 1)."""
    chosen = log_probs.gather(1, choice.long()[:, None])  # [B, 1]
    return (log_probs > chosen).sum(dim=1) + 1


def top_margin(log_probs: Tensor) -> Tensor:
    """[B] log-probability of the top candidate minus that of the second (nats; 0 for a tie)."""
    top2 = log_probs.topk(2, dim=1).values  # [B, 2]
    return top2[:, 0] - top2[:, 1]


def preference_margin(log_probs: Tensor, choice: Tensor, other: Tensor) -> Tensor:
    """[B] log_probs[choice] - log_probs[other] (nats) from ``log_probs`` [B, M] and candidate indices [B]: with
    the members' mean policy, the plan it picks and the generalist's plan, how much more the specialist prefers
    its own plan (>= 0; 0 where the two plans are the same)."""
    return (log_probs.gather(1, choice.long()[:, None]) - log_probs.gather(1, other.long()[:, None])).squeeze(1)
