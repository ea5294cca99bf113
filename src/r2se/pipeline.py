"""Stage glue over a built benchmark: the artifacts each stage reads and writes.

Data-derived artifacts are shared by every run on the same benchmark and live under
``<data>/derived/``; each is keyed by what it depends on and rebuilt only when that changes:

* ``vocab/m<M>-s<seed>.npz``            trajectory vocabulary (k-means++ over train expert futures)
* ``features/<split>-s<seed>.npz``      sensor features + targets of a split (sensor seed)
* ``score_cache/<vocab hash>/<split>/`` PDM sub-scores of every (scene, vocabulary entry) pair

(``derived`` moves them elsewhere: ``r2se run`` does, for a benchmark it did not build.)
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np

from r2se.bench.build import load_manifest
from r2se.bench.score_cache import build_score_cache, load_score_cache
from r2se.data.sensors import SensorConfig
from r2se.data.vocabulary import Vocabulary, build_vocabulary
from r2se.planner.features import FeatureSet, build_feature_set

log = logging.getLogger("r2se.pipeline")


def shards(data: str | Path, split: str) -> list[Path]:
    man = load_manifest(data)
    out = [Path(data) / sh["path"] for sh in man["shards"] if sh["split"] == split]
    if not out:
        raise FileNotFoundError(f"{data}/manifest.json: no shards of split {split!r}; rebuild with r2se data build")
    return out


def _derived(data: str | Path, derived: str | Path | None) -> Path:
    return Path(derived) if derived is not None else Path(data) / "derived"


def vocabulary(data: str | Path, m: int, seed: int = 0, derived: str | Path | None = None) -> Vocabulary:
    from r2se.bench.build import iter_scenes

    path = _derived(data, derived) / "vocab" / f"m{m}-s{seed}.npz"
    if path.exists():
        return Vocabulary.load(path)
    log.info("fitting a vocabulary of M = %d plans (k-means++, seed %d) on %s/train", m, seed, data)
    voc = build_vocabulary(iter_scenes(data, "train"), m=m, seed=seed)
    voc.save(path)
    return voc


def vocab_hash(poses: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(poses, dtype=np.float64).tobytes()).hexdigest()[:12]


def features(data: str | Path, split: str, seed: int = 0, workers: int | None = None,
             progress: bool = True, derived: str | Path | None = None) -> FeatureSet:
    return build_feature_set(shards(data, split), _derived(data, derived) / "features" / f"{split}-s{seed}.npz",
                             SensorConfig(), seed=seed, workers=workers, progress=progress)


def score_cache(data: str | Path, voc: Vocabulary, split: str, tokens: np.ndarray, workers: int | None = None,
                progress: bool = True, derived: str | Path | None = None) -> np.ndarray:
    """Scores [N, M, 7] aligned with ``tokens`` (built on first use, resumable)."""
    out = _derived(data, derived) / "score_cache" / vocab_hash(voc.poses)
    build_score_cache(data, voc.poses, out, split=split, workers=workers, progress=progress)
    toks, scores = load_score_cache(out, split)
    pos = {t: i for i, t in enumerate(toks)}
    missing = [t for t in tokens if str(t) not in pos]
    if missing:
        raise ValueError(f"{out}/{split}: score cache lacks {len(missing)} scenes (e.g. {missing[0]}); delete it to rebuild")
    return scores[[pos[str(t)] for t in tokens]]


def prebuild_benchmark(preset: str, data: str | Path, seed: int, split: str, sensor_seed: int, workers: int = 1,
                       preset_fields: dict | None = None) -> None:
    """Build benchmark ``preset`` at ``data`` and the features of one of its splits, at the lowest CPU priority
    (nice 19), without progress bars: what ``r2se run`` starts in the background while the generalist trains,
    for the held-out sample its calibrate stage reads later (every file is written atomically, so a prebuild
    that is stopped half-way is completed by the next build). ``preset_fields``: the preset as the caller defines
    it (:meth:`r2se.bench.build.BenchPreset.as_dict`), so that this process builds exactly what the caller would."""
    import os

    from r2se.bench.build import PRESETS, BenchPreset, build

    os.nice(19)
    if preset_fields is not None:
        PRESETS[preset] = BenchPreset(**{**preset_fields, "families": tuple(preset_fields["families"])})
    build(preset, data, seed=seed, workers=workers, progress=False)
    features(data, split, sensor_seed, workers=workers, progress=False)


if __name__ == "__main__":  # python -m r2se.pipeline PRESET DATA SEED SPLIT SENSOR_SEED PRESET_JSON (r2se.run's prebuild)
    import json
    import sys

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    p, d, s, sp, ss, fields = sys.argv[1:7]
    prebuild_benchmark(p, d, int(s), sp, int(ss), preset_fields=json.loads(fields))
