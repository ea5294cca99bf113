"""Trajectory vocabulary: k-means (k-means++ init) over the training split's expert futures.

A vocabulary is M plans [M, 8, 3] (x, y, heading at t = 0.5 ... 4.0 s in the ego rear-axle frame),
the candidate set of a categorical planning head (Hydra-MDP, VADv2). Expert futures are taken at
several start times of every training scene (``starts_s``), which gives enough samples for large
M on the embedded benchmark. Clustering runs on (x, y, w * heading) with w = ``heading_weight_m``
metres per radian. Deterministic in ``seed``; numpy only.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from r2se.data.geometry import absolute_to_relative
from r2se.data.io import atomic_write_bytes
from r2se.data.scene import Scene

PLAN_TIMES_S = np.arange(1, 9) * 0.5


def expert_plans(scenes: Iterable[Scene], starts_s: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)) -> np.ndarray:
    """Expert futures [N, 8, 3], each in the ego frame at its own start time (t <= 1 s)."""
    out = []
    for s in scenes:
        e = s.ego
        for t0 in starts_s:
            if t0 < e.t[0] - 1e-6 or t0 + 4.0 > e.t[-1] + 1e-6:
                continue
            i0 = int(np.argmin(np.abs(e.t - t0)))
            idx = [int(np.argmin(np.abs(e.t - (t0 + dt)))) for dt in PLAN_TIMES_S]
            origin = np.array([e.x[i0], e.y[i0], e.heading[i0]])
            out.append(absolute_to_relative(origin, np.stack([e.x[idx], e.y[idx], e.heading[idx]], axis=1)))
    return np.asarray(out, dtype=np.float64).reshape(-1, 8, 3)


def _sq_dist(x: np.ndarray, c: np.ndarray, c_sq: np.ndarray) -> np.ndarray:
    return np.maximum((x * x).sum(1)[:, None] - 2.0 * x @ c.T + c_sq[None], 0.0)


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 30, chunk: int = 4096) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; returns centres [k, D]. Deterministic in ``seed``.

    Empty clusters are re-seeded with the points farthest from their centres.
    """
    n = len(x)
    if k > n:
        raise ValueError(f"kmeans: k = {k} clusters need at least k samples, got {n}; use a smaller vocabulary "
                         f"or more training scenes")
    rng = np.random.default_rng(seed)
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[rng.integers(n)]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for j in range(1, k):  # k-means++: next centre with probability proportional to D^2
        total = d2.sum()
        i = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[j] = x[i]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(1))
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iters):
        c_sq = (centres ** 2).sum(1)
        best_d = np.empty(n)
        for s in range(0, n, chunk):
            d = _sq_dist(x[s:s + chunk], centres, c_sq)
            labels[s:s + chunk] = np.argmin(d, axis=1)
            best_d[s:s + chunk] = d[np.arange(len(d)), labels[s:s + chunk]]
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        new = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres)
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            far = np.argsort(-best_d, kind="stable")[: len(empty)]
            new[empty] = x[far]
        if np.allclose(new, centres, atol=1e-9, rtol=0):
            centres = new
            break
        centres = new
    return centres


@dataclass(frozen=True)
class Vocabulary:
    poses: np.ndarray  # [M, 8, 3] ego-frame plans
    seed: int
    heading_weight_m: float
    data_fingerprint: str  # hash of the expert futures it was fitted on

    @property
    def m(self) -> int:
        return len(self.poses)

    def save(self, path: str | Path) -> None:
        buf = io.BytesIO()
        meta = {"format": "r2se.vocabulary/1", "seed": self.seed, "heading_weight_m": self.heading_weight_m,
                "data_fingerprint": self.data_fingerprint}
        np.savez(buf, poses=self.poses, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "Vocabulary":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            poses = z["poses"]
        if meta.get("format") != "r2se.vocabulary/1" or poses.ndim != 3 or poses.shape[1:] != (8, 3):
            raise ValueError(f"{path}: not an r2se vocabulary (expected poses [M, 8, 3] and format r2se.vocabulary/1)")
        return cls(poses=poses, seed=int(meta["seed"]), heading_weight_m=float(meta["heading_weight_m"]),
                   data_fingerprint=str(meta["data_fingerprint"]))


def build_vocabulary(scenes: Iterable[Scene], m: int = 256, seed: int = 0, heading_weight_m: float = 5.0,
                     iters: int = 30) -> Vocabulary:
    """Fit an M-plan vocabulary to the expert futures of ``scenes`` (the training split)."""
    plans = expert_plans(scenes)
    feats = plans.copy()
    feats[..., 2] *= heading_weight_m
    centres = kmeans(feats.reshape(len(plans), -1), m, seed=seed, iters=iters).reshape(m, 8, 3)
    centres[..., 2] /= heading_weight_m
    fp = hashlib.sha256(np.ascontiguousarray(plans).tobytes()).hexdigest()[:16]
    return Vocabulary(poses=centres, seed=seed, heading_weight_m=heading_weight_m, data_fingerprint=fp)
