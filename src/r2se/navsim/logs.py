"""NAVSIM / OpenScene log pickles and nuPlan maps into ``r2se.scene/1`` scenes.

A log is ``<navsim_logs>/<split>/<log_name>.pkl``: a pickled list of frame dicts at 2 Hz. The
fields r2se reads, as navsim reads them (``navsim/common/dataclasses.py``: ``Scene._build_ego_status``,
``Scene._build_annotations``, ``Scene.from_scene_dict_list``; ``navsim/planning/scenario_builder/
navsim_scenario_utils.py``: ``gt_boxes_oriented_box``, ``annotations_to_detection_tracks``):

* ``token``, ``timestamp`` [µs], ``log_name``, ``scene_token``, ``map_location``;
* ``ego2global_translation`` [3] (the rear axle, m) and ``ego2global_rotation`` (quaternion w, x,
  y, z; heading = its yaw); ``ego_dynamic_state`` [vx, vy, ax, ay] in the ego frame;
  ``driving_command`` (one-hot);
* ``anns``: ``gt_boxes`` [N, 7] (x, y, z, length, width, height, heading in the ego rear-axle
  frame), ``gt_names`` (vehicle, pedestrian, bicycle, traffic_cone, barrier, czone_sign,
  generic_object), ``gt_velocity_3d`` [N, 3] (ego frame), ``track_tokens``, ``instance_tokens``;
* ``roadblock_ids`` (the route: roadblock and roadblock-connector ids), ``traffic_lights``
  [(lane_connector_id, is_red)].

Scenes are cut as ``navsim.common.dataloader.filter_scenes`` cuts them (:class:`SceneFilter`):
windows of ``num_history_frames + num_future_frames`` frames every ``frame_interval`` frames, the
token that of the current frame (index ``num_history_frames - 1``), windows too short or (with
``has_route``) without roadblock ids at the current frame dropped, optional log and token lists.

Each scene is recentred on an origin (the current ego position rounded to whole metres, kept in
``meta.navsim.origin``) so that coordinates stay small; subtracting and adding a nearby whole
number is exact in float64, so the writer (:mod:`r2se.navsim.export`) restores the UTM values bit
for bit. The map is cropped to ``radius`` m around the ego's logged path (NAVSIM's metric cache
uses 100 m). The route centerline is derived as PDM-Closed derives it: a shortest path over the
lane graph restricted to the route's roadblocks, from the ego's lane to the furthest roadblock.
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import shapely

from r2se.data.scene import OBJECT_TYPES, AgentTrack, EgoTrack, Lane, MapData, Route, Scene
from r2se.navsim.maps import NuPlanMap, find_map, read_map

log = logging.getLogger("r2se.navsim")
FRAME_DT_S = 0.5


class NavsimFormatError(ValueError):
    """A log file or frame that is not what NAVSIM writes (names the file, the frame and the field)."""


@dataclass(frozen=True)
class SceneFilter:
    """navsim's ``SceneFilter`` (``navsim/common/dataclasses.py``), the fields that cut and select scenes."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None  # None: num_frames (non-overlapping windows), as navsim
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        from r2se.config import ConfigError

        if self.frame_interval is None:
            object.__setattr__(self, "frame_interval", self.num_frames)
        if self.num_history_frames < 1 or self.num_future_frames < 8 or self.frame_interval < 1:
            raise ConfigError(f"scene filter: num_history_frames {self.num_history_frames} (>= 1), num_future_frames "
                              f"{self.num_future_frames} (>= 8: the scorer needs the logged 4 s) and frame_interval "
                              f"{self.frame_interval} (>= 1)")
        for name in ("log_names", "tokens"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, tuple(str(x) for x in v))

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


