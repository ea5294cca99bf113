"""Self-aware expansion (Eq. 16, Algorithm 2): per scene, the specialist or the generalist.

    use_specialist = P_tail(U) > sigma    (specialist_when = "cdf_above", the paper's Eq. 16)
                   = P_tail(U) <= sigma   (specialist_when = "cdf_below", the reverse, for the ablation)

with U the ensemble disagreement (Eq. 17) and P_tail the CDF of the tail model fitted on the
hard cases' U. r2se's optional second condition (``gate.doubt_grid``, not in the paper):

    ... and D > doubt_min,   D = 1 - the specialist's predicted PDMS of the generalist's own plan

(:func:`r2se.expansion.uncertainty.plan_doubt`): the specialist plays only where it also judges the
generalist's plan poor. doubt_min = 0 leaves the paper's gate (D > 0 always holds). And a third
(``gate.margin_grid``, not in the paper either):

    ... and M > margin_min,   M = log pi_spec(a_spec) - log pi_spec(a_gen)   [nats]

(:func:`r2se.expansion.uncertainty.preference_margin`): the specialist plays only where its members' mean
policy prefers its own plan clearly over the generalist's; margin_min = 0 leaves the condition out.
``decide`` is pure; :class:`R2SEPlanner` applies it inside one batched forward.
"""

from __future__ import annotations

import numpy as np
import torch

from r2se.adapters.ensemble import AdapterEnsemble, ensemble_mean
from r2se.config import GateConfig
from r2se.expansion.gpd import TailModel
from r2se.expansion.uncertainty import ensemble_uncertainty, plan_doubt, preference_margin
from r2se.planner.base import Observation, Planner, PlannerOutput


def decide(p_tail: np.ndarray, sigma: float, specialist_when: str = "cdf_above", doubt: np.ndarray | None = None,
           doubt_min: float = 0.0, margin: np.ndarray | None = None, margin_min: float = 0.0) -> np.ndarray:
    """Boolean [B]: True where the specialist plans. ``doubt`` [B] (with ``doubt_min`` > 0): also D > doubt_min;
    ``margin`` [B] (with ``margin_min`` > 0): also M > margin_min."""
    p_tail = np.asarray(p_tail)
    if specialist_when == "cdf_above":
        use = p_tail > sigma
    elif specialist_when == "cdf_below":
        use = p_tail <= sigma
    else:
        raise ValueError(f"specialist_when = {specialist_when!r}: 'cdf_above' or 'cdf_below'")
    if doubt_min > 0:
        if doubt is None:
            raise ValueError(f"decide: doubt_min = {doubt_min} needs the doubt D of every scene")
        use = use & (np.asarray(doubt) > doubt_min)
    if margin_min > 0:
        if margin is None:
            raise ValueError(f"decide: margin_min = {margin_min} needs the specialist's margin M of every scene")
        use = use & (np.asarray(margin) > margin_min)
    return use


def sigma_sweep(p_tail: np.ndarray, pdms_specialist: np.ndarray, pdms_generalist: np.ndarray,
                grid: tuple[float, ...], specialist_when: str = "cdf_above", doubt: np.ndarray | None = None,
                doubt_grid: tuple[float, ...] = (0.0,), margin: np.ndarray | None = None,
                margin_grid: tuple[float, ...] = (0.0,)) -> list[dict]:
    """Per sigma of ``grid`` (per doubt_min of ``doubt_grid``, given ``doubt`` [N], and per margin_min of
    ``margin_grid``, given ``margin`` [N]): the mean PDMS of the gated plan, the specialist's share and the
    forget rate (the share of scenes whose gated PDMS is below the generalist's); arrays [N]. Rows carry
    "sigma", "doubt_min", "margin_min", "PDMS", "specialist_share", "forget"."""
    out = []
    for mm in sorted(set(float(x) for x in margin_grid)) if margin is not None else [0.0]:
        for dm in sorted(set(float(x) for x in doubt_grid)) if doubt is not None else [0.0]:
            for sigma in sorted(set(float(x) for x in grid)):
                use = decide(p_tail, sigma, specialist_when, doubt, dm, margin, mm)
                pd = np.where(use, pdms_specialist, pdms_generalist)
                out.append({"sigma": sigma, "doubt_min": dm, "margin_min": mm, "PDMS": float(pd.mean()),
                            "specialist_share": float(use.mean()),
                            "forget": forget_rate(pd, pdms_generalist)})
    return out


