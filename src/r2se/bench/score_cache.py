"""Vocabulary score cache: the PDM scorer applied to every (scene, vocabulary entry) pair.

The rewards for imitation targets, sub-score distillation and RL. One cache shard per benchmark
shard (``<out>/<split>/<name>.npz``: ``tokens`` [n] and ``scores`` float32 [n, M, 7] in the
order NC, DAC, DDC, TTC, EP, C, PDMS), built in parallel processes, written atomically, and
skipped on a rerun when its key (vocabulary + scorer config + source shard) matches.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from r2se.bench.build import load_manifest
from r2se.parallel import run_tasks
from r2se.data.io import atomic_write_bytes, load_bulk
from r2se.sim.pdms import SUBSCORES
from r2se.sim.scorer import MetricCache
from r2se.sim.subscores import ScorerConfig

log = logging.getLogger("r2se.score_cache")


@dataclass(frozen=True)
class CacheTask:
    source: str  # benchmark shard (.r2sb)
    target: str  # cache shard (.npz)
    key: str


def cache_key(vocab: np.ndarray, scorer: ScorerConfig, source: Path) -> str:
    h = hashlib.sha256(np.ascontiguousarray(vocab, dtype=np.float64).tobytes())
    h.update(json.dumps(asdict(scorer), sort_keys=True).encode())
    h.update(str(source.name).encode())
    h.update(str(source.stat().st_size).encode())
    return h.hexdigest()[:16]


def _score_shard(task: CacheTask) -> dict:
    from r2se.parallel import shared

    vocab, scorer = shared()["vocab"], shared()["scorer"]  # handed to each worker by run_tasks
    t0 = time.perf_counter()
    scenes = load_bulk(task.source)
    scores = np.zeros((len(scenes), len(vocab), len(SUBSCORES)), dtype=np.float32)
    for i, scene in enumerate(scenes):
        table = MetricCache(scene, scorer).score(vocab)
        scores[i] = np.stack([getattr(table, k) for k in SUBSCORES], axis=1)
    buf = io.BytesIO()
    np.savez(buf, tokens=np.array([s.token for s in scenes]), scores=scores,
             key=np.frombuffer(task.key.encode(), dtype=np.uint8))
    atomic_write_bytes(task.target, buf.getvalue())
    return {"scenes": len(scenes), "seconds": time.perf_counter() - t0}


def _done(task: CacheTask) -> bool:
    try:
        with np.load(task.target, allow_pickle=False) as z:
            return bytes(z["key"]).decode() == task.key
    except Exception:
        return False


def build_score_cache(benchmark: str | Path, vocab: np.ndarray, out: str | Path, split: str = "train",
                      scorer: ScorerConfig | None = None, workers: int | None = None,
                      progress: bool = True) -> dict:
    """Score every scene of ``split`` against the vocabulary [M, 8, 3]; returns throughput figures."""
    scorer = scorer or ScorerConfig()
    man = load_manifest(benchmark)
    tasks = []
    for sh in man["shards"]:
        if sh["split"] != split:
            continue
        src = Path(benchmark) / sh["path"]
        tasks.append(CacheTask(str(src), str(Path(out) / sh["path"]).replace(".r2sb", ".npz"),
                               cache_key(vocab, scorer, src)))
    todo = [t for t in tasks if not _done(t)]
    workers = workers or min(len(todo), os.cpu_count() or 1) or 1
    t0 = time.perf_counter()
    done = run_tasks(_score_shard, todo, workers, desc=f"score cache {split} (M={len(vocab)})", progress=progress,
                     shared={"vocab": np.asarray(vocab, dtype=np.float64), "scorer": scorer})
    wall = time.perf_counter() - t0
    n = sum(d["scenes"] for d in done)
    res = {"split": split, "m": int(len(vocab)), "shards": len(tasks), "built_now": len(done), "scenes_now": n,
           "wall_s": round(wall, 2), "trajectories_per_s": round(n * len(vocab) / wall) if n and wall > 0 else None}
    log.info("score cache %s", res)
    return res


def load_score_cache(out: str | Path, split: str = "train") -> tuple[list[str], np.ndarray]:
    """(tokens, scores [N, M, 7]) of a built cache split, in shard order."""
    files = sorted((Path(out) / split).glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"{out}/{split}: no score cache shards; build them with build_score_cache")
    tokens, scores = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            tokens += [str(t) for t in z["tokens"]]
            scores.append(z["scores"])
    return tokens, np.concatenate(scores)
