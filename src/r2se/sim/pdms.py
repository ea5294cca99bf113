"""PDMS aggregation (NAVSIM v1.1): PDMS = NC * DAC * (5 TTC + 5 EP + 2 C + 0 DDC) / 12.

Pure functions; EP normalisation follows ``PDMScorer._aggregate_scores``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SUBSCORES: tuple[str, ...] = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")


def normalized_progress(raw_progress: np.ndarray, multiplier: np.ndarray, threshold_m: float = 5.0) -> np.ndarray:
    """EP of every row of one normalisation group.

    ``r_i = multiplier_i * raw_i`` (multiplier = NC * DAC, so an NC of 0.5 halves it, as in v1.1);
    if max r > threshold: EP_i = r_i / max r; else EP_i = 1 where multiplier_i > 0, else 0.
    """
    r = np.asarray(raw_progress, dtype=np.float64) * np.asarray(multiplier, dtype=np.float64)
    best = float(np.max(r)) if r.size else 0.0
    if best > threshold_m:
        return r / best
    return np.where(np.asarray(multiplier) == 0.0, 0.0, 1.0)


def ep_against_reference(raw: np.ndarray, mult: np.ndarray, ref_raw: float, ref_mult: float,
                         threshold_m: float = 5.0) -> np.ndarray:
    """EP [M] where each candidate is normalised with the reference alone (NAVSIM ``pdm_score``:
    one call per candidate with rows [PDM-Closed, candidate])."""
    r = raw * mult
    r_ref = ref_raw * ref_mult
    best = np.maximum(r, r_ref)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.where(best > threshold_m, r / np.where(best > 0, best, 1.0), np.where(mult == 0.0, 0.0, 1.0))
    return ep


def aggregate(nc: np.ndarray, dac: np.ndarray, ttc: np.ndarray, ep: np.ndarray, c: np.ndarray,
              ddc: np.ndarray | None = None, weights: tuple[float, float, float, float] = (5.0, 5.0, 2.0, 0.0)
              ) -> np.ndarray:
    """PDMS [M] = NC * DAC * (w_ttc TTC + w_ep EP + w_c C + w_ddc DDC) / sum(w)."""
    w_ep, w_ttc, w_c, w_ddc = weights
    ddc = np.zeros_like(np.asarray(nc, dtype=float)) if ddc is None else ddc
    weighted = (w_ep * ep + w_ttc * ttc + w_c * c + w_ddc * ddc) / (w_ep + w_ttc + w_c + w_ddc)
    return np.asarray(nc) * np.asarray(dac) * weighted


@dataclass
class ScoreTable:
    """Scores of M candidates of one scene. Arrays [M]; ``reason`` is '' or why a row is 0."""

    NC: np.ndarray
    DAC: np.ndarray
    DDC: np.ndarray
    TTC: np.ndarray
    EP: np.ndarray
    C: np.ndarray
    PDMS: np.ndarray
    raw_progress_m: np.ndarray
    reason: list[str] = field(default_factory=list)
    reference_raw_progress_m: float = float("nan")

    def __len__(self) -> int:
        return len(self.PDMS)

    def records(self) -> list[dict[str, float]]:
        """One dict per candidate with keys NC, DAC, DDC, TTC, EP, C, PDMS."""
        cols = {k: getattr(self, k) for k in SUBSCORES}
        return [{k: float(v[i]) for k, v in cols.items()} for i in range(len(self))]

    def mean(self) -> dict[str, float]:
        return {k: float(np.mean(getattr(self, k))) for k in SUBSCORES}