def choose_gate(sweep: list[dict], forget_budget: float | None = None) -> dict:
    """The row of ``sweep`` with the best PDMS; among ties the largest sigma, then the largest doubt_min, then
    the largest margin_min (the fewest specialist plans). With a ``forget_budget``, only the rows whose forget rate is <= the budget
    compete; if none is, the ones that forget least (then the best PDMS, then as above)."""
    rows = sweep
    if forget_budget is not None:
        rows = [r for r in sweep if r["forget"] <= forget_budget + 1e-12]
        if not rows:
            least = min(r["forget"] for r in sweep)
            rows = [r for r in sweep if r["forget"] <= least + 1e-12]
    best = max(r["PDMS"] for r in rows)
    return max((r for r in rows if r["PDMS"] >= best - 1e-12), key=lambda r: (r["sigma"], r.get("doubt_min", 0.0),
                                                                                r.get("margin_min", 0.0)))


def choose_sigma(sweep: list[dict], forget_budget: float | None = None) -> float:
    """sigma of :func:`choose_gate` (a sweep without doubt)."""
    return choose_gate(sweep, forget_budget)["sigma"]


def choose_on_val(p_val: np.ndarray, pdms_specialist: np.ndarray, pdms_generalist: np.ndarray, cfg: GateConfig,
                  doubt: np.ndarray | None = None, margin: np.ndarray | None = None) -> tuple[float, float, float]:
    """(sigma, doubt_min, margin_min) chosen on val arrays [N] by ``cfg`` as the calibrate stage does: over
    :func:`gate_grid` x (0, *doubt_grid) when ``doubt`` is given x (0, *margin_grid) when ``margin`` is given,
    under ``cfg.forget_budget``."""
    grid = gate_grid(cfg.sigma_grid, cfg.forget_budget, cfg.specialist_when)
    dg = (0.0, *cfg.doubt_grid) if doubt is not None else (0.0,)
    mg = (0.0, *cfg.margin_grid) if margin is not None else (0.0,)
    row = choose_gate(sigma_sweep(p_val, pdms_specialist, pdms_generalist, grid, cfg.specialist_when, doubt, dg,
                                  margin, mg), cfg.forget_budget)
    return row["sigma"], row["doubt_min"], row["margin_min"]


def agreement(plan: np.ndarray, other_plan: np.ndarray, generalist_plan: np.ndarray, doubt: np.ndarray,
              t: float) -> np.ndarray:
    """Boolean [B]: True where a specialist's plan (vocabulary index [B]) equals a second, differently trained
    specialist's ``other_plan``, differs from ``generalist_plan``, and the generalist's doubt D_gen > t.
    Not in the paper: two specialists that agree are its "low disagreement" across kinds of refinement."""
    return (np.asarray(plan) == np.asarray(other_plan)) & (np.asarray(plan) != np.asarray(generalist_plan)) & (
        np.asarray(doubt) > t)