def load_scene_filter(path: str | Path) -> SceneFilter:
    """A navsim scene-filter YAML (e.g. ``navtest.yaml``, ``navtrain.yaml``); Hydra keys are ignored."""
    import yaml

    from r2se.config import ConfigError

    try:
        d = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read the scene filter ({exc})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: expected a mapping (navsim's SceneFilter fields)")
    known = set(SceneFilter.__dataclass_fields__)
    ignored = sorted(k for k in d if k not in known and not k.startswith("_"))
    if ignored:
        log.warning("%s: scene-filter fields r2se does not use: %s", path, ignored)
    try:
        return SceneFilter(**{k: v for k, v in d.items() if k in known})
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def quaternion_yaw(q) -> float:
    """Yaw [rad] of a quaternion (w, x, y, z), as pyquaternion's ``yaw_pitch_roll[0]``."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quaternion(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


_FRAME_KEYS = ("token", "timestamp", "log_name", "map_location", "ego2global_translation", "ego2global_rotation",
               "ego_dynamic_state", "anns", "roadblock_ids")
_ANN_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "track_tokens")


def check_frame(frame: Any, where: str) -> None:
    """NavsimFormatError naming ``where`` (file and frame) and the field when a frame lacks what r2se reads."""
    if not isinstance(frame, dict):
        raise NavsimFormatError(f"{where}: expected a frame dict, got {type(frame).__name__}")
    for k in _FRAME_KEYS:
        if k not in frame:
            raise NavsimFormatError(f"{where}: field {k!r} missing (a NAVSIM/OpenScene log frame has it)")
    if not isinstance(frame["anns"], dict):
        raise NavsimFormatError(f"{where}: field 'anns': expected a dict")
    for k in _ANN_KEYS:
        if k not in frame["anns"]:
            raise NavsimFormatError(f"{where}: field 'anns.{k}' missing")
    n = len(frame["anns"]["gt_names"])
    boxes = np.asarray(frame["anns"]["gt_boxes"], dtype=np.float64).reshape(-1, 7) if n else np.zeros((0, 7))
    vel = np.asarray(frame["anns"]["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3) if n else np.zeros((0, 3))
    if len(boxes) != n or len(vel) != n or len(frame["anns"]["track_tokens"]) != n:
        raise NavsimFormatError(f"{where}: field 'anns': gt_boxes {len(boxes)}, gt_velocity_3d {len(vel)}, "
                                f"track_tokens {len(frame['anns']['track_tokens'])} and gt_names {n} rows differ")
    for k, size in (("ego2global_translation", 3), ("ego2global_rotation", 4), ("ego_dynamic_state", 4)):
        v = np.asarray(frame[k], dtype=np.float64).reshape(-1)
        if len(v) < size or not np.isfinite(v[:size]).all():
            raise NavsimFormatError(f"{where}: field {k!r}: expected {size} finite numbers, got {v.tolist()}")


def read_log(path: str | Path) -> list[dict]:
    """The frames of one log pickle (restricted unpickler: loading runs no code)."""
    from r2se.navsim.pickles import load

    frames = load(path)
    if not isinstance(frames, list):
        raise NavsimFormatError(f"{path}: expected a list of frame dicts, got {type(frames).__name__}")
    for i, f in enumerate(frames):
        check_frame(f, f"{path}: frame {i}")
    return frames


def windows(frames: list[dict], filt: SceneFilter) -> Iterator[tuple[int, list[dict]]]:
    """(start, frames) of the windows navsim's ``filter_scenes`` makes of one log (before the token filter)."""
    n = filt.num_frames
    for i in range(0, len(frames), filt.frame_interval):
        win = frames[i:i + n]
        if len(win) < n:
            continue
        if filt.has_route and len(win[filt.num_history_frames - 1]["roadblock_ids"]) == 0:
            continue
        yield i, win


class SkipScene(Exception):
    """A window that cannot become a scene (the reason is counted and logged, not an error)."""


def _ring(poly: shapely.Polygon, origin: np.ndarray) -> np.ndarray:
    c = shapely.get_coordinates(poly.exterior)[:-1, :2]  # the ring without its closing point
    return c - origin


def route_path(nmap: NuPlanMap, route_blocks: list[str], candidates: list[str], ego_xy: np.ndarray,
               ego_heading: float) -> list[str]:
    """PDM-Closed's route: the ego's lane, then the shortest path (by baseline length) over successors
    within the route's roadblocks to the furthest roadblock of the route reachable."""
    order = {b: i for i, b in enumerate(route_blocks)}
    on_route = [i for i in candidates if nmap.lanes[i].roadblock in order]
    pt = shapely.Point(ego_xy)
    best, best_key = None, None
    for lid in on_route:
        lo = nmap.lanes[lid]
        d = lo.polygon.distance(pt)
        if d > 2.0:
            continue
        bl = lo.baseline
        j = int(np.argmin(((bl - ego_xy) ** 2).sum(1)))
        a, b = bl[max(j - 1, 0)], bl[min(j + 1, len(bl) - 1)]
        dh = abs(_wrap(math.atan2(b[1] - a[1], b[0] - a[0]) - ego_heading))
        if dh > math.pi / 2:
            continue
        key = (round(d, 3), dh)
        if best_key is None or key < best_key:
            best, best_key = lid, key
    if best is None:
        raise SkipScene("ego not on a lane of its route")
    allowed = set(on_route)
    dist, prev = {best: 0.0}, {}
    heap = [(0.0, best)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist.get(u, math.inf):
            continue
        for v in nmap.lanes[u].successors:
            if v not in allowed:
                continue
            nd = d + float(np.linalg.norm(np.diff(nmap.lanes[v].baseline, axis=0), axis=1).sum())
            if nd < dist.get(v, math.inf):
                dist[v], prev[v] = nd, u
                heapq.heappush(heap, (nd, v))
    goal = max(dist, key=lambda n: (order[nmap.lanes[n].roadblock], -dist[n]))
    path = [goal]
    while path[-1] != best:
        path.append(prev[path[-1]])
    return path[::-1]


def frames_to_scene(frames: list[dict], filt: SceneFilter, nmap: NuPlanMap, radius_m: float = 100.0,
                    start: int = 0) -> Scene:
    """One r2se scene from a window of ``filt.num_frames`` frames starting at frame ``start`` of its log
    (SkipScene if it has no usable route)."""
    cur = filt.num_history_frames - 1
    f0 = frames[cur]
    ts0 = int(f0["timestamp"])
    t = np.array([(int(f["timestamp"]) - ts0) * 1e-6 for f in frames])
    if np.any(np.diff(t) <= 0):
        raise NavsimFormatError(f"log {f0['log_name']}, scene {f0['token']}: timestamps do not increase")
    pos = np.array([np.asarray(f["ego2global_translation"], dtype=np.float64)[:2] for f in frames])
    yaw = np.array([quaternion_yaw(np.asarray(f["ego2global_rotation"], dtype=np.float64)[:4]) for f in frames])
    dyn = np.array([np.asarray(f["ego_dynamic_state"], dtype=np.float64)[:4] for f in frames])
    origin = np.round(pos[cur])
    ego = EgoTrack(t=t, x=pos[:, 0] - origin[0], y=pos[:, 1] - origin[1], heading=yaw, vx=dyn[:, 0], vy=dyn[:, 1],
                   ax=dyn[:, 2], ay=dyn[:, 3])

    tracks: dict[str, dict[str, list]] = {}
    for k, f in enumerate(frames):
        a = f["anns"]
        n = len(a["gt_names"])
        if n == 0:
            continue
        boxes = np.asarray(a["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        vel = np.asarray(a["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)
        c, s = math.cos(yaw[k]), math.sin(yaw[k])
        for j in range(n):
            name = str(a["gt_names"][j])
            if name not in OBJECT_TYPES:
                raise NavsimFormatError(f"log {f['log_name']}, frame {f['token']}: anns.gt_names[{j}] = {name!r}; "
                                        f"expected one of {', '.join(OBJECT_TYPES)}")
            bx, by = boxes[j, 0], boxes[j, 1]
            tr = tracks.setdefault(str(a["track_tokens"][j]), {"type": name, "size": boxes[j, 3:5].copy(), "t": [],
                                                               "x": [], "y": [], "h": [], "vx": [], "vy": []})
            tr["t"].append(t[k])
            tr["x"].append(c * bx - s * by + pos[k, 0] - origin[0])
            tr["y"].append(s * bx + c * by + pos[k, 1] - origin[1])
            tr["h"].append(float(_wrap(boxes[j, 6] + yaw[k])))
            tr["vx"].append(c * vel[j, 0] - s * vel[j, 1])
            tr["vy"].append(s * vel[j, 0] + c * vel[j, 1])
    agents = tuple(AgentTrack(id=tid, type=tr["type"], length=float(tr["size"][0]), width=float(tr["size"][1]),
                              t=np.array(tr["t"]), x=np.array(tr["x"]), y=np.array(tr["y"]), heading=np.array(tr["h"]),
                              vx=np.array(tr["vx"]), vy=np.array(tr["vy"])) for tid, tr in tracks.items())

    region = shapely.LineString(pos).buffer(radius_m) if len(pos) > 1 else shapely.Point(pos[0]).buffer(radius_m)
    near = sorted(nmap.lanes_near(region), key=lambda i: (nmap.lanes[i].kind, int(i) if i.isdigit() else 0, i))
    blocks = [str(b) for b in f0["roadblock_ids"]]
    path = route_path(nmap, blocks, near, pos[cur], float(yaw[cur]))
    keep = set(near)
    lanes = tuple(Lane(id=i, polygon=_ring(nmap.lanes[i].polygon, origin), centerline=nmap.lanes[i].baseline - origin,
                       successors=tuple(s for s in nmap.lanes[i].successors if s in keep),
                       speed_limit=nmap.lanes[i].speed_limit) for i in near)
    block_set = set(blocks)
    route_ids = path + [i for i in near if nmap.lanes[i].roadblock in block_set and i not in set(path)]
    line = np.concatenate([nmap.lanes[i].baseline for i in path])
    line = line[np.r_[True, np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9]] - origin

    def crop(d: dict[str, shapely.Polygon]) -> list[tuple[str, shapely.Polygon]]:
        return [(i, p) for i, p in sorted(d.items(), key=lambda kv: (int(kv[0]) if kv[0].isdigit() else 0, kv[0]))
                if p.intersects(region)]

    rbs, cps, its = crop(nmap.roadblocks), crop(nmap.carparks), crop(nmap.intersections)
    drivable = tuple(_ring(p, origin) for _, p in rbs + cps)
    tl = [[str(x[0]), bool(x[1])] for x in f0.get("traffic_lights", []) or []]
    meta = {"navsim": {"log_name": str(f0["log_name"]), "scene_token": str(f0.get("scene_token", "")),
                       "map_location": str(f0["map_location"]), "initial_token": str(f0["token"]),
                       "timestamp_us": ts0, "origin": origin.tolist(), "crs": nmap.crs,
                       "num_history_frames": filt.num_history_frames, "num_future_frames": filt.num_future_frames,
                       "frame_tokens": [str(f["token"]) for f in frames],
                       "driving_command": np.asarray(f0.get("driving_command", []), dtype=np.int64).reshape(-1).tolist(),
                       "roadblock_ids": blocks, "traffic_lights": tl,
                       "lanes": {i: [nmap.lanes[i].kind, nmap.lanes[i].roadblock] for i in near},
                       "drivable_ids": [["roadblock", i] for i, _ in rbs] + [["carpark", i] for i, _ in cps],
                       "intersection_ids": [i for i, _ in its],
                       "instance_tokens": _instance_tokens(frames)},
            # r2se's bookkeeping (mining retrieves normal clips from the same log): family, log seed, frame
            "family": str(f0["map_location"]), "episode_seed": log_seed(str(f0["log_name"])), "frame": int(start)}
    return Scene(token=str(f0["token"]), dt=FRAME_DT_S, ego=ego, agents=agents,
                 map=MapData(drivable_areas=drivable, intersections=tuple(_ring(p, origin) for _, p in its), lanes=lanes),
                 route=Route(lane_ids=tuple(route_ids), centerline=line), log=str(f0["log_name"]), meta=meta)


def log_seed(log_name: str) -> int:
    """A stable non-negative integer id of a log (r2se's ``episode`` column)."""
    import hashlib

    return int(hashlib.sha256(log_name.encode()).hexdigest()[:15], 16)


def _instance_tokens(frames: list[dict]) -> list[list[str]]:
    return [[str(x) for x in f["anns"].get("instance_tokens", [])] for f in frames]


@dataclass
class ConvertResult:
    scenes: int = 0
    logs: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    tokens: list[str] = field(default_factory=list)


def iter_log_scenes(logs_dir: str | Path, maps_root: str | Path, filt: SceneFilter = SceneFilter(),
                    radius_m: float = 100.0, result: ConvertResult | None = None,
                    progress: bool = False) -> Iterator[Scene]:
    """Every scene of every ``*.pkl`` log in ``logs_dir`` that passes ``filt`` (maps read once per location)."""
    from tqdm import tqdm

    logs_dir = Path(logs_dir)
    if not logs_dir.is_dir():
        raise NavsimFormatError(f"{logs_dir}: not a folder of NAVSIM log pickles (navsim_logs/<split>)")
    files = sorted(logs_dir.glob("*.pkl"))
    if filt.log_names is not None:
        names = set(filt.log_names)
        files = [p for p in files if p.stem in names]
    if not files:
        raise NavsimFormatError(f"{logs_dir}: no log pickles (*.pkl){' of the filter' if filt.log_names else ''}")
    res = result if result is not None else ConvertResult()
    tokens = set(filt.tokens) if filt.tokens is not None else None
    maps: dict[str, NuPlanMap] = {}
    for p in tqdm(files, desc="navsim logs", unit="log", disable=not progress):
        frames = read_log(p)
        res.logs += 1
        for start, win in windows(frames, filt):
            tok = str(win[filt.num_history_frames - 1]["token"])
            if tokens is not None and tok not in tokens:
                continue
            loc = str(win[filt.num_history_frames - 1]["map_location"])
            if loc not in maps:
                maps[loc] = read_map(find_map(maps_root, loc))
            try:
                scene = frames_to_scene(win, filt, maps[loc], radius_m, start)
            except SkipScene as exc:
                res.skipped[str(exc)] = res.skipped.get(str(exc), 0) + 1
                log.debug("%s: scene %s skipped: %s", p.name, tok, exc)
                continue
            res.scenes += 1
            res.tokens.append(tok)
            yield scene
            if filt.max_scenes is not None and res.scenes >= filt.max_scenes:
                return


def convert_logs(logs_dir: str | Path, maps_root: str | Path, out: str | Path, split: str | None = None,
                 filt: SceneFilter = SceneFilter(), radius_m: float = 100.0, shard_size: int = 500,
                 progress: bool = False) -> ConvertResult:
    """Convert every scene of ``logs_dir`` and write it to ``out`` (see :func:`write_scenes`)."""
    res = ConvertResult()
    source = {"logs": str(logs_dir), "maps": str(maps_root), "radius_m": radius_m,
              "filter": {k: getattr(filt, k) for k in ("num_history_frames", "num_future_frames", "frame_interval",
                                                        "has_route", "max_scenes")}}
    write_scenes(iter_log_scenes(logs_dir, maps_root, filt, radius_m, res, progress), out, split, res, source,
                 shard_size)
    return res


def convert_metric_cache(cache_dir: str | Path, out: str | Path, split: str | None = None, shard_size: int = 500,
                         progress: bool = False) -> ConvertResult:
    """Every ``metric_cache.pkl`` of a NAVSIM metric cache as r2se scenes, written to ``out``."""
    from tqdm import tqdm

    from r2se.navsim.metric_cache import cache_files, cache_to_scene, load_metric_cache

    res = ConvertResult()
    files = cache_files(cache_dir)

    def scenes() -> Iterator[Scene]:
        for f in tqdm(files, desc="metric caches", unit="scene", disable=not progress):
            sc = cache_to_scene(load_metric_cache(f), token=f.parent.name, log=f.parents[2].name)
            res.scenes += 1
            res.tokens.append(sc.token)
            yield sc

    res.logs = len({f.parents[2].name for f in files})
    write_scenes(scenes(), out, split, res, {"metric_cache": str(cache_dir)}, shard_size)
    return res


def write_scenes(scenes: Iterator[Scene], out: str | Path, split: str | None, res: ConvertResult, source: dict,
                 shard_size: int = 500) -> None:
    """Write converted scenes to ``out``: a benchmark folder's ``split`` (``<out>/<split>/navsim_<k>.r2sb``
    and ``<out>/manifest.json``, merged with the other splits already there; what ``r2se evaluate --data``
    and ``r2se run --set data=`` read) or, without a split, one ``.r2sb`` shard (``out`` ends in .r2sb)
    or a folder of ``r2se.scene/1`` JSON files. A split is replaced only once all of it is written."""
    import json
    import shutil

    from r2se.bench.build import SPLITS
    from r2se.data.io import atomic_write_bytes, save_bulk, save_scene

    out = Path(out)
    if split is None:
        if out.suffix == ".r2sb":
            save_bulk(out, scenes)
        else:
            out.mkdir(parents=True, exist_ok=True)
            for sc in scenes:
                save_scene(out / f"{sc.token}.json", sc)
        return
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: one of {', '.join(SPLITS)}")
    man_path = out / "manifest.json"
    man = json.loads(man_path.read_text()) if man_path.exists() else {
        "format": "r2se.benchmark/1", "preset": "navsim", "seed": None, "config_hash": None, "scenes": {}, "shards": []}
    if man.get("format") != "r2se.benchmark/1":
        raise ValueError(f"{man_path}: not an r2se benchmark manifest")
    stage = out / f".{split}.converting"  # new shards are staged; the old split is replaced only on success
    shutil.rmtree(stage, ignore_errors=True)
    new: list[dict] = []
    batch: list[Scene] = []

    def flush() -> None:
        nonlocal batch
        if batch:
            name = f"navsim_{len(new):04d}.r2sb"
            save_bulk(stage / name, batch)
            new.append({"split": split, "family": "navsim", "path": f"{split}/{name}", "scenes": len(batch)})
            batch = []

    try:
        n = 0
        for sc in scenes:
            batch.append(sc)
            n += 1
            if len(batch) >= shard_size:
                flush()
        flush()
        if n == 0:
            raise NavsimFormatError(f"{source}: no scene passed the filter ({res.logs} logs; skipped: "
                                    f"{res.skipped or 'none'})")
        for sh in man["shards"]:
            if sh["split"] == split:
                (out / sh["path"]).unlink(missing_ok=True)
        (out / split).mkdir(parents=True, exist_ok=True)
        for sh in new:
            (stage / Path(sh["path"]).name).replace(out / sh["path"])
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    man["shards"] = [sh for sh in man["shards"] if sh["split"] != split] + new
    man["scenes"] = {**man.get("scenes", {}), split: n}
    man.setdefault("sources", {})[split] = {**source, "logs_read": res.logs, "skipped": res.skipped}
    atomic_write_bytes(man_path, json.dumps(man, indent=2).encode())
