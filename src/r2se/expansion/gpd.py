"""Tail models of the hard-case uncertainties, fitted by maximum likelihood (scipy), numpy/scipy only.

The Generalized Pareto Distribution (Eq. 14): p(t) = (1/beta) (1 + xi (t - u0) / beta)^(-1/xi - 1),
t >= u0, fitted with ``scipy.stats.genpareto.fit(u, floc=u0)`` (location fixed: a free location
degenerates to the sample minimum on this data). Alternatives for the ablation:
``power_law`` (Lomax / Pareto II, the GPD's xi > 0 family), ``lognormal``, ``percentile`` (the
empirical CDF) and ``kde`` (Gaussian kernel density, Scott's bandwidth).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import stats

TAILS = ("gpd", "power_law", "lognormal", "percentile", "kde")


@dataclass(frozen=True)
class TailModel:
    kind: str
    params: dict  # gpd: xi, beta, u0; power_law: c, scale, u0; lognormal: s, scale, u0; percentile/kde: samples
    n: int  # hard-case samples it was fitted on

    def cdf(self, u: np.ndarray | float) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        p = self.params
        if self.kind == "gpd":
            return stats.genpareto.cdf(u, p["xi"], loc=p["u0"], scale=p["beta"])
        if self.kind == "power_law":
            return stats.lomax.cdf(u, p["c"], loc=p["u0"], scale=p["scale"])
        if self.kind == "lognormal":
            return stats.lognorm.cdf(u, p["s"], loc=p["u0"], scale=p["scale"])
        xs = np.sort(np.asarray(p["samples"], dtype=np.float64))
        if self.kind == "percentile":
            return np.searchsorted(xs, u, side="right") / len(xs)
        kde = stats.gaussian_kde(xs)
        flat = np.array([kde.integrate_box_1d(-np.inf, v) for v in u.ravel()])
        return flat.reshape(u.shape)

    def pdf(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        p = self.params
        if self.kind == "gpd":
            return stats.genpareto.pdf(u, p["xi"], loc=p["u0"], scale=p["beta"])
        if self.kind == "power_law":
            return stats.lomax.pdf(u, p["c"], loc=p["u0"], scale=p["scale"])
        if self.kind == "lognormal":
            return stats.lognorm.pdf(u, p["s"], loc=p["u0"], scale=p["scale"])
        xs = np.asarray(p["samples"], dtype=np.float64)
        if self.kind == "kde":
            return stats.gaussian_kde(xs)(u)
        hist, edges = np.histogram(xs, bins=max(5, len(xs) // 5), density=True)
        idx = np.clip(np.searchsorted(edges, u) - 1, 0, len(hist) - 1)
        return np.where((u >= edges[0]) & (u <= edges[-1]), hist[idx], 0.0)

    def save(self, path: str | Path) -> None:
        from r2se.data.io import atomic_write_bytes

        atomic_write_bytes(path, json.dumps({"format": "r2se.tail/1", **asdict(self)}, indent=2).encode())

    @classmethod
    def load(cls, path: str | Path) -> "TailModel":
        d = json.loads(Path(path).read_text())
        if d.pop("format", None) != "r2se.tail/1":
            raise ValueError(f"{path}: not an r2se tail model (field 'format' must be 'r2se.tail/1')")
        return cls(**d)


def fit_tail(u: np.ndarray, kind: str = "gpd", u0: str | float = "zero") -> TailModel:
    """Fit ``kind`` to hard-case uncertainties ``u`` [n] (n >= 3) by maximum likelihood."""
    u = np.asarray(u, dtype=np.float64).ravel()
    if kind not in TAILS:
        raise ValueError(f"tail kind {kind!r}: use one of {', '.join(TAILS)}")
    if len(u) < 3 or not np.isfinite(u).all():
        raise ValueError(f"fit_tail: need >= 3 finite uncertainties, got {len(u)}")
    if u0 == "zero":
        loc = 0.0
    elif u0 == "min":
        loc = float(u.min() - 1e-9 * max(1.0, abs(u.min())))
    else:
        loc = float(u0)
    if (u < loc).any():
        raise ValueError(f"fit_tail: uncertainties below the location u0 = {loc}")
    if kind == "gpd":
        xi, _, beta = stats.genpareto.fit(u, floc=loc)
        return TailModel(kind, {"xi": float(xi), "beta": float(beta), "u0": loc}, len(u))
    if kind == "power_law":
        c, _, scale = stats.lomax.fit(u, floc=loc)
        return TailModel(kind, {"c": float(c), "scale": float(scale), "u0": loc}, len(u))
    if kind == "lognormal":
        s, _, scale = stats.lognorm.fit(np.maximum(u, loc + 1e-12), floc=loc)
        return TailModel(kind, {"s": float(s), "scale": float(scale), "u0": loc}, len(u))
    return TailModel(kind, {"samples": [float(x) for x in np.sort(u)]}, len(u))
