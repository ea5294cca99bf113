"""Reading and writing scenes: ``r2se.scene/1`` JSON (one scene) and the bulk shard format.

JSON is the interchange format (exactly as specified in ``docs/scene_format.md``); a round trip
is lossless: every number is a float64 and Python's ``repr`` of a float64 parses back to the same
bits. The bulk format (``.r2sb``) stores many scenes in one uncompressed ``.npz``: a JSON index
of the strings and scalars plus a handful of flat float64 arrays with offset tables: one file
per shard instead of thousands, ~1.4x smaller than the JSON text and ~2.6x faster to load
(``benchmarks/bench_bulk.py``; figures in ``docs/scene_format.md``; what remains of the load time
is the validation every scene gets), and lossless too (float64 bytes, not text).

All writers write to a temporary file in the target folder and rename it into place, so a file
is either complete or absent.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from r2se.data.scene import (
    AGENT_ARRAY_FIELDS,
    EGO_FIELDS,
    FORMAT,
    AgentTrack,
    EgoTrack,
    Lane,
    MapData,
    ReferenceTrajectory,
    Route,
    Scene,
    SceneFormatError,
    VehicleParams,
    _require,
)

BULK_FORMAT = "r2se.bulk/1"


# ------------------------------------------------------------------------------------------ JSON
def scene_from_dict(obj: Mapping[str, Any], source: str | None = None) -> Scene:
    """Build a validated :class:`Scene` from a parsed ``r2se.scene/1`` object.

    Raises :class:`SceneFormatError` naming ``source`` (a file name) and the field at fault.
    Unknown keys are ignored, except ``meta``, which is carried through.
    """
    try:
        return _scene_from_dict(obj)
    except SceneFormatError as err:
        raise err.with_source(source) if source else err


def _objects(parent: Mapping[str, Any], key: str, prefix: str) -> list[tuple[int, Mapping[str, Any]]]:
    """The list ``parent[key]`` of JSON objects, with their indices; errors name the field."""
    items = _require(parent, key, prefix)
    if not isinstance(items, list):
        raise SceneFormatError(prefix + key, "expected a list of objects")
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise SceneFormatError(f"{prefix}{key}[{i}]", "expected an object")
    return list(enumerate(items))


def _scene_from_dict(obj: Mapping[str, Any]) -> Scene:
    if not isinstance(obj, Mapping):
        raise SceneFormatError("<root>", f"expected a JSON object, got {type(obj).__name__}")
    fmt = _require(obj, "format", "")
    if fmt != FORMAT:
        raise SceneFormatError("format", f"expected {FORMAT!r}, got {fmt!r}")
    ego_obj = _require(obj, "ego", "")
    ego = EgoTrack(**{name: _require(ego_obj, name, "ego.") for name in EGO_FIELDS})
    agents = []
    for i, a in _objects(obj, "agents", ""):
        prefix = f"agents[{i}]."
        agents.append(
            AgentTrack(
                id=_require(a, "id", prefix),
                type=_require(a, "type", prefix),
                length=_require(a, "length", prefix),
                width=_require(a, "width", prefix),
                **{name: _require(a, name, prefix) for name in AGENT_ARRAY_FIELDS},
            )
        )
    map_obj = _require(obj, "map", "")
    lanes = []
    for i, lane in _objects(map_obj, "lanes", "map."):
        prefix = f"map.lanes[{i}]."
        lanes.append(
            Lane(
                id=_require(lane, "id", prefix),
                polygon=_require(lane, "polygon", prefix),
                centerline=_require(lane, "centerline", prefix),
                successors=lane.get("successors", []),
                speed_limit=lane.get("speed_limit"),
            )
        )
    for key in ("drivable_areas", "intersections"):
        if not isinstance(_require(map_obj, key, "map."), list):
            raise SceneFormatError(f"map.{key}", "expected a list of polygons")
    map_data = MapData(
        drivable_areas=tuple(map_obj["drivable_areas"]),
        intersections=tuple(map_obj["intersections"]),
        lanes=tuple(lanes),
    )
    route_obj = _require(obj, "route", "")
    route = Route(
        lane_ids=_require(route_obj, "lane_ids", "route."), centerline=_require(route_obj, "centerline", "route.")
    )
    vehicle_obj = obj.get("vehicle")
    if vehicle_obj is None:
        vehicle = VehicleParams()
    else:
        if not isinstance(vehicle_obj, Mapping):
            raise SceneFormatError("vehicle", "expected an object")
        vehicle = VehicleParams(
            **{
                k: _require(vehicle_obj, k, "vehicle.")
                for k in ("length", "width", "rear_axle_to_center", "wheel_base")
            }
        )
    ref_obj = obj.get("reference")
    reference = None
    if ref_obj is not None:
        reference = ReferenceTrajectory(**{name: _require(ref_obj, name, "reference.") for name in EGO_FIELDS})
    meta = obj.get("meta")
    if meta is not None and not isinstance(meta, Mapping):
        raise SceneFormatError("meta", "expected an object")
    log = obj.get("log")
    return Scene(
        token=_require(obj, "token", ""),
        dt=_require(obj, "dt", ""),
        ego=ego,
        agents=tuple(agents),
        map=map_data,
        route=route,
        vehicle=vehicle,
        log=log,
        reference=reference,
        meta=dict(meta) if meta is not None else None,
    )


def _track_dict(track: Any, names: Sequence[str]) -> dict[str, list[float]]:
    return {name: getattr(track, name).tolist() for name in names}


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The ``r2se.scene/1`` object of ``scene`` (inverse of :func:`scene_from_dict`)."""
    out: dict[str, Any] = {"format": FORMAT, "token": scene.token}
    if scene.log is not None:
        out["log"] = scene.log
    out["dt"] = scene.dt
    v = scene.vehicle
    out["vehicle"] = {
        "length": v.length,
        "width": v.width,
        "rear_axle_to_center": v.rear_axle_to_center,
        "wheel_base": v.wheel_base,
    }
    out["ego"] = _track_dict(scene.ego, EGO_FIELDS)
    out["agents"] = [
        {"id": a.id, "type": a.type, "length": a.length, "width": a.width, **_track_dict(a, AGENT_ARRAY_FIELDS)}
        for a in scene.agents
    ]
    lanes = []
    for lane in scene.map.lanes:
        d: dict[str, Any] = {
            "id": lane.id,
            "polygon": lane.polygon.tolist(),
            "centerline": lane.centerline.tolist(),
            "successors": list(lane.successors),
        }
        if lane.speed_limit is not None:
            d["speed_limit"] = lane.speed_limit
        lanes.append(d)
    out["map"] = {
        "drivable_areas": [p.tolist() for p in scene.map.drivable_areas],
        "intersections": [p.tolist() for p in scene.map.intersections],
        "lanes": lanes,
    }
    out["route"] = {"lane_ids": list(scene.route.lane_ids), "centerline": scene.route.centerline.tolist()}
    if scene.reference is not None:
        out["reference"] = _track_dict(scene.reference, EGO_FIELDS)
    if scene.meta is not None:
        out["meta"] = dict(scene.meta)
    return out