def choose_threshold(uses: dict[float, np.ndarray], pdms_specialist: np.ndarray, pdms_generalist: np.ndarray,
                     forget_budget: float | None) -> float | None:
    """The t of ``uses`` ({t: boolean [N], True where the specialist plays}) whose gated mean PDMS is best
    on these (val) arrays [N], among those whose forget rate is <= ``forget_budget``; None (the gate closed:
    the generalist everywhere) competes and wins ties, then the larger t (fewer specialist plans)."""
    g = np.asarray(pdms_generalist, dtype=np.float64)
    cands: dict[float | None, float] = {None: float(g.mean())}
    for t, use in uses.items():
        pd = np.where(use, pdms_specialist, g)
        if forget_budget is None or np.mean(pd < g - 1e-9) <= forget_budget + 1e-12:
            cands[float(t)] = float(pd.mean())
    top = max(cands.values())
    tied = [t for t, v in cands.items() if v >= top - 1e-12]
    return None if None in tied else max(tied)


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
        gen = getattr(ensemble, "generalist", None)
        if cfg.doubt_min > 0 and (not isinstance(ensemble, AdapterEnsemble) or getattr(gen, "score_head", None) is None
                                  or getattr(gen, "own_plans", False)):
            raise ValueError(f"gate.doubt_min = {cfg.doubt_min} needs a sub-score head (r2se's generalist); this "
                             f"planner has none: set gate.doubt_min=0 (the paper's gate)")
        if cfg.margin_min > 0 and getattr(gen, "own_plans", False):
            raise ValueError(f"gate.margin_min = {cfg.margin_min} needs the members' log-probabilities over shared "
                             "candidates; this planner samples its own plans: set gate.margin_min=0")

    def forward(self, obs: Observation) -> PlannerOutput:
        base = self.ensemble.generalist if hasattr(self.ensemble, "generalist") else self.ensemble.planner
        doubt = margin = None
        if getattr(base, "own_plans", False):  # the members' own plans: the specialist plays their mean plan
            lp, cands = self.ensemble.member_plans(obs)  # [K + 1, B, A], [K + 1, B, A, 8, 3]
        else:
            lp, heads, *_ = self.ensemble.members(obs)  # [K + 1, B, M]
            cands = None
            if self.cfg.doubt_min > 0:
                doubt = plan_doubt(heads["subscore_logits"][1:], lp[0].argmax(-1)).detach().double().numpy()
        spec = ensemble_mean(lp[1:])
        if cands is None and self.cfg.margin_min > 0:
            margin = preference_margin(spec, spec.argmax(-1), lp[0].argmax(-1)).detach().double().numpy()
        u = ensemble_uncertainty(lp[1:].exp())  # [B]
        p = self.tail.cdf(u.detach().double().numpy())
        use = torch.from_numpy(decide(p, self.cfg.sigma, self.cfg.specialist_when, doubt, self.cfg.doubt_min,
                                      margin, self.cfg.margin_min))
        log_probs = torch.where(use[:, None], spec, lp[0])
        if cands is None:
            cand = base.vocabulary.expand(obs.batch_size, -1, -1, -1)
        else:
            cand = torch.where(use[:, None, None, None], cands[1:].mean(0), cands[0])
        aux = {"uncertainty": u, "p_tail": torch.from_numpy(p).float(), "use_specialist": use.float()}
        if doubt is not None:
            aux["doubt"] = torch.from_numpy(doubt).float()
        if margin is not None:
            aux["margin"] = torch.from_numpy(margin).float()
        return PlannerOutput(cand, log_probs, aux)


class MarginGatedPlanner(Planner):
    """A whole second planner (e.g. the generalist fine-tuned with R2SE's RL objective, ``r2se experiments``'
    ``ft_rl`` row) behind its own preference margin over the generalist's plan (not in the paper):

        use = M_s > margin_min,   M_s = log pi_s(a_s) - log pi_s(a_gen)   [nats]

    with a_s and a_gen the two planners' top vocabulary plans; the scene gets the specialist's policy where
    ``use``, the generalist's elsewhere. Both must score the same vocabulary. ``margin_min`` = inf is the gate
    closed (the generalist everywhere), as val may choose it."""

    name = "ft_margin"

    def __init__(self, generalist: Planner, specialist: Planner, margin_min: float):
        super().__init__()
        if getattr(generalist, "own_plans", False) or getattr(specialist, "own_plans", False):
            raise ValueError("MarginGatedPlanner: both planners must score a shared vocabulary (own_plans = False)")
        vg, vs = getattr(generalist, "vocabulary", None), getattr(specialist, "vocabulary", None)
        if vg is None or vs is None or vg.shape != vs.shape or not torch.equal(vg, vs):
            raise ValueError("MarginGatedPlanner: the two planners' vocabularies differ; fine-tune the specialist "
                             "from this generalist")
        if np.isnan(margin_min) or margin_min < 0:
            raise ValueError(f"MarginGatedPlanner: margin_min = {margin_min} must be a number >= 0 [nats] (inf: closed)")
        self.generalist, self.specialist, self.margin_min = generalist, specialist, float(margin_min)

    @property
    def vocabulary(self) -> torch.Tensor:
        return self.generalist.vocabulary

    def forward(self, obs: Observation) -> PlannerOutput:
        g, s = self.generalist(obs), self.specialist(obs)
        a_gen = g.log_probs.argmax(-1)
        margin = preference_margin(s.log_probs, s.log_probs.argmax(-1), a_gen)  # [B] nats
        use = margin > self.margin_min
        log_probs = torch.where(use[:, None], s.log_probs, g.log_probs)
        return PlannerOutput(g.candidates, log_probs, {"margin": margin.float(), "use_specialist": use.float()})


