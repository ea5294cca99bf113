"""NAVSIM v1.1 metric caches, read without running code, into the r2se scorer's inputs (and written).

A metric cache is ``<cache>/<log_name>/<scenario_type>/<token>/metric_cache.pkl``:
``lzma.compress(pickle.dumps(MetricCache), preset=0)``, indexed by ``<cache>/metadata/*.csv`` (a
header line, then one file path per line). ``MetricCache`` (navsim v1.1,
``navsim/planning/metric_caching/metric_cache.py``, filled by ``metric_cache_processor.py``) holds

* ``file_path``; ``trajectory``: PDM-Closed's output, an ``InterpolatedTrajectory`` of ``EgoState``;
* ``ego_state``: the current ``EgoState`` (``_car_footprint`` a ``CarFootprint`` centred on the box,
  with ``VehicleParameters``; ``_dynamic_car_state`` with rear-axle velocity and acceleration in
  the ego frame; ``_time_point``);
* ``observation``: a ``PDMObservation`` whose ``_occupancy_maps`` are 51 ``PDMOccupancyMap`` (10 Hz,
  0 ... 5 s; tokens = track tokens, geometries = box polygons FL, RL, RR, FR) and whose
  ``_unique_objects`` are each track at its first appearance (``Agent`` / ``StaticObject``: type,
  ``OrientedBox``, velocity in the global frame);
* ``centerline``: a ``PDMPath`` of ``StateSE2``; ``route_lane_ids``;
* ``drivable_area_map``: a ``PDMDrivableMap`` (tokens, ``SemanticMapLayer`` types, polygons).

How each class pickles (nuplan-devkit and navsim sources): ``InterpolatedTrajectory``, ``PDMPath``,
``PDMOccupancyMap``, ``PDMDrivableMap`` and ``VehicleParameters`` through ``__reduce__`` with their
constructor arguments; enums as ``Class(value)``; shapely geometries as ``shapely.io.from_wkb(wkb)``;
everything else (the dataclasses and plain classes) by the default protocol: the class, then its
``__dict__``. The reader maps exactly these classes to plain stand-ins (:class:`State` keeps the
``__dict__``, :class:`Args` the constructor arguments) and refuses every other global, so reading
a cache runs no code. The writer pickles the same stand-ins under navsim's and nuPlan's module
paths, so a cache r2se writes has the structure navsim's own caching writes.

:func:`cache_to_scene` turns a cache into an r2se scene (recentred on the rounded ego position,
as :mod:`r2se.navsim.logs`): the ego at t0, every track at the 51 frames (centre and heading from
its polygon), the drivable map's polygons (roadblocks, car parks and drivable areas as drivable,
intersections, lanes and lane connectors as lanes), the route, and PDM-Closed's trajectory as the
scene's ``reference`` (so EP is normalised against the cache's own PDM-Closed, as NAVSIM does). A
cache has no lane centerlines and no ego history: lanes get the long axis of their polygon as a
two-point centerline (the scorer uses lane polygons only), and the ego track is the current state.
"""

from __future__ import annotations

import io
import lzma
import math
import pickle
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import shapely

from r2se.data.scene import (OBJECT_TYPES, AgentTrack, EgoTrack, Lane, MapData, ReferenceTrajectory, Route, Scene,
                             VehicleParams)
from r2se.navsim.pickles import ForeignPickleError, RestrictedUnpickler

