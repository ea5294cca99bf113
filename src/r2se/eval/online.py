"""Online scoring: the PDM scores of plans a planner proposes itself, for planners without a fixed vocabulary.

A vocabulary planner's candidates are the same in every scene, so their scores are computed once
(the score cache, :mod:`r2se.bench.score_cache`). A diffusion planner's candidates are its own
per scene (and change as it is refined), so mining, refinement, the gate and the report score
them when they are made:

* :func:`score_candidates` scores a batch of plans per scene over a benchmark split, one task per
  shard in the engine's pool (the same tasks as the score cache's);
* :class:`OnlineScorer` keeps each scene's :class:`r2se.sim.scorer.MetricCache` (its map layers,
  its reference and its agents) in memory, so the refinement loop scores a member's plans of a
  scene many times at the cost of the simulation alone.

Scores come back as float32 [A, 7] in the score cache's column order (NC, DAC, DDC, TTC, EP, C,
PDMS), and each plan's score is independent of the other plans of its scene (EP is normalised
against the scene's reference, as NAVSIM's ``pdm_score``), so online and cached scores of the same
plan agree exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from r2se.data.scene import Scene
from r2se.sim.pdms import SUBSCORES
from r2se.sim.scorer import MetricCache


def _table(cache: MetricCache, plans: np.ndarray) -> np.ndarray:
    t = cache.score(np.asarray(plans, dtype=np.float64))
    return np.stack([getattr(t, k) for k in SUBSCORES], axis=1).astype(np.float32)  # [A, 7]


def _score_shard(path: str) -> dict[str, np.ndarray]:
    from r2se.data.io import load_bulk
    from r2se.parallel import shared

    plans = shared()["plans"]  # token -> plans [A, 8, 3]
    return {s.token: _table(MetricCache(s), plans[s.token]) for s in load_bulk(path) if s.token in plans}


def score_candidates(benchmark: str | Path, split: str, plans: dict[str, np.ndarray], workers: int | None = None,
                     progress: bool = False) -> dict[str, np.ndarray]:
    """{token: scores [A, 7]} of ``plans`` ({token: [A, 8, 3]}, ego frame) on the scenes of ``split``.

    Raises ValueError naming a token of ``plans`` that the split does not hold."""
    from r2se.bench.build import load_manifest
    from r2se.parallel import run_tasks

    man = load_manifest(benchmark)
    jobs = [str(Path(benchmark) / sh["path"]) for sh in man["shards"] if sh["split"] == split]
    out: dict[str, np.ndarray] = {}
    for part in run_tasks(_score_shard, jobs, workers, desc=f"online scores {split}", progress=progress,
                          shared={"plans": plans}):
        out.update(part)
    missing = [t for t in plans if t not in out]
    if missing:
        raise ValueError(f"{benchmark}: split {split!r} has no scene {missing[0]!r} ({len(missing)} of {len(plans)} "
                         "tokens missing); score plans on the split the features were made from")
    return out


def score_choices(benchmark: str | Path, split: str, tokens, vocab: np.ndarray, choice: np.ndarray,
                  workers: int | None = None, progress: bool = False) -> np.ndarray:
    """Scores [N, A, 7] of the vocabulary entries ``choice`` [N, A] (indices into ``vocab`` [M, 8, 3]) on the
    scenes ``tokens`` [N] of ``split``: the rows of the score cache those entries would read, computed for
    them alone (each scene's distinct entries scored once). For a split that is scored a few plans per
    scene, once (the held-out pick), this costs a tenth of the M-wide cache."""
    tokens = [str(t) for t in tokens]
    choice = np.asarray(choice, dtype=np.int64)
    if choice.ndim != 2 or len(choice) != len(tokens):
        raise ValueError(f"score_choices: choice must be [N, A] with N = {len(tokens)} tokens, got {choice.shape}")
    if len(set(tokens)) != len(tokens):
        raise ValueError("score_choices: tokens repeat; give each scene once")
    vocab = np.asarray(vocab)
    uniq = {t: np.unique(c, return_inverse=True) for t, c in zip(tokens, choice)}  # t -> (entries, where each goes)
    sc = score_candidates(benchmark, split, {t: vocab[u] for t, (u, _) in uniq.items()}, workers, progress)
    return np.stack([sc[t][uniq[t][1].reshape(-1)] for t in tokens])  # [N, A, 7]


class OnlineScorer:
    """Scores plans of a fixed set of scenes, keeping each scene's MetricCache (built on first use).

    With ``workers`` > 1 (from :meth:`for_tokens`), :meth:`score_batch` splits its rows over a pool of
    processes that each read the scenes once and keep their own caches; the scores are the same as
    in one process (the scorer is deterministic). Close the pool with :meth:`close` (or ``with``)."""

    def __init__(self, scenes: Iterable[Scene]):
        self.scenes = {s.token: s for s in scenes}
        self._caches: dict[str, MetricCache] = {}
        self.plans_scored = 0
        self._pool = None
        self._workers = 1

    @classmethod
    def for_tokens(cls, benchmark: str | Path, split: str, tokens: Iterable[str], workers: int = 1) -> "OnlineScorer":
        """The scenes of ``tokens`` read from a built benchmark's ``split`` (ValueError naming a missing one);
        ``workers`` processes score :meth:`score_batch`'s rows (the start method of r2se.parallel)."""
        import os

        from r2se.bench.build import iter_scenes
        from r2se.parallel import WorkerPool

        want = {str(t) for t in tokens}
        sc = cls(s for s in iter_scenes(benchmark, split) if s.token in want)
        missing = sorted(want - set(sc.scenes))
        if missing:
            raise ValueError(f"{benchmark}: split {split!r} has no scene {missing[0]!r} ({len(missing)} missing)")
        if workers > 1:
            method = os.environ.get("R2SE_START_METHOD") or "fork"
            sc._pool = WorkerPool(workers, method, _init_worker, (str(benchmark), split, sorted(want)))
            sc._workers = workers
        return sc

    def score(self, token: str, plans: np.ndarray) -> np.ndarray:
        """Scores [A, 7] of ``plans`` [A, 8, 3] in the scene ``token``."""
        cache = self._caches.get(token)
        if cache is None:
            cache = self._caches[token] = MetricCache(self.scenes[token])
        self.plans_scored += len(plans)
        return _table(cache, plans)

    def score_batch(self, tokens: Iterable[str], plans: np.ndarray) -> np.ndarray:
        """Scores [B, A, 7] of plans [B, A, 8, 3], row b in the scene ``tokens[b]``."""
        tokens = list(tokens)
        if self._pool is None or len(tokens) < 2:
            return np.stack([self.score(t, p) for t, p in zip(tokens, plans)])
        cuts = np.linspace(0, len(tokens), self._workers + 1).astype(int)
        chunks = [(tokens[a:b], plans[a:b]) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
        parts = list(self._pool.results([self._pool.submit(_score_rows, *c) for c in chunks], ordered=True))
        self.plans_scored += int(np.prod(plans.shape[:2]))
        return np.concatenate(parts)

    def close(self) -> None:
        """Stop the worker processes. Every result is in by then (``score_batch`` waits for its rows), so they are
        terminated, not asked to finish: once (2026-12-24, the diffusion run's test beside a training job) a
        ``multiprocessing.Pool`` whose workers had been replaced hung in ``join`` for good. A worker that dies
        makes ``score_batch`` raise r2se.parallel.WorkerDied."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> "OnlineScorer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_WORKER: OnlineScorer | None = None  # a pool worker's own scorer, made in the worker by _init_worker


def _init_worker(benchmark: str, split: str, tokens: list[str]) -> None:
    global _WORKER
    _WORKER = OnlineScorer.for_tokens(benchmark, split, tokens)


def _score_rows(tokens: list[str], plans: np.ndarray) -> np.ndarray:
    return _WORKER.score_batch(tokens, plans)
