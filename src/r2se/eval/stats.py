"""Statistics for comparing planners on the same scenes, as pure numpy functions.

* ``paired_bootstrap``: the mean per-scene difference of two planners over one or more seeds and
  its percentile bootstrap interval, resampling *scenes* (the pairing unit: every seed's planners
  saw the same scene). With a mask (e.g. "the generalist of this seed fails here") the statistic is
  the mean over the masked (seed, scene) cells of the resampled scenes. With ``groups`` (a label per
  scene, e.g. its log) whole groups are resampled instead of scenes: scenes cut from one log are not
  independent draws. With ``resample_seeds`` the seeds are resampled too (a two-level bootstrap), so
  that the interval also covers training another generalist and ensemble, not only other scenes.
* ``auroc``: the probability that a random positive scores above a random negative (ties 1/2),
  the Mann-Whitney U statistic over n_pos * n_neg.
* ``variance_components``, ``design_se``, ``detectable_effect``, ``chance_to_resolve``, ``routes_needed``,
  ``seeds_needed``: a power analysis of a paired comparison over seeds x routes (closed loop). A per-route
  difference is modelled as d[s, r] = mu + a_s + b_r + e_sr (a seed effect: another trained planner; a route
  effect: some routes favour one planner on every seed; the rest), the three variances are estimated from the
  two-way table by the method of moments, and the standard error of a design's mean follows from them.
  Normal quantiles throughout: with 3 seeds a t quantile on 2 degrees of freedom would be wider still, so the
  designs these functions call sufficient are a lower bound.
"""

from __future__ import annotations

import numpy as np