def load_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file. Errors name the file.

    The non-standard tokens NaN / Infinity are parsed (to float) so that the scene validator can
    reject them with the name of the field that holds them.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneFormatError("<file>", "file not found", str(p)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError("<file>", f"cannot read: {exc}", str(p)) from None
    try:
        return json.loads(text)
    except ValueError as exc:
        raise SceneFormatError("<json>", f"invalid JSON: {exc}", str(p)) from None
    except RecursionError:
        raise SceneFormatError("<json>", "nested too deeply to be a scene", str(p)) from None


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read and validate one ``r2se.scene/1`` JSON file."""
    obj = load_json(path)
    if isinstance(obj, Mapping) and "scene" in obj and "format" not in obj:
        obj = obj["scene"]  # a fixture wrapper {"scene": ..., "cases": ...}
    return scene_from_dict(obj, source=str(path))


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: never half-written."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save_npy(path: str | os.PathLike[str], arr: np.ndarray) -> None:
    """``np.save`` through :func:`atomic_write_bytes`."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig: Any, path: str | os.PathLike[str], **kwargs: Any) -> None:
    """A matplotlib figure saved through :func:`atomic_write_bytes` (format from the suffix)."""
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def save_scene(path: str | os.PathLike[str], scene: Scene, indent: int | None = None) -> None:
    atomic_write_bytes(path, json.dumps(scene_to_dict(scene), indent=indent, allow_nan=False).encode("utf-8"))


# ------------------------------------------------------------------------------------------ bulk
class _Packer:
    """Collects rows of a flat float64 table and the offsets that cut it into pieces."""

    def __init__(self, width: int):
        self.width = width
        self.chunks: list[np.ndarray] = []
        self.offsets = [0]

    def add(self, arr: np.ndarray) -> None:
        arr = np.asarray(arr, dtype=np.float64).reshape(-1, self.width)
        self.chunks.append(arr)
        self.offsets.append(self.offsets[-1] + len(arr))

    def arrays(self, name: str) -> dict[str, np.ndarray]:
        data = np.concatenate(self.chunks) if self.chunks else np.zeros((0, self.width))
        return {f"{name}_data": data, f"{name}_off": np.asarray(self.offsets, dtype=np.int64)}


def pack_scenes(scenes: Iterable[Scene], extra: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Columnar arrays of many scenes (the content of a ``.r2sb`` file)."""
    ego, agents, polys, lines, ref = _Packer(8), _Packer(6), _Packer(2), _Packer(2), _Packer(8)
    index: list[dict[str, Any]] = []
    tokens: set[str] = set()
    for s in scenes:
        if s.token in tokens:
            raise SceneFormatError("token", f"duplicate token {s.token!r}: tokens must be unique within a shard")
        tokens.add(s.token)
        ego.add(np.stack([getattr(s.ego, n) for n in EGO_FIELDS], axis=1))
        entry: dict[str, Any] = {
            "token": s.token,
            "log": s.log,
            "dt": s.dt,
            "vehicle": [s.vehicle.length, s.vehicle.width, s.vehicle.rear_axle_to_center, s.vehicle.wheel_base],
            "agents": [],
            "n_drivable": len(s.map.drivable_areas),
            "n_intersections": len(s.map.intersections),
            "lanes": [],
            "route_lane_ids": list(s.route.lane_ids),
            "has_reference": s.reference is not None,
            "meta": dict(s.meta) if s.meta is not None else None,
        }
        for a in s.agents:
            agents.add(np.stack([getattr(a, n) for n in AGENT_ARRAY_FIELDS], axis=1))
            entry["agents"].append([a.id, a.type, a.length, a.width])
        for p in s.map.drivable_areas + s.map.intersections:
            polys.add(p)
        for lane in s.map.lanes:
            polys.add(lane.polygon)
            lines.add(lane.centerline)
            entry["lanes"].append([lane.id, list(lane.successors), lane.speed_limit])
        lines.add(s.route.centerline)
        if s.reference is not None:
            ref.add(np.stack([getattr(s.reference, n) for n in EGO_FIELDS], axis=1))
        index.append(entry)
    out: dict[str, np.ndarray] = {}
    for name, packer in (("ego", ego), ("agents", agents), ("poly", polys), ("line", lines), ("ref", ref)):
        out.update(packer.arrays(name))
    header = {"format": BULK_FORMAT, "scenes": index, "extra": dict(extra or {})}
    out["index_json"] = np.frombuffer(json.dumps(header, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    return out


_WIDTHS = {"ego": 8, "agents": 6, "poly": 2, "line": 2, "ref": 8}


class _Cursor:
    """Reads the pieces of one flat table in order; the offsets are checked before the first read."""

    def __init__(self, arrays: Mapping[str, np.ndarray], name: str, source: str | None):
        for member in (f"{name}_data", f"{name}_off"):
            if member not in arrays:
                raise SceneFormatError(member, "missing member of the shard (re-export it with r2se scene convert)",
                                       source)
        self.data, self.off, self.name = arrays[f"{name}_data"], arrays[f"{name}_off"], name
        w = _WIDTHS[name]
        if self.data.ndim != 2 or self.data.shape[1] != w or self.data.dtype.kind not in "fiu":
            raise SceneFormatError(f"{name}_data", f"expected a numeric table [N, {w}], got {self.data.dtype} "
                                                   f"{list(self.data.shape)}", source)
        off = self.off
        if off.ndim != 1 or off.dtype.kind not in "iu" or len(off) < 1 or off[0] != 0 or off[-1] != len(self.data) \
                or np.any(np.diff(off) < 0):
            raise SceneFormatError(f"{name}_off", f"offsets must be integers rising from 0 to {len(self.data)} "
                                                  "(the shard is corrupt: rebuild or re-export it)", source)
        self.i = 0

    def next(self) -> np.ndarray:
        if self.i + 1 >= len(self.off):
            raise SceneFormatError(f"{self.name}_off", "the index needs more pieces than the offsets hold")
        a, b = self.off[self.i], self.off[self.i + 1]
        self.i += 1
        return self.data[a:b]


def unpack_scenes(arrays: Mapping[str, np.ndarray], source: str | None = None) -> Iterator[Scene]:
    """Inverse of :func:`pack_scenes`; every scene is validated again."""
    raw = arrays.get("index_json") if isinstance(arrays, Mapping) else None
    if raw is None or np.asarray(raw).dtype != np.uint8 or np.asarray(raw).ndim != 1:
        raise SceneFormatError("index_json", "missing, or not the bytes of a JSON index (uint8 [N]); the shard is "
                               "corrupt: rebuild or re-export it", source)
    try:
        header = json.loads(bytes(np.asarray(raw)).decode("utf-8"))
    except (ValueError, TypeError, RecursionError) as exc:
        raise SceneFormatError("index_json", f"unreadable bulk index ({type(exc).__name__}: {exc})",
                               source) from None
    if not isinstance(header, dict) or header.get("format") != BULK_FORMAT:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise SceneFormatError("format", f"expected {BULK_FORMAT!r}, got {got!r}", source)
    if not isinstance(header.get("scenes"), list):
        raise SceneFormatError("index_json.scenes", "expected a list of scene entries", source)
    cur = {n: _Cursor(arrays, n, source) for n in ("ego", "agents", "poly", "line", "ref")}
    seen: set[str] = set()
    for k, entry in enumerate(header["scenes"]):
        if not isinstance(entry, dict):
            raise SceneFormatError(f"index_json.scenes[{k}]", "expected an object", source)
        token = entry.get("token")
        if isinstance(token, str) and token in seen:
            raise SceneFormatError(f"index_json.scenes[{k}].token", f"duplicate token {token!r}: tokens must be "
                                                                    "unique within a shard", source)
        seen.add(token if isinstance(token, str) else "")
        try:
            e = cur["ego"].next()
            ego = EgoTrack(**{n: e[:, i] for i, n in enumerate(EGO_FIELDS)})
            agents = []
            for aid, atype, length, width in entry["agents"]:
                a = cur["agents"].next()
                agents.append(
                    AgentTrack(
                        id=aid,
                        type=atype,
                        length=length,
                        width=width,
                        **{n: a[:, i] for i, n in enumerate(AGENT_ARRAY_FIELDS)},
                    )
                )
            drivable = tuple(cur["poly"].next() for _ in range(entry["n_drivable"]))
            inters = tuple(cur["poly"].next() for _ in range(entry["n_intersections"]))
            lanes = tuple(
                Lane(id=lid, polygon=cur["poly"].next(), centerline=cur["line"].next(), successors=succ, speed_limit=sl)
                for lid, succ, sl in entry["lanes"]
            )
            route = Route(lane_ids=entry["route_lane_ids"], centerline=cur["line"].next())
            reference = None
            if entry["has_reference"]:
                r = cur["ref"].next()
                reference = ReferenceTrajectory(**{n: r[:, i] for i, n in enumerate(EGO_FIELDS)})
            yield Scene(
                token=entry["token"],
                dt=entry["dt"],
                ego=ego,
                agents=tuple(agents),
                map=MapData(drivable_areas=drivable, intersections=inters, lanes=lanes),
                route=route,
                vehicle=VehicleParams(*entry["vehicle"]),
                log=entry["log"],
                reference=reference,
                meta=entry["meta"],
            )
        except SceneFormatError as err:
            raise SceneFormatError(f"scene {entry.get('token')!r}: {err.field}", err.problem, source) from None
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SceneFormatError(f"index_json.scenes[{k}]", f"malformed entry ({type(exc).__name__}: {exc}); "
                                   "the shard is corrupt: rebuild or re-export it", source) from None
    for name, c in cur.items():
        if c.i != len(c.off) - 1:
            raise SceneFormatError(f"{name}_off", f"holds {len(c.off) - 1} pieces but the index uses {c.i}", source)


def save_bulk(path: str | os.PathLike[str], scenes: Iterable[Scene], extra: Mapping[str, Any] | None = None) -> int:
    """Write scenes to one ``.r2sb`` shard (atomic). Returns the number of scenes written.

    The zip members get a fixed timestamp, so equal scenes give equal bytes (``np.savez`` would
    stamp the current time).
    """
    arrays = pack_scenes(scenes, extra)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    atomic_write_bytes(path, buf.getvalue())
    return len(json.loads(bytes(arrays["index_json"]).decode("utf-8"))["scenes"])


def load_bulk(path: str | os.PathLike[str]) -> list[Scene]:
    """Read all scenes of a ``.r2sb`` shard."""
    p = str(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise SceneFormatError("<file>", "file not found", p) from None
    except Exception as exc:  # zip, npy-header and member errors of a damaged or foreign file
        raise SceneFormatError("<file>", f"not a readable {BULK_FORMAT} shard ({type(exc).__name__}: {exc})",
                               p) from None
    return list(unpack_scenes(arrays, source=p))


def json_dir_to_bulk(src_dir: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Convert every ``*.json`` scene in ``src_dir`` (sorted by name) into one shard."""
    files = sorted(Path(src_dir).glob("*.json"))
    scenes, seen = [], {}
    for f in files:
        s = load_scene(f)
        if s.token in seen:
            raise SceneFormatError("token", f"duplicate token {s.token!r} (also in {seen[s.token]}): tokens must be "
                                            "unique within a shard", str(f))
        seen[s.token] = f.name
        scenes.append(s)
    return save_bulk(dst, scenes)


def bulk_to_json_dir(src: str | os.PathLike[str], dst_dir: str | os.PathLike[str]) -> int:
    """Write every scene of a shard as ``<token>.json`` into ``dst_dir``."""
    scenes = load_bulk(src)  # tokens are validated safe file names, unique within the shard
    out = Path(dst_dir)
    for s in scenes:
        path = out / f"{s.token}.json"
        if path.resolve().parent != out.resolve():  # defence in depth: never write outside dst_dir
            raise SceneFormatError("token", f"{s.token!r} would be written outside {out}", str(src))
        save_scene(path, s)
    return len(scenes)
