"""Build the embedded benchmark: presets, splits by episode, parallel resumable shards, manifest.

Layout of a built benchmark (default ``data/<preset>``)::

    manifest.json                 preset, seed, config hash, shards, counts, timing
    train/<family>_<chunk>.r2sb   bulk shards of scenes (r2se.bulk/1)
    val/...  test/...

Every shard is written atomically (temporary file, then rename) with fixed zip timestamps, so
the same preset and seed give the same bytes; a rerun skips shards that exist with the same
config hash, and a shard interrupted mid-way is simply rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from r2se.bench.episode import FAMILIES
from r2se.parallel import run_tasks
from r2se.data.io import atomic_write_bytes, load_bulk, save_bulk

log = logging.getLogger("r2se.data")

SPLITS = ("train", "val", "test")
_SPLIT_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}  # disjoint episode seeds


@dataclass(frozen=True)
class BenchPreset:
    """How much data, per family and split. Validated on construction."""

    name: str
    episodes: dict = field(default_factory=lambda: {"train": 2, "val": 1, "test": 1})  # per family
    episode_s: float = 12.0  # [s] logged per episode (after 1 s warm-up)
    stride_frames: int = 5  # [0.1 s] between window starts (0.5 s)
    episodes_per_shard: int = 2
    families: tuple[str, ...] = tuple(FAMILIES)
    # index of each split's first episode: a held-out preset draws further episodes of a split's own seed
    # stream (``default-heldout``: val episodes 3..11, after the 3 of ``default``), disjoint from its scenes
    first_episode: int = 0

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"BenchPreset {self.name}: unknown families {unknown}; known: {sorted(FAMILIES)}")
        if self.episode_s < 7.1:
            raise ValueError(f"BenchPreset {self.name}: episode_s must be >= 7.1 s (2 s history + 5 s future)")
        if set(self.episodes) != set(SPLITS) or any(int(v) < 0 for v in self.episodes.values()) \
                or not any(int(v) for v in self.episodes.values()):
            raise ValueError(f"BenchPreset {self.name}: episodes needs a count >= 0 for each of {SPLITS}, "
                             "at least one of them > 0")
        if self.first_episode < 0:
            raise ValueError(f"BenchPreset {self.name}: first_episode must be >= 0")
        if self.stride_frames < 1 or self.episodes_per_shard < 1:
            raise ValueError(f"BenchPreset {self.name}: stride_frames and episodes_per_shard must be >= 1")

    def as_dict(self) -> dict:
        """The preset's fields, as the manifest records them and the hash reads them."""
        d = asdict(self)
        if not d["first_episode"]:  # a field added later: every benchmark built before keeps its hash and manifest
            del d["first_episode"]
        return d

    def config_hash(self, seed: int) -> str:
        # format 2: the sound benchmark (curve-speed expert, 1.5 m shoulder, lane-change routes, static
        # objects, causal accelerations, no windows reaching an expert collision)
        blob = json.dumps({"preset": self.as_dict(), "seed": seed, "format": 2}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


PRESETS: dict[str, BenchPreset] = {
    "smoke": BenchPreset("smoke", {"train": 2, "val": 1, "test": 1}, episode_s=12.0, episodes_per_shard=2),
    "default": BenchPreset("default", {"train": 16, "val": 3, "test": 6}, episode_s=30.0, episodes_per_shard=2),
    # navtrain-sized (about 10^5 scenes): for a cluster (--engine ray) and GPUs; configs/large.yaml sets M = 8192
    "large": BenchPreset("large", {"train": 420, "val": 42, "test": 84}, episode_s=30.0, episodes_per_shard=8),
    # default with twice its training episodes (32 per family); its val and test are default's own scenes (the shard
    # files differ only in the preset's hash; benchmarks/same_scenes.py). For the data study (docs/refinement.md):
    # `r2se run --set data=data/default-train2x --set finetune.heldout=data/default-heldout`. Not a run preset
    "default-train2x": BenchPreset("default-train2x", {"train": 32, "val": 3, "test": 6}, episode_s=30.0,
                                   episodes_per_shard=2),
    # a second, larger held-out sample of default's val distribution (val episodes 3..11 per family, about
    # 1,800 scenes), for choosing between whole systems after each was tuned on val (benchmarks/heldout_choice.py);
    # not a run preset: it has no train split
    "default-heldout": BenchPreset("default-heldout", {"train": 0, "val": 9, "test": 0}, episode_s=30.0,
                                   episodes_per_shard=2, first_episode=3),
    # smoke's held-out sample (val episode 1 per family), so that CI exercises the held-out pick end to end
    "smoke-heldout": BenchPreset("smoke-heldout", {"train": 0, "val": 1, "test": 0}, episode_s=12.0,
                                 episodes_per_shard=2, first_episode=1),
}


@dataclass(frozen=True)
class ShardTask:
    split: str
    family: str
    chunk: int
    seeds: tuple[int, ...]
    path: str
    preset: BenchPreset
    config_hash: str


def episode_seed(seed: int, split: str, family: str, i: int) -> int:
    fam = sorted(FAMILIES).index(family)
    return int(seed) * 10_000_019 + _SPLIT_OFFSET[split] + fam * 100_000 + i


def plan_shards(preset: BenchPreset, out: Path, seed: int) -> list[ShardTask]:
    h = preset.config_hash(seed)
    tasks = []
    for split in SPLITS:
        for family in preset.families:
            seeds = [episode_seed(seed, split, family, preset.first_episode + i) for i in range(preset.episodes[split])]
            for c in range(0, len(seeds), preset.episodes_per_shard):
                chunk = c // preset.episodes_per_shard
                tasks.append(ShardTask(split, family, chunk, tuple(seeds[c:c + preset.episodes_per_shard]),
                                       str(out / split / f"{family}_{chunk:03d}.r2sb"), preset, h))
    return tasks


def _shard_done(task: ShardTask) -> bool:
    p = Path(task.path)
    if not p.exists():
        return False
    try:
        with np.load(p, allow_pickle=False) as z:
            header = json.loads(bytes(z["index_json"]).decode("utf-8"))
        return header.get("extra", {}).get("config_hash") == task.config_hash
    except Exception:  # unreadable (e.g. a foreign file): rebuild it
        return False


def build_shard(task: ShardTask) -> dict:
    """Simulate the shard's episodes, cut and score the windows, write the shard."""
    from r2se.bench.episode import run_episode
    from r2se.bench.scenes import RoadGeometry, window_scene

    t0 = time.perf_counter()
    scenes = []
    for s in task.seeds:
        ep = run_episode(task.family, s, task.preset.episode_s)
        roads = RoadGeometry(ep)
        for f0 in roads.valid_windows(ep, task.preset.stride_frames):
            token = f"{task.family}_{s}_{f0:04d}"
            scenes.append(window_scene(ep, roads, f0, token, task.split))
    save_bulk(task.path, scenes, extra={"config_hash": task.config_hash, "split": task.split,
                                        "family": task.family, "seeds": list(task.seeds)})
    return {"path": task.path, "scenes": len(scenes), "seconds": time.perf_counter() - t0}


def _warm_numba() -> None:
    """Run the numba kernels on a tiny input (compiles them, or loads them from the on-disk cache)."""
    from r2se.data.synthetic import plan_set, straight_road
    from r2se.sim.scorer import MetricCache

    MetricCache(straight_road(seed=0, n_agents=2).with_reference(None)).score(plan_set(2))


def build(preset_name: str = "default", out: str | Path | None = None, seed: int = 0, workers: int | None = None,
          progress: bool = True) -> dict:
    """Build (or complete) a benchmark; returns the manifest."""
    if preset_name not in PRESETS:
        raise ValueError(f"unknown preset {preset_name!r}; choose one of {', '.join(PRESETS)}")
    preset = PRESETS[preset_name]
    out = Path(out or Path("data") / preset_name)
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan_shards(preset, out, seed)
    # slowest families first, so that the last shards do not leave a core idle
    cost = {"intersection": 0, "roundabout": 1, "highway": 2, "merge": 3, "racetrack": 4}
    todo = sorted((t for t in tasks if not _shard_done(t)), key=lambda t: (cost.get(t.family, 9), t.split, t.chunk))
    workers = workers or min(len(todo), os.cpu_count() or 1) or 1
    log.info("benchmark %s (seed %d) in %s: %d shards, %d to build, %d workers", preset_name, seed, out, len(tasks),
             len(todo), workers)
    t0 = time.perf_counter()
    if todo and workers > 1:
        import gymnasium  # noqa: F401  (imported once here, shared by the forked workers)
        import highway_env  # noqa: F401

        import r2se.bench.scenes  # noqa: F401
        import r2se.sim.scorer  # noqa: F401

        _warm_numba()  # compile the kernels once here; the forked workers inherit them
    built = run_tasks(build_shard, todo, workers, desc=f"data build {preset_name}", progress=progress,
                      postfix=lambda done: {"scenes": sum(b["scenes"] for b in done)})
    wall = time.perf_counter() - t0
    counts: dict[str, int] = {s: 0 for s in SPLITS}
    shards = []
    for t in tasks:
        with np.load(t.path, allow_pickle=False) as z:
            n = len(json.loads(bytes(z["index_json"]).decode("utf-8"))["scenes"])
        counts[t.split] += n
        shards.append({"split": t.split, "family": t.family, "path": str(Path(t.path).relative_to(out)), "scenes": n,
                       "seeds": list(t.seeds)})
    n_new = sum(b["scenes"] for b in built)
    manifest = {"format": "r2se.benchmark/1", "preset": preset_name, "seed": seed,
                "config_hash": preset.config_hash(seed), "preset_config": preset.as_dict(), "scenes": counts,
                "shards": shards, "built_now": {"shards": len(built), "scenes": n_new, "wall_s": round(wall, 2),
                                                "scenes_per_s": round(n_new / wall, 1) if built and wall > 0 else None,
                                                "workers": workers}}
    mp = out / "manifest.json"
    if not built and mp.exists():  # a complete benchmark: its manifest is kept byte for byte (runs record its hash)
        try:
            old = json.loads(mp.read_text())
        except ValueError:
            old = None
        if isinstance(old, dict) and {k: v for k, v in old.items() if k != "built_now"} == \
                json.loads(json.dumps({k: v for k, v in manifest.items() if k != "built_now"})):
            log.info("benchmark complete: nothing to build; totals %s", counts)
            return {**old, "built_now": manifest["built_now"]}  # this call's statistics, not written
    atomic_write_bytes(mp, json.dumps(manifest, indent=2).encode())
    log.info("built %d new scenes in %.1f s; totals %s", n_new, wall, counts)
    return manifest


def load_manifest(out: str | Path) -> dict:
    p = Path(out) / "manifest.json"
    if not p.exists():
        raise FileNotFoundError(f"{p}: no benchmark here; build one with `r2se data build --out {out}`")
    return json.loads(p.read_text())


def verify_benchmark(out: str | Path) -> dict:
    """The manifest of a benchmark folder, checked: its format, and every shard it lists present and a
    readable shard. ValueError (a SceneFormatError) naming the file and the fix otherwise."""
    from r2se.data.scene import SceneFormatError

    p = Path(out) / "manifest.json"
    try:
        man = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SceneFormatError("<file>", f"no benchmark here; build one with `r2se data build --out {out}`",
                               str(p)) from None
    except (OSError, ValueError, RecursionError) as exc:
        raise SceneFormatError("<file>", f"unreadable manifest ({exc})", str(p)) from None
    if not isinstance(man, dict) or man.get("format") != "r2se.benchmark/1":
        raise SceneFormatError("format", "expected 'r2se.benchmark/1' (write it with r2se data build)", str(p))
    if not isinstance(man.get("shards"), list) or not isinstance(man.get("scenes"), dict):
        raise SceneFormatError("shards", "expected a list of shards and a scenes count per split", str(p))
    for i, sh in enumerate(man["shards"]):
        if not isinstance(sh, dict) or not isinstance(sh.get("path"), str) or sh.get("split") not in SPLITS:
            raise SceneFormatError(f"shards[{i}]", "expected {split, path, ...}", str(p))
        f = (Path(out) / sh["path"]).resolve()
        if Path(out).resolve() not in f.parents:
            raise SceneFormatError(f"shards[{i}].path", f"{sh['path']!r} points outside the benchmark folder", str(p))
        if not f.is_file():
            raise SceneFormatError(f"shards[{i}].path", f"{sh['path']} is missing (an incomplete copy?)", str(p))
    return man


def iter_scenes(out: str | Path, split: str | None = None) -> Iterator:
    """Scenes of a built benchmark, shard by shard (optionally one split)."""
    man = load_manifest(out)
    for sh in man["shards"]:
        if split is None or sh["split"] == split:
            yield from load_bulk(Path(out) / sh["path"])
