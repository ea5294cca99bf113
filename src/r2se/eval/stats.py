"""Statistics for comparing planners on the same scenes, as pure numpy functions.

* ``paired_bootstrap``: the mean per-scene difference of two planners over one or more seeds and
  its percentile bootstrap interval, resampling *scenes* (the pairing unit: every seed's planners
  saw the same scene). With a mask (e.g. "the generalist of this seed fails here") the statistic is
  the mean over the masked (seed, scene) cells of the resampled scenes.
* ``auroc``: the probability that a random positive scores above a random negative (ties 1/2),
  the Mann-Whitney U statistic over n_pos * n_neg.
"""

from __future__ import annotations

import numpy as np


def paired_bootstrap(diff: np.ndarray, mask: np.ndarray | None = None, n_boot: int = 10000, seed: int = 0,
                     level: float = 0.95) -> dict[str, float]:
    """{'mean', 'lo', 'hi', 'n'} of per-scene differences ``diff`` [S seeds, N scenes] (or [N]).

    ``mask`` [S, N] bool selects the cells that count (default: all). Scenes are resampled with
    replacement ``n_boot`` times (``numpy.random.default_rng(seed)``); lo / hi are the
    (1 - level) / 2 and (1 + level) / 2 percentiles of the resampled statistic."""
    d = np.atleast_2d(np.asarray(diff, dtype=np.float64))
    m = np.ones_like(d, dtype=bool) if mask is None else np.atleast_2d(np.asarray(mask, dtype=bool))
    if d.shape != m.shape:
        raise ValueError(f"paired_bootstrap: diff {d.shape} and mask {m.shape} differ in shape")
    num, den = (d * m).sum(axis=0), m.sum(axis=0)  # per scene [N]: sum over seeds of masked cells, their count
    if den.sum() == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.shape[1], size=(n_boot, d.shape[1]))  # [B, N] resampled scenes
    stat = num[idx].sum(axis=1) / np.maximum(den[idx].sum(axis=1), 1)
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