_AS = "nuplan.common.actor_state."
_PDM = "navsim.planning.simulation.planner.pdm_planner."
# default-pickled classes (their __dict__ is the state)
STATE_CLASSES = [
    ("navsim.planning.metric_caching.metric_cache", "MetricCache"),
    (_PDM + "observation.pdm_observation", "PDMObservation"),
    (_AS + "ego_state", "EgoState"), (_AS + "car_footprint", "CarFootprint"),
    (_AS + "dynamic_car_state", "DynamicCarState"), (_AS + "oriented_box", "OrientedBox"),
    (_AS + "state_representation", "StateSE2"), (_AS + "state_representation", "StateVector2D"),
    (_AS + "state_representation", "TimePoint"), (_AS + "state_representation", "Point2D"),
    (_AS + "agent", "Agent"), (_AS + "static_object", "StaticObject"), (_AS + "scene_object", "SceneObjectMetadata"),
]
# classes pickled through __reduce__ with constructor arguments (their argument names)
ARGS_CLASSES = {
    ("nuplan.planning.simulation.trajectory.interpolated_trajectory", "InterpolatedTrajectory"): ("trajectory",),
    (_PDM + "utils.pdm_path", "PDMPath"): ("discrete_path",),
    (_PDM + "observation.pdm_occupancy_map", "PDMOccupancyMap"): ("tokens", "geometries", "node_capacity"),
    (_PDM + "observation.pdm_occupancy_map", "PDMDrivableMap"): ("tokens", "map_types", "geometries", "node_capacity"),
    (_AS + "vehicle_parameters", "VehicleParameters"): ("width", "front_length", "rear_length",
                                                         "cog_position_from_rear_axle", "wheel_base", "vehicle_name",
                                                         "vehicle_type", "height"),
    (_AS + "tracked_objects_types", "TrackedObjectType"): ("value",),
    ("nuplan.common.maps.maps_datatypes", "SemanticMapLayer"): ("value",),
}
TRACKED_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object", "ego")
LAYER = {"LANE": 0, "INTERSECTION": 1, "DRIVABLE_AREA": 5, "LANE_CONNECTOR": 11, "CARPARK_AREA": 15, "ROADBLOCK": 17}
DRIVABLE_TYPES = (LAYER["ROADBLOCK"], LAYER["CARPARK_AREA"], LAYER["DRIVABLE_AREA"])
LANE_TYPES = (LAYER["LANE"], LAYER["LANE_CONNECTOR"])


class CacheFormatError(ValueError):
    """A metric cache that is not what navsim writes (names the file and the field)."""


class State:
    """Stand-in of a default-pickled class: ``__dict__`` as pickled (``_r2se_class`` names the original)."""

    _r2se_class: tuple[str, str] = ("", "")

    def __init__(self, **attrs: Any):
        self.__dict__.update(attrs)

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            d, slots = state
            self.__dict__.update(d or {})
            self.__dict__.update(slots or {})
        elif isinstance(state, dict):
            self.__dict__.update(state)
        else:
            raise ForeignPickleError(f"{self._r2se_class[1]}: unexpected state {type(state).__name__}")

    def __repr__(self) -> str:
        return f"<{self._r2se_class[1]} {sorted(self.__dict__)}>"


class Args:
    """Stand-in of a class pickled with its constructor arguments (``args``; named by ``_r2se_fields``)."""

    _r2se_class: tuple[str, str] = ("", "")
    _r2se_fields: tuple[str, ...] = ()

    def __init__(self, *args: Any):
        self.args = args

    def __getattr__(self, name: str) -> Any:
        fields = type(self)._r2se_fields
        if name in fields and fields.index(name) < len(self.__dict__.get("args", ())):
            return self.__dict__["args"][fields.index(name)]
        raise AttributeError(name)

    def __reduce__(self):
        return type(self), tuple(self.args)

    def __repr__(self) -> str:
        return f"<{self._r2se_class[1]} {len(self.args)} args>"


STAND_INS: dict[tuple[str, str], type] = {}
for _key in STATE_CLASSES:
    STAND_INS[_key] = type(_key[1], (State,), {"_r2se_class": _key})
for _key, _fields in ARGS_CLASSES.items():
    STAND_INS[_key] = type(_key[1], (Args,), {"_r2se_class": _key, "_r2se_fields": _fields})
_EXTRA = {("shapely.io", "from_wkb"): shapely.from_wkb, ("shapely.wkb", "loads"): shapely.from_wkb,
          ("pathlib", "PosixPath"): Path, ("pathlib", "Path"): Path}


def new(key: str, **attrs) -> State:
    """A stand-in of the default-pickled class named ``key`` (the class name) with ``attrs``."""
    return next(c for (m, n), c in STAND_INS.items() if n == key)(**attrs)


def make(key: str, *args) -> Args:
    return next(c for (m, n), c in STAND_INS.items() if n == key)(*args)


