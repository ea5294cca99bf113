"""Feature and target sets: what the planner may see, and what only the losses may see, per scene.

Features (the planner's input, :func:`r2se.data.sensors.sense`; never the future):
  bev [N, C, H, W] float32 sensor raster, ego_status [N, 6] float32 (speed, ax, ay, command one-hot).
Targets (ground truth, for the losses and the privileged reference rows):
  boxes [N, A, 6] (x, y, cos, sin, length, width), box_mask [N, A], semantic [N, 3, H, W] uint8,
  expert [N, 8, 3] and reference [N, 8, 3] plans (ego frame at t0; reference NaN when absent).
Bookkeeping: tokens, family, hard, episode (episode seed), frame (window start in the episode).

One ``.npz`` file per split, built from benchmark shards in parallel and written atomically; a
rebuild is skipped when its key (shards + sensor config + seed) matches.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Sequence

import numpy as np

from r2se.data.io import atomic_write_bytes, load_bulk
from r2se.data.plans import expert_plan, reference_plan
from r2se.data.scene import Scene
from r2se.data.sensors import SensorConfig, perception_targets, sense

FORMAT = "r2se.features/1"


@dataclass
class FeatureSet:
    tokens: np.ndarray  # [N] str
    family: np.ndarray  # [N] str
    hard: np.ndarray  # [N] bool
    episode: np.ndarray  # [N] int64 episode seed
    frame: np.ndarray  # [N] int64 window start frame within the episode
    bev: np.ndarray  # [N, C, H, W] float32
    ego_status: np.ndarray  # [N, 6] float32
    boxes: np.ndarray  # [N, A, 6] float32
    box_mask: np.ndarray  # [N, A] bool
    semantic: np.ndarray  # [N, 3, H, W] uint8
    expert: np.ndarray  # [N, 8, 3] float32
    reference: np.ndarray  # [N, 8, 3] float32 (NaN where the scene has no reference)
    key: str = ""

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def fingerprint(self) -> str:
        """Hash of what a model trained on this set saw (tokens + sensor config + seed)."""
        return self.key

    def subset(self, idx: np.ndarray | Sequence[int]) -> "FeatureSet":
        idx = np.asarray(idx, dtype=np.int64)
        kw = {f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "key"}
        return FeatureSet(**kw, key=f"{self.key}[{hashlib.sha256(idx.tobytes()).hexdigest()[:8]}]")

    @classmethod
    def concat(cls, parts: Sequence["FeatureSet"], key: str = "") -> "FeatureSet":
        kw = {f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls) if f.name != "key"}
        return cls(**kw, key=key)

    def save(self, path: str | Path) -> None:
        buf = io.BytesIO()
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "key"}
        meta = {"format": FORMAT, "key": self.key}
        np.savez(buf, **arrays, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "FeatureSet":
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                if meta.get("format") != FORMAT:
                    raise ValueError
                kw = {f.name: z[f.name] for f in fields(cls) if f.name != "key"}
        except (KeyError, ValueError, OSError) as exc:
            raise ValueError(f"{path}: not an {FORMAT} feature set ({exc or 'wrong format field'}); "
                             f"rebuild it with build_feature_set") from None
        return cls(**kw, key=str(meta["key"]))


def scene_features(scene: Scene, cfg: SensorConfig = SensorConfig(), seed: int = 0) -> dict[str, np.ndarray]:
    """One scene's features and targets (arrays without the leading N)."""
    frame = sense(scene, cfg, seed)
    tgt = perception_targets(scene, cfg)
    meta = scene.meta or {}
    ref = reference_plan(scene) if scene.reference is not None else np.full((8, 3), np.nan)
    return {
        "tokens": np.asarray(scene.token), "family": np.asarray(str(meta.get("family", ""))),
        "hard": np.asarray(bool(meta.get("hard", False))),
        "episode": np.asarray(int(meta.get("episode_seed", -1)), dtype=np.int64),
        "frame": np.asarray(int(meta.get("frame", -1)), dtype=np.int64),
        "bev": frame.bev.astype(np.float32), "ego_status": frame.ego_status.astype(np.float32),
        "boxes": tgt.boxes.astype(np.float32), "box_mask": tgt.mask.astype(bool),
        "semantic": (tgt.semantic > 0.5).astype(np.uint8),
        "expert": expert_plan(scene).astype(np.float32), "reference": ref.astype(np.float32),
    }


def features_of_scenes(scenes: Sequence[Scene], cfg: SensorConfig = SensorConfig(), seed: int = 0,
                       key: str = "") -> FeatureSet:
    rows = [scene_features(s, cfg, seed) for s in scenes]
    if not rows:
        raise ValueError("features_of_scenes: no scenes")
    kw = {f.name: np.stack([r[f.name] for r in rows]) for f in fields(FeatureSet) if f.name != "key"}
    return FeatureSet(**kw, key=key)


def _key(shards: Sequence[Path], cfg: SensorConfig, seed: int) -> str:
    h = hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True).encode())
    h.update(str(seed).encode())
    for p in shards:
        h.update(f"{Path(p).name}:{Path(p).stat().st_size}".encode())
    return h.hexdigest()[:16]


def _shard_features(path: str) -> tuple[str, FeatureSet]:
    from r2se.parallel import shared

    return path, features_of_scenes(load_bulk(path), shared()["cfg"], shared()["seed"])


def build_feature_set(shards: Sequence[str | Path], out: str | Path, cfg: SensorConfig = SensorConfig(),
                      seed: int = 0, workers: int | None = None, progress: bool = True) -> FeatureSet:
    """Features of every scene in ``shards`` (in shard order) cached at ``out``; reused when the key matches."""
    from r2se.parallel import run_tasks

    shards = [Path(p) for p in shards]
    key = _key(shards, cfg, seed)
    out = Path(out)
    if out.exists():
        try:
            fs = FeatureSet.load(out)
            if fs.key == key:
                return fs
        except ValueError:
            pass
    done = dict(run_tasks(_shard_features, [str(p) for p in shards], workers, desc=f"features {out.stem}",
                          progress=progress, shared={"cfg": cfg, "seed": seed}))
    fs = FeatureSet.concat([done[str(p)] for p in shards], key=key)
    fs.save(out)
    return fs
