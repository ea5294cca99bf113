"""Self-aware expansion (Eq. 16, Algorithm 2): per scene, the specialist or the generalist.

    use_specialist = P_tail(U) > sigma    (specialist_when = "cdf_above", the paper's Eq. 16)
                   = P_tail(U) <= sigma   (specialist_when = "cdf_below", the reverse, for the ablation)

with U the ensemble disagreement (Eq. 17) and P_tail the CDF of the tail model fitted on the
hard cases' U. ``decide`` is pure; :class:`R2SEPlanner` applies it inside one batched forward.
"""

from __future__ import annotations

import numpy as np
import torch

from r2se.adapters.ensemble import AdapterEnsemble, ensemble_mean
from r2se.config import GateConfig
from r2se.expansion.gpd import TailModel
from r2se.expansion.uncertainty import ensemble_uncertainty
from r2se.planner.base import Observation, Planner, PlannerOutput


def decide(p_tail: np.ndarray, sigma: float, specialist_when: str = "cdf_above") -> np.ndarray:
    """Boolean [B]: True where the specialist plans."""
    p_tail = np.asarray(p_tail)
    if specialist_when == "cdf_above":
        return p_tail > sigma
    if specialist_when == "cdf_below":
        return p_tail <= sigma
    raise ValueError(f"specialist_when = {specialist_when!r}: 'cdf_above' or 'cdf_below'")


def sigma_sweep(p_tail: np.ndarray, pdms_specialist: np.ndarray, pdms_generalist: np.ndarray,
                grid: tuple[float, ...], specialist_when: str = "cdf_above") -> list[dict]:
    """Per sigma of ``grid``: the mean PDMS of the gated plan, the specialist's share and the forget
    rate (the share of scenes whose gated PDMS is below the generalist's); arrays [N]."""
    out = []
    for sigma in sorted(set(float(x) for x in grid)):
        use = decide(p_tail, sigma, specialist_when)
        pd = np.where(use, pdms_specialist, pdms_generalist)
        out.append({"sigma": sigma, "PDMS": float(pd.mean()), "specialist_share": float(use.mean()),
                    "forget": float(np.mean(pd < np.asarray(pdms_generalist) - 1e-9))})
    return out


def choose_sigma(sweep: list[dict], forget_budget: float | None = None) -> float:
    """The sigma with the best PDMS; among ties the largest (the fewest specialist plans). With a
    ``forget_budget``, only the sigmas whose forget rate is <= the budget compete; if none is, the
    one that forgets least (then the best PDMS, then the largest sigma)."""
    rows = sweep
    if forget_budget is not None:
        rows = [r for r in sweep if r["forget"] <= forget_budget + 1e-12]
        if not rows:
            least = min(r["forget"] for r in sweep)
            rows = [r for r in sweep if r["forget"] <= least + 1e-12]
    best = max(r["PDMS"] for r in rows)
    return max(r["sigma"] for r in rows if r["PDMS"] >= best - 1e-12)


def gate_grid(grid: tuple[float, ...], forget_budget: float | None, specialist_when: str = "cdf_above") -> tuple:
    """The sigmas the gate chooses among: ``grid``, plus 1.0 (the gate closed: the generalist everywhere)
    when a forgetting budget may need it and the specialist plays above sigma."""
    if forget_budget is not None and specialist_when == "cdf_above":
        return tuple(sorted(set(grid) | {1.0}))
    return tuple(grid)


class R2SEPlanner(Planner):
    """Generalist + K-member specialist + tail-calibrated gate (ID 0); ``ensemble`` is an
    :class:`AdapterEnsemble` or, for any other planner, a :class:`r2se.adapters.generic.GenericEnsemble`."""

    name = "r2se"

    def __init__(self, ensemble: AdapterEnsemble, tail: TailModel, cfg: GateConfig = GateConfig()):
        super().__init__()
        self.ensemble, self.tail, self.cfg = ensemble, tail, cfg

    def forward(self, obs: Observation) -> PlannerOutput:
        base = self.ensemble.generalist if hasattr(self.ensemble, "generalist") else self.ensemble.planner
        if getattr(base, "own_plans", False):  # the members' own plans: the specialist plays their mean plan
            lp, cands = self.ensemble.member_plans(obs)  # [K + 1, B, A], [K + 1, B, A, 8, 3]
        else:
            lp, cands = self.ensemble.members(obs)[0], None  # [K + 1, B, M]
        spec = ensemble_mean(lp[1:])
        u = ensemble_uncertainty(lp[1:].exp())  # [B]
        p = self.tail.cdf(u.detach().double().numpy())
        use = torch.from_numpy(decide(p, self.cfg.sigma, self.cfg.specialist_when))
        log_probs = torch.where(use[:, None], spec, lp[0])
        if cands is None:
            cand = base.vocabulary.expand(obs.batch_size, -1, -1, -1)
        else:
            cand = torch.where(use[:, None, None, None], cands[1:].mean(0), cands[0])
        return PlannerOutput(cand, log_probs, {"uncertainty": u, "p_tail": torch.from_numpy(p).float(),
                                               "use_specialist": use.float()})