class CacheUnpickler(RestrictedUnpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in STAND_INS:
            return STAND_INS[(module, name)]
        if (module, name) in _EXTRA:
            return _EXTRA[(module, name)]
        return super().find_class(module, name)


def load_metric_cache(path: str | Path) -> State:
    """One ``metric_cache.pkl`` (lzma + pickle) as stand-ins; CacheFormatError naming the file otherwise."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CacheFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        data = lzma.decompress(raw) if raw[:6] == b"\xfd7zXZ\x00" else raw
    except lzma.LZMAError as exc:
        raise CacheFormatError(f"{path}: damaged lzma stream ({exc})") from None
    try:
        obj = CacheUnpickler(io.BytesIO(data)).load()
    except ForeignPickleError as exc:
        raise CacheFormatError(f"{path}: {exc}") from None
    except Exception as exc:
        raise CacheFormatError(f"{path}: not a readable metric cache ({type(exc).__name__}: {str(exc)[:200]})") from None
    if type(obj).__name__ != "MetricCache" or not isinstance(obj, State):
        raise CacheFormatError(f"{path}: holds a {type(obj).__name__}, not navsim's MetricCache")
    return obj


def _req(obj: Any, name: str, where: str) -> Any:
    d = obj.__dict__ if isinstance(obj, State) else {}
    if isinstance(obj, Args):
        try:
            return getattr(obj, name)
        except AttributeError:
            pass
    elif name in d:
        return d[name]
    raise CacheFormatError(f"{where}: field {name!r} missing (has {sorted(d) if d else type(obj).__name__})")


def _se2(s: Any, where: str) -> tuple[float, float, float]:
    return float(_req(s, "x", where)), float(_req(s, "y", where)), float(_req(s, "heading", where))


def _vec(v: Any, where: str) -> tuple[float, float]:
    return float(_req(v, "_x", where)), float(_req(v, "_y", where))


def _ego(es: Any, where: str) -> tuple[np.ndarray, int, VehicleParams]:
    """([x, y, heading, vx, vy, ax, ay] rear axle / ego frame, time [µs], vehicle) of an EgoState."""
    fp = _req(es, "_car_footprint", where)
    cx, cy, h = _se2(_req(fp, "_center", where + "._car_footprint"), where + "._car_footprint._center")
    dyn = _req(es, "_dynamic_car_state", where)
    d = float(_req(dyn, "_rear_axle_to_center_dist", where + "._dynamic_car_state"))
    vx, vy = _vec(_req(dyn, "_rear_axle_velocity_2d", where), where + "._rear_axle_velocity_2d")
    ax, ay = _vec(_req(dyn, "_rear_axle_acceleration_2d", where), where + "._rear_axle_acceleration_2d")
    t = int(_req(_req(es, "_time_point", where), "time_us", where + "._time_point"))
    vp = _req(fp, "_vehicle_parameters", where + "._car_footprint")
    fl, rl = float(vp.front_length), float(vp.rear_length)
    veh = VehicleParams(length=fl + rl, width=float(vp.width), rear_axle_to_center=(fl - rl) / 2.0,
                        wheel_base=float(vp.wheel_base))
    return np.array([cx - d * math.cos(h), cy - d * math.sin(h), h, vx, vy, ax, ay]), t, veh


def _ring(g: Any, origin: np.ndarray) -> np.ndarray:
    poly = g if isinstance(g, shapely.Polygon) else max(getattr(g, "geoms", [g]), key=lambda p: p.area)
    return shapely.get_coordinates(poly.exterior)[:-1, :2] - origin


def _long_axis(g: Any, origin: np.ndarray) -> np.ndarray:
    r = shapely.get_coordinates(shapely.minimum_rotated_rectangle(g))[:4, :2]
    e1, e2 = r[1] - r[0], r[2] - r[1]
    if np.hypot(*e1) >= np.hypot(*e2):
        a, b = (r[0] + r[3]) / 2, (r[1] + r[2]) / 2
    else:
        a, b = (r[0] + r[1]) / 2, (r[2] + r[3]) / 2
    return np.array([a, b]) - origin


def cache_to_scene(mc: State, token: str, log: str | None = None) -> Scene:
    """The r2se scene a metric cache describes (see the module docstring for what it holds)."""
    where = f"metric cache {token}"
    ego0, t0, vehicle = _ego(_req(mc, "ego_state", where), where + ".ego_state")
    origin = np.round(ego0[:2])
    ego = EgoTrack(t=np.zeros(1), x=ego0[None, 0] - origin[0], y=ego0[None, 1] - origin[1], heading=ego0[None, 2],
                   vx=ego0[None, 3], vy=ego0[None, 4], ax=ego0[None, 5], ay=ego0[None, 6])
    traj = _req(_req(mc, "trajectory", where), "trajectory", where + ".trajectory")
    states = [_ego(s, f"{where}.trajectory[{i}]")[:2] for i, s in enumerate(traj)]
    ref = np.array([s for s, _ in states])
    rt = (np.array([t for _, t in states], dtype=np.int64) - t0) * 1e-6  # integer µs first: exact differences
    reference = ReferenceTrajectory(t=rt, x=ref[:, 0] - origin[0], y=ref[:, 1] - origin[1], heading=ref[:, 2],
                                    vx=ref[:, 3], vy=ref[:, 4], ax=ref[:, 5], ay=ref[:, 6])

    obs = _req(mc, "observation", where)
    maps = _req(obs, "_occupancy_maps", where + ".observation")
    unique = _req(obs, "_unique_objects", where + ".observation")
    tracks: dict[str, dict[str, list]] = {}
    for k, om in enumerate(maps):
        toks, geoms = _req(om, "tokens", f"{where}.observation._occupancy_maps[{k}]"), om.geometries
        for tok, g in zip(toks, geoms):
            if tok not in unique:  # e.g. a red-light polygon: not a track
                continue
            c = shapely.get_coordinates(g)[:4, :2]  # FL, RL, RR, FR
            fwd = (c[0] + c[3]) / 2 - (c[1] + c[2]) / 2
            tr = tracks.setdefault(str(tok), {"t": [], "x": [], "y": [], "h": []})
            ctr = c.mean(axis=0)
            tr["t"].append(round(k * 0.1, 10))
            tr["x"].append(ctr[0] - origin[0])
            tr["y"].append(ctr[1] - origin[1])
            tr["h"].append(math.atan2(fwd[1], fwd[0]))
    agents = []
    for tok, tr in tracks.items():
        obj = unique[tok]
        w = f"{where}.observation._unique_objects[{tok}]"
        kind = int(_req(_req(obj, "_tracked_object_type", w), "value", w + "._tracked_object_type"))
        name = TRACKED_TYPES[kind] if 0 <= kind < len(TRACKED_TYPES) else "?"
        if name not in OBJECT_TYPES:
            raise CacheFormatError(f"{w}._tracked_object_type = {kind} ({name}): expected one of {', '.join(OBJECT_TYPES)}")
        box = _req(obj, "_box", w)
        vel = obj.__dict__.get("_velocity") or obj.__dict__.get("velocity")
        vx, vy = _vec(vel, w + "._velocity") if vel is not None else (0.0, 0.0)
        n = len(tr["t"])
        agents.append(AgentTrack(id=tok, type=name, length=float(_req(box, "_length", w + "._box")),
                                 width=float(_req(box, "_width", w + "._box")), t=np.array(tr["t"]),
                                 x=np.array(tr["x"]), y=np.array(tr["y"]), heading=np.unwrap(np.array(tr["h"])),
                                 vx=np.full(n, vx), vy=np.full(n, vy)))

    dm = _req(mc, "drivable_area_map", where)
    toks, types, geoms = dm.tokens, [int(t.value) for t in dm.map_types], dm.geometries
    drivable, inter, lanes = [], [], []
    for tok, ty, g in zip(toks, types, geoms):
        if ty in DRIVABLE_TYPES:
            drivable.append(_ring(g, origin))
        elif ty == LAYER["INTERSECTION"]:
            inter.append(_ring(g, origin))
        elif ty in LANE_TYPES:
            lanes.append(Lane(id=str(tok), polygon=_ring(g, origin), centerline=_long_axis(g, origin)))
    lane_ids = {lane.id for lane in lanes}
    route_ids = [str(i) for i in _req(mc, "route_lane_ids", where) if str(i) in lane_ids]
    path = _req(_req(mc, "centerline", where), "discrete_path", where + ".centerline")
    line = np.array([_se2(s, f"{where}.centerline[{i}]")[:2] for i, s in enumerate(path)]) - origin
    meta = {"navsim": {"source": "metric_cache", "origin": origin.tolist(), "timestamp_us": int(t0)}}
    return Scene(token=token, dt=0.1, ego=ego, agents=tuple(agents), map=MapData(tuple(drivable), tuple(inter),
                 tuple(lanes)), route=Route(tuple(route_ids), line), vehicle=vehicle, log=log, reference=reference,
                 meta=meta)


def cache_files(cache_dir: str | Path) -> list[Path]:
    """The ``metric_cache.pkl`` files of a cache: from ``metadata/*.csv`` when present (paths re-rooted
    at ``cache_dir``: the last four parts), else every ``*/*/*/metric_cache.pkl``."""
    root = Path(cache_dir)
    if not root.is_dir():
        raise CacheFormatError(f"{root}: not a metric-cache folder")
    files: list[Path] = []
    for csv in sorted((root / "metadata").glob("*.csv")):
        lines = csv.read_text(encoding="utf-8").splitlines()[1:]
        files += [root.joinpath(*Path(line.strip()).parts[-4:]) for line in lines if line.strip()]
    if not files:
        files = sorted(root.glob("*/*/*/metric_cache.pkl"))
    if not files:
        raise CacheFormatError(f"{root}: no metric_cache.pkl files (expected <log>/<type>/<token>/metric_cache.pkl)")
    return files


def iter_cache_scenes(cache_dir: str | Path) -> Iterator[Scene]:
    for f in cache_files(cache_dir):
        yield cache_to_scene(load_metric_cache(f), token=f.parent.name, log=f.parents[2].name)


# ------------------------------------------------------------------ writing (fixtures, exports)
def _state_se2(x: float, y: float, h: float) -> State:
    return new("StateSE2", x=float(x), y=float(y), heading=float(h))


def _vector(x: float, y: float) -> State:
    return new("StateVector2D", _x=float(x), _y=float(y), _array=np.array([x, y], dtype=np.float64))


def _ego_state(row: np.ndarray, time_us: int, vehicle: VehicleParams) -> State:
    """An EgoState stand-in from [x, y, heading, vx, vy, ax, ay] (rear axle, global, ego-frame velocities)."""
    x, y, h, vx, vy, ax, ay = (float(v) for v in row[:7])
    d = vehicle.rear_axle_to_center
    rear = vehicle.length / 2.0 - d
    vp = make("VehicleParameters", vehicle.width, vehicle.length - rear, rear, vehicle.wheel_base, vehicle.wheel_base,
              "pacifica", "gen1", 1.777)
    fp = new("CarFootprint", _center=_state_se2(x + d * math.cos(h), y + d * math.sin(h), h), _length=vehicle.length,
             _width=vehicle.width, _height=1.777, _vehicle_parameters=vp)
    dyn = new("DynamicCarState", _rear_axle_to_center_dist=d, _angular_velocity=0.0, _angular_acceleration=0.0,
              _rear_axle_velocity_2d=_vector(vx, vy), _rear_axle_acceleration_2d=_vector(ax, ay),
              _tire_steering_rate=0.0)
    return new("EgoState", _car_footprint=fp, _tire_steering_angle=0.0, _is_in_auto_mode=True,
               _time_point=new("TimePoint", time_us=int(time_us)), _dynamic_car_state=dyn)


def _box_polygon(x: float, y: float, h: float, hl: float, hw: float) -> shapely.Polygon:
    c, s = math.cos(h), math.sin(h)
    pts = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]  # FL, RL, RR, FR
    return shapely.Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in pts])


def scene_to_metric_cache(scene: Scene, file_path: str | Path = "metric_cache.pkl", origin=(0.0, 0.0)) -> State:
    """What navsim's metric caching stores for ``scene`` (stand-ins): r2se's 10 Hz observation of its
    tracks, its drivable map, route and ego state, and PDM-Closed's trajectory (the scene's reference,
    else r2se's PDM-Closed). ``origin`` [m] is added to every coordinate."""
    from r2se.sim.scorer import MetricCache as R2seCache

    o = np.asarray((scene.meta or {}).get("navsim", {}).get("origin", origin), dtype=np.float64)
    rc = R2seCache(scene)
    ts0 = int((scene.meta or {}).get("navsim", {}).get("timestamp_us", 1_620_000_000_000_000))
    st0 = rc.initial_state.copy()
    st0[:2] += o
    ego_state = _ego_state(st0, ts0, scene.vehicle)
    ref = rc.reference
    traj = [_ego_state(np.array([ref.x[i] + o[0], ref.y[i] + o[1], ref.heading[i], ref.vx[i], ref.vy[i], ref.ax[i],
                                 ref.ay[i]]), ts0 + int(round(ref.t[i] * 1e6)), scene.vehicle) for i in range(len(ref.t))]
    ob = rc.observation
    unique, maps = {}, []
    for k in range(ob.x.shape[1]):
        toks, geoms = [], []
        for i in np.flatnonzero(ob.present[:, k]):
            tok = ob.ids[i]
            poly = _box_polygon(ob.x[i, k] + o[0], ob.y[i, k] + o[1], ob.heading[i, k], ob.half_length[i],
                                ob.half_width[i])
            toks.append(tok)
            geoms.append(poly)
            if tok not in unique:
                a = next(a for a in scene.agents if a.id == tok)
                j = int(np.argmin(np.abs(a.t - k * 0.1)))
                box = new("OrientedBox", _center=_state_se2(ob.x[i, k] + o[0], ob.y[i, k] + o[1], ob.heading[i, k]),
                          _length=float(2 * ob.half_length[i]), _width=float(2 * ob.half_width[i]), _height=1.5,
                          geometry=poly)
                meta = new("SceneObjectMetadata", timestamp_us=ts0 + k * 100_000, token=f"{tok}_0", track_id=None,
                           track_token=tok, category_name=None)
                kind = make("TrackedObjectType", TRACKED_TYPES.index(a.type))
                common = {"_metadata": meta, "instance_token": None, "_tracked_object_type": kind, "_box": box}
                if a.is_static_type:
                    unique[tok] = new("StaticObject", **common, predictions=None, past_trajectory=None,
                                      velocity=_vector(0.0, 0.0))
                else:
                    unique[tok] = new("Agent", **common, _velocity=_vector(a.vx[j], a.vy[j]), _angular_velocity=None,
                                      _predictions=[], _past_trajectory=None)
        maps.append(make("PDMOccupancyMap", toks, geoms, 10))
    observation = new("PDMObservation", _sample_interval=0.1, _observation_samples=50, _map_radius=100.0,
                      _observation_sample_res=1, _global_to_local_idcs=list(range(51)), _collided_track_ids=[],
                      _red_light_token="red_light", _occupancy_maps=maps, _unique_objects=unique, _initialized=True)
    m = scene.map
    d_toks, d_types, d_geoms = [], [], []
    for i, ring in enumerate(m.drivable_areas):
        d_toks.append(f"drivable_{i}")
        d_types.append(make("SemanticMapLayer", LAYER["ROADBLOCK"]))
        d_geoms.append(shapely.Polygon(ring + o))
    for i, ring in enumerate(m.intersections):
        d_toks.append(f"intersection_{i}")
        d_types.append(make("SemanticMapLayer", LAYER["INTERSECTION"]))
        d_geoms.append(shapely.Polygon(ring + o))
    for lane in m.lanes:
        d_toks.append(lane.id)
        d_types.append(make("SemanticMapLayer", LAYER["LANE"]))
        d_geoms.append(shapely.Polygon(lane.polygon + o))
    line = scene.route.centerline + o
    hd = np.arctan2(np.diff(line[:, 1]), np.diff(line[:, 0]))
    path = [_state_se2(p[0], p[1], hd[min(i, len(hd) - 1)]) for i, p in enumerate(line)]
    return new("MetricCache", file_path=Path(file_path), trajectory=make("InterpolatedTrajectory", traj),
               ego_state=ego_state, observation=observation, centerline=make("PDMPath", path),
               route_lane_ids=list(scene.route.lane_ids),
               drivable_area_map=make("PDMDrivableMap", d_toks, d_types, d_geoms, 10))


def dumps_metric_cache(mc: State) -> bytes:
    """``lzma.compress(pickle.dumps(mc, HIGHEST_PROTOCOL), preset=0)`` with the stand-ins under navsim's
    and nuPlan's module paths (what ``MetricCache.dump`` writes)."""
    from r2se.navsim.pickles import as_classes

    with as_classes({k: c for k, c in STAND_INS.items()}):
        raw = pickle.dumps(mc, protocol=pickle.HIGHEST_PROTOCOL)
    return lzma.compress(raw, preset=0)