def paired_bootstrap(diff: np.ndarray, mask: np.ndarray | None = None, n_boot: int = 10000, seed: int = 0,
                     level: float = 0.95, groups: np.ndarray | None = None,
                     resample_seeds: bool = False) -> dict[str, float]:
    """{'mean', 'lo', 'hi', 'n'} of per-scene differences ``diff`` [S seeds, N scenes] (or [N]).

    ``mask`` [S, N] bool selects the cells that count (default: all). Scenes are resampled with
    replacement ``n_boot`` times (``numpy.random.default_rng(seed)``); lo / hi are the
    (1 - level) / 2 and (1 + level) / 2 percentiles of the resampled statistic. ``groups`` [N]
    (any hashable labels) resamples the G distinct groups instead, each with all its scenes;
    ``resample_seeds`` also draws S seeds with replacement in each resample. The mean is the same
    in every case: the mean over the counted cells."""
    d = np.atleast_2d(np.asarray(diff, dtype=np.float64))
    m = np.ones_like(d, dtype=bool) if mask is None else np.atleast_2d(np.asarray(mask, dtype=bool))
    if d.shape != m.shape:
        raise ValueError(f"paired_bootstrap: diff {d.shape} and mask {m.shape} differ in shape")
    num, den = d * m, m.astype(np.float64)  # [S, N]: masked differences and the cells that count
    if den.sum() == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    if groups is not None:
        labels = np.asarray(groups)
        if labels.shape != (d.shape[1],):
            raise ValueError(f"paired_bootstrap: groups has shape {labels.shape}, expected one label per "
                             f"scene ({d.shape[1]},)")
        _, inverse = np.unique(labels, return_inverse=True)
        n_groups = int(inverse.max()) + 1
        onehot = np.zeros((d.shape[1], n_groups))
        onehot[np.arange(d.shape[1]), inverse] = 1.0
        num, den = num @ onehot, den @ onehot  # [S, G]: per seed and group, sums over its scenes
    rng = np.random.default_rng(seed)
    n_seeds, n_units = num.shape
    idx = rng.integers(0, n_units, size=(n_boot, n_units))  # [B, U] resampled scenes (or groups)
    if resample_seeds:
        sidx = rng.integers(0, n_seeds, size=(n_boot, n_seeds))  # [B, S] resampled seeds
        stat = np.empty(n_boot)
        for b0 in range(0, n_boot, 512):  # blocks keep [b, S, U] small (5 seeds x 1,183 scenes: 24 MB)
            b = slice(b0, b0 + 512)
            # the cells of a resample: every drawn seed x every drawn unit; sum over the drawn seeds first
            unit_num = np.take_along_axis(num[sidx[b]].sum(axis=1), idx[b], axis=1)  # [b, U]
            unit_den = np.take_along_axis(den[sidx[b]].sum(axis=1), idx[b], axis=1)
            stat[b] = unit_num.sum(axis=1) / np.maximum(unit_den.sum(axis=1), 1)
    else:
        unit_num, unit_den = num.sum(axis=0), den.sum(axis=0)  # [U]: sums over seeds
        stat = unit_num[idx].sum(axis=1) / np.maximum(unit_den[idx].sum(axis=1), 1)
    a = (1 - level) / 2
    return {"mean": float(num.sum() / den.sum()), "lo": float(np.quantile(stat, a)),
            "hi": float(np.quantile(stat, 1 - a)), "n": int(den.sum())}


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` [N] for the boolean labels ``positive`` [N] (nan if one class is empty)."""
    from scipy.stats import rankdata

    score, positive = np.asarray(score, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)  # average ranks: ties count 1/2
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def variance_components(diff: np.ndarray) -> dict[str, float]:
    """{'mean', 'var_seed', 'var_route', 'var_resid', 'n_seeds', 'n_routes'} of ``diff`` [S seeds, N routes].

    The two-way random-effects ANOVA without replication (method of moments): with seed means m_s, route means
    m_r and grand mean m, MS_seed = N sum_s (m_s - m)^2 / (S - 1), MS_route = S sum_r (m_r - m)^2 / (N - 1),
    MS_resid = sum (d - m_s - m_r + m)^2 / ((S - 1)(N - 1)); var_resid = MS_resid,
    var_seed = max(0, (MS_seed - MS_resid) / N), var_route = max(0, (MS_route - MS_resid) / S).
    Needs S >= 2 and N >= 2 (one seed cannot separate a seed effect from a route effect)."""
    d = np.asarray(diff, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
        raise ValueError(f"variance_components: diff must be [S >= 2 seeds, N >= 2 routes], got shape {d.shape}")
    n_seeds, n_routes = d.shape
    grand, seed_mean, route_mean = d.mean(), d.mean(axis=1), d.mean(axis=0)  # scalar, [S], [N]
    ms_seed = n_routes * float(((seed_mean - grand) ** 2).sum()) / (n_seeds - 1)
    ms_route = n_seeds * float(((route_mean - grand) ** 2).sum()) / (n_routes - 1)
    resid = d - seed_mean[:, None] - route_mean[None, :] + grand  # [S, N]
    ms_resid = float((resid ** 2).sum()) / ((n_seeds - 1) * (n_routes - 1))
    return {"mean": float(grand), "var_seed": max(0.0, (ms_seed - ms_resid) / n_routes),
            "var_route": max(0.0, (ms_route - ms_resid) / n_seeds), "var_resid": ms_resid,
            "n_seeds": n_seeds, "n_routes": n_routes}


def design_se(var_seed: float, var_route: float, var_resid: float, n_seeds: float, n_routes: float) -> float:
    """Standard error of the mean difference over n_seeds fresh seeds x n_routes fresh routes (every seed drives
    every route): sqrt(var_seed / S + var_route / N + var_resid / (S N))."""
    if n_seeds <= 0 or n_routes <= 0:
        raise ValueError(f"design_se: n_seeds {n_seeds} and n_routes {n_routes} must be positive")
    return float(np.sqrt(var_seed / n_seeds + var_route / n_routes + var_resid / (n_seeds * n_routes)))


def _z(alpha: float, power: float) -> tuple[float, float]:
    from scipy.stats import norm

    if not (0 < alpha < 1 and 0 < power < 1):
        raise ValueError(f"alpha {alpha} and power {power} must lie in (0, 1)")
    return float(norm.ppf(1 - alpha / 2)), float(norm.ppf(power))


def detectable_effect(se: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest true effect whose two-sided (1 - alpha) interval excludes 0 with probability ``power``:
    (z_{1 - alpha/2} + z_power) se (2.80 se at the defaults)."""
    z_a, z_b = _z(alpha, power)
    return (z_a + z_b) * se


def chance_to_resolve(effect: float, se: float, alpha: float = 0.05) -> float:
    """Probability that the two-sided (1 - alpha) interval of the mean lies above 0 when the true effect is
    ``effect``: Phi(effect / se - z_{1 - alpha/2})."""
    from scipy.stats import norm

    z_a, _ = _z(alpha, 0.5)
    return float(norm.cdf(effect / se - z_a))


def routes_needed(effect: float, var_seed: float, var_route: float, var_resid: float, n_seeds: int,
                  alpha: float = 0.05, power: float = 0.8) -> float:
    """Routes per seed (every seed the same routes) for ``effect`` to be the detectable effect at ``n_seeds``
    seeds: the smallest N with design_se <= effect / (z_a + z_b), i.e. N = (var_route + var_resid / S) /
    (se*^2 - var_seed / S); inf where the seeds' share alone exceeds se*^2 (more routes cannot help)."""
    z_a, z_b = _z(alpha, power)
    room = (effect / (z_a + z_b)) ** 2 - var_seed / n_seeds
    return float("inf") if room <= 0 else (var_route + var_resid / n_seeds) / room


def seeds_needed(effect: float, var_seed: float, var_route: float, var_resid: float, n_routes: int,
                 alpha: float = 0.05, power: float = 0.8) -> float:
    """Seeds for ``effect`` to be the detectable effect with ``n_routes`` routes each: S = (var_seed +
    var_resid / N) / (se*^2 - var_route / N); inf where the routes' share alone exceeds se*^2."""
    z_a, z_b = _z(alpha, power)
    room = (effect / (z_a + z_b)) ** 2 - var_route / n_routes
    return float("inf") if room <= 0 else (var_seed + var_resid / n_routes) / room
