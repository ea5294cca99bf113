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