def choose_fallback(first_pdms: np.ndarray, first_use: np.ndarray, pdms_generalist: np.ndarray,
                    candidates: dict, forget_budget: float | None) -> object | None:
    """A second specialist where the first gate keeps the generalist: of ``candidates`` ({key: (use [N],
    pdms_second [N])}, use True where the second specialist would play), the key whose chain (the first
    gate's plan where ``first_use``, else the second's where ``use``, else the generalist's) has the best mean
    PDMS among those whose forget rate against ``pdms_generalist`` is <= ``forget_budget``. None (the first gate
    alone, PDMS ``first_pdms`` [N]) competes and wins ties, then the fewest second-specialist plans, then the
    first key. If nothing is within the budget: the least forgetting, then as above. Not in the paper."""
    g = np.asarray(pdms_generalist, dtype=np.float64)
    first_use = np.asarray(first_use, dtype=bool)
    rows = [(None, np.asarray(first_pdms, dtype=np.float64), 0)]
    for key, (use, pdms) in candidates.items():
        second = np.asarray(use, dtype=bool) & ~first_use
        rows.append((key, np.where(second, pdms, first_pdms), int(second.sum())))
    scored = [(key, float(pd.mean()), float(np.mean(pd < g - 1e-9)), n) for key, pd, n in rows]
    budget = np.inf if forget_budget is None else forget_budget + 1e-12
    ok = [r for r in scored if r[2] <= budget]
    if not ok:
        least = min(r[2] for r in scored)
        ok = [r for r in scored if r[2] <= least + 1e-12]
    best = max(r[1] for r in ok)
    tied = [r for r in ok if r[1] >= best - 1e-12]
    return min(tied, key=lambda r: r[3])[0]  # the fewest plays; min keeps the first (None, 0 plays) of equal counts


def choose_margin_gate(pdms_specialist: np.ndarray, pdms_generalist: np.ndarray, margin: np.ndarray,
                       cfg: GateConfig) -> float:
    """margin_min [nats] of a single specialist behind its own preference margin (:class:`MarginGatedPlanner`),
    chosen on val arrays [N] by the calibrate stage's rule (:func:`choose_gate` over (0, *``cfg.margin_grid``)
    with the closed gate competing, under ``cfg.forget_budget``); inf when the closed gate wins."""
    from dataclasses import replace

    sigma, _, margin_min = choose_on_val(np.ones(len(margin)), pdms_specialist, pdms_generalist,
                                         replace(cfg, sigma_grid=(0.0,)), None, margin)
    return float("inf") if sigma >= 1 else float(margin_min)


def forget_rate(pdms: np.ndarray, pdms_generalist: np.ndarray) -> float:
    """The share of scenes whose PDMS [N] is below the generalist's (as the gate's budget counts it)."""
    return float(np.mean(np.asarray(pdms) < np.asarray(pdms_generalist) - 1e-9))


def pick_system(pdms_default: np.ndarray, pdms_challenger: np.ndarray, pdms_generalist: np.ndarray,
                forget_budget: float | None) -> bool:
    """True where the challenger replaces the default system, judged on one held-out sample [N]: its mean
    PDMS is higher and its forget rate against the generalist is within ``forget_budget`` (None: no limit).
    Ties keep the default."""
    higher = float(np.mean(pdms_challenger)) > float(np.mean(pdms_default)) + 1e-12
    within = forget_budget is None or forget_rate(pdms_challenger, pdms_generalist) <= forget_budget + 1e-12
    return bool(higher and within)


def specialist_plans(planner: Planner, fs, other: np.ndarray | None = None, batch: int = 256) -> dict[str, np.ndarray]:
    """A vocabulary planner's top plan on a feature set ``fs`` ("choice" [N], vocabulary indices); given
    ``other`` (the generalist's plan [N]), also its preference margin over it ("margin" [N], nats: log pi(choice)
    - log pi(other), the gate's M) and, with a sub-score head, its doubt of it ("doubt" [N]: 1 - its predicted
    PDMS of ``other``, the gate's D)."""
    from r2se.planner.imitation import observation

    out: dict[str, list] = {"choice": [], "margin": [], "doubt": []}
    planner.eval()
    with torch.no_grad():
        for s in range(0, len(fs), batch):
            idx = np.arange(s, min(s + batch, len(fs)))
            o = planner(observation(fs, idx))
            c = o.log_probs.argmax(1)
            out["choice"].append(c.numpy())
            if other is not None:
                ot = torch.as_tensor(np.asarray(other)[idx])
                out["margin"].append(preference_margin(o.log_probs, c, ot).double().numpy())
                if "subscore_logits" in o.aux:
                    out["doubt"].append(plan_doubt(o.aux["subscore_logits"][None], ot).double().numpy())
    return {k: np.concatenate(v) for k, v in out.items() if v}
