"""Scene model: typed, validated containers for one driving scene (format ``r2se.scene/1``).

Frames and units (see ``docs/scene_format.md``):

* one global, metric, right-handed frame; x, y in [m], heading in [rad] counter-clockwise from +x;
* times in [s] relative to the current frame t0 = 0 (history has negative t);
* ego states are rear-axle poses; ego ``vx, vy, ax, ay`` are in the ego vehicle frame;
* agent ``x, y`` are box centres; agent ``vx, vy`` are in the global frame.

This module knows nothing of simulation, scoring or models. Every container validates itself on
construction and raises :class:`SceneFormatError`, which names the file and the field at fault.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

FORMAT = "r2se.scene/1"

AGENT_TYPES: tuple[str, ...] = ("vehicle", "pedestrian", "bicycle")
STATIC_TYPES: tuple[str, ...] = ("traffic_cone", "barrier", "czone_sign", "generic_object")
OBJECT_TYPES: tuple[str, ...] = AGENT_TYPES + STATIC_TYPES

EGO_FIELDS: tuple[str, ...] = ("t", "x", "y", "heading", "vx", "vy", "ax", "ay")
AGENT_ARRAY_FIELDS: tuple[str, ...] = ("t", "x", "y", "heading", "vx", "vy")

_T0_TOL_S = 1e-6  # [s] tolerance for "the ego has a sample at t = 0"
# Magnitudes no physical scene has: a value beyond these is a unit or encoding error, rejected with
# the field's name (a pose of 1e30 m would otherwise score 0 everywhere with no reason).
POSITION_LIMIT_M = 1e6  # [m] |x|, |y| of poses, polygons and polylines
LIMITS: dict[str, float] = {"t": 1e4, "x": POSITION_LIMIT_M, "y": POSITION_LIMIT_M, "heading": 1e3,  # [s] [m] [rad]
                            "vx": 500.0, "vy": 500.0, "ax": 1e3, "ay": 1e3}  # [m/s] [m/s^2]
SIZE_LIMIT_M = 1e3  # [m] box length / width
DT_LIMIT_S = 10.0  # [s] sample interval
# a token names files (<token>.json, caches, pictures): letters, digits, '_', '-', '.', not leading '.'
TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}")


class SceneFormatError(ValueError):
    """A scene file or object violates ``r2se.scene/1``.

    The message reads ``<source>: field '<field>': <problem>`` so that a person knows which file
    and which field to fix.
    """

    def __init__(self, field_name: str, problem: str, source: str | None = None):
        self.field = field_name
        self.problem = problem
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}field '{field_name}': {problem}")

    def with_source(self, source: str) -> "SceneFormatError":
        return SceneFormatError(self.field, self.problem, source)


def _array(value: Any, field_name: str, ndim: int = 1, width: int | None = None,
           limit: float = POSITION_LIMIT_M) -> np.ndarray:
    """Convert ``value`` to a finite float64 array of the given rank with |values| <= ``limit``, or
    raise naming the field."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiub":
            raise SceneFormatError(field_name, f"expected an array of numbers, got dtype {value.dtype}")
        arr = value.astype(np.float64, copy=False)
    else:
        if not isinstance(value, (list, tuple)):
            raise SceneFormatError(field_name, f"expected an array of numbers, got {type(value).__name__}")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError, RecursionError) as exc:
            raise SceneFormatError(field_name, f"expected an array of numbers ({type(exc).__name__}: {exc})") from None
    if ndim == 2 and arr.size == 0:
        arr = arr.reshape(0, width or 0)
    if arr.ndim != ndim or (width is not None and arr.shape[-1] != width):
        want = "[N]" if ndim == 1 else f"[N, {width}]"
        raise SceneFormatError(field_name, f"expected shape {want}, got {list(arr.shape)}")
    # one reduction instead of an elementwise test: NaN / inf propagate into the sum; a finite
    # sum that overflowed is re-checked exactly below
    total = float(np.add.reduce(arr, axis=None)) if arr.size else 0.0
    if not math.isfinite(total) and not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr.reshape(-1)))[0])
        raise SceneFormatError(field_name, f"non-finite number (NaN or inf) at flat index {bad}")
    if arr.size and (arr.max() > limit or arr.min() < -limit):
        bad = int(np.flatnonzero(np.abs(arr.reshape(-1)) > limit)[0])
        raise SceneFormatError(field_name, f"|value| {abs(float(arr.reshape(-1)[bad])):.3g} at flat index {bad} exceeds "
                                           f"{limit:g}: no physical scene has it (check the units)")
    arr.setflags(write=False)
    return arr


def _number(value: Any, field_name: str, positive: bool = False, limit: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise SceneFormatError(field_name, f"expected a number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError:
        raise SceneFormatError(field_name, "integer too large for a float64") from None
    if not np.isfinite(out):
        raise SceneFormatError(field_name, "non-finite number (NaN or inf)")
    if positive and out <= 0.0:
        raise SceneFormatError(field_name, f"must be > 0, got {out}")
    if abs(out) > limit:
        raise SceneFormatError(field_name, f"{out:g} exceeds {limit:g}: no physical scene has it (check the units)")
    return out


def _string(value: Any, field_name: str) -> str:
    if not isinstance(value, str) or not value:
        raise SceneFormatError(field_name, f"expected a non-empty string, got {value!r}")
    return value


def _require(obj: Mapping[str, Any], key: str, prefix: str) -> Any:
    if not isinstance(obj, Mapping):
        raise SceneFormatError(prefix.rstrip("."), f"expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise SceneFormatError(prefix + key, "missing required field")
    return obj[key]


def _equal_lengths(arrays: Mapping[str, np.ndarray], prefix: str) -> None:
    n = len(arrays["t"])
    for name, arr in arrays.items():
        if len(arr) != n:
            raise SceneFormatError(
                prefix + name, f"has {len(arr)} samples but {prefix}t has {n}: arrays must have equal length"
            )
    if n == 0:
        raise SceneFormatError(prefix + "t", "is empty")
    if n > 1 and not np.all(np.diff(arrays["t"]) > 0):
        raise SceneFormatError(prefix + "t", "times must be strictly increasing")


@dataclass(frozen=True)
class VehicleParams:
    """Ego box and wheel base. Defaults: nuPlan's Chrysler Pacifica, as NAVSIM uses."""

    length: float = 5.176  # [m]
    width: float = 2.297  # [m]
    rear_axle_to_center: float = 1.461  # [m] from rear axle forward to the box centre
    wheel_base: float = 3.089  # [m]

    def __post_init__(self) -> None:
        for name in ("length", "width", "wheel_base"):
            _number(getattr(self, name), f"vehicle.{name}", positive=True, limit=SIZE_LIMIT_M)
        _number(self.rear_axle_to_center, "vehicle.rear_axle_to_center", limit=SIZE_LIMIT_M)

    @property
    def half_length(self) -> float:
        return self.length / 2.0

    @property
    def half_width(self) -> float:
        return self.width / 2.0


@dataclass(frozen=True, eq=False)
class EgoTrack:
    """Logged (expert) ego rear-axle states, shape [T] each, sampled at the scene's dt."""

    t: np.ndarray  # [s]
    x: np.ndarray  # [m]
    y: np.ndarray  # [m]
    heading: np.ndarray  # [rad]
    vx: np.ndarray  # [m/s] ego frame
    vy: np.ndarray  # [m/s] ego frame
    ax: np.ndarray  # [m/s^2] ego frame
    ay: np.ndarray  # [m/s^2] ego frame

    def __post_init__(self) -> None:
        arrays = {name: _array(getattr(self, name), f"ego.{name}", limit=LIMITS[name]) for name in EGO_FIELDS}
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)
        _equal_lengths(arrays, "ego.")
        if np.min(np.abs(self.t)) > _T0_TOL_S:
            raise SceneFormatError("ego.t", "has no sample at t = 0 (the current frame)")

    @property
    def index_t0(self) -> int:
        """Index of the current frame (t = 0)."""
        return int(np.argmin(np.abs(self.t)))

    def state_at_t0(self) -> np.ndarray:
        """[x, y, heading, vx, vy, ax, ay] of the current frame."""
        i = self.index_t0
        return np.array([getattr(self, n)[i] for n in EGO_FIELDS[1:]], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class AgentTrack:
    """One object: box size and samples on its own time axis (it may appear late or vanish early)."""

    id: str
    type: str
    length: float  # [m]
    width: float  # [m]
    t: np.ndarray  # [s]
    x: np.ndarray  # [m] box centre
    y: np.ndarray  # [m] box centre
    heading: np.ndarray  # [rad]
    vx: np.ndarray  # [m/s] global frame
    vy: np.ndarray  # [m/s] global frame

    def __post_init__(self) -> None:
        prefix = f"agents[{self.id}]."
        _string(self.id, "agents[].id")
        if self.type not in OBJECT_TYPES:
            raise SceneFormatError(
                prefix + "type", f"unknown agent type {self.type!r}; use one of {', '.join(OBJECT_TYPES)}"
            )
        object.__setattr__(self, "length", _number(self.length, prefix + "length", positive=True, limit=SIZE_LIMIT_M))
        object.__setattr__(self, "width", _number(self.width, prefix + "width", positive=True, limit=SIZE_LIMIT_M))
        arrays = {name: _array(getattr(self, name), prefix + name, limit=LIMITS[name]) for name in AGENT_ARRAY_FIELDS}
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)
        _equal_lengths(arrays, prefix)

    @property
    def is_static_type(self) -> bool:
        return self.type in STATIC_TYPES


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane or lane-connector area with its centerline (the scorer treats both alike)."""

    id: str
    polygon: np.ndarray  # [P, 2] in [m]
    centerline: np.ndarray  # [C, 2] in [m]
    successors: tuple[str, ...] = ()
    speed_limit: float | None = None  # [m/s]

    def __post_init__(self) -> None:
        _string(self.id, "map.lanes[].id")
        prefix = f"map.lanes[{self.id}]."
        object.__setattr__(self, "polygon", _polygon(self.polygon, prefix + "polygon"))
        object.__setattr__(self, "centerline", _array(self.centerline, prefix + "centerline", 2, 2))
        if not isinstance(self.successors, (list, tuple)) or not all(isinstance(s, str) for s in self.successors):
            raise SceneFormatError(prefix + "successors", "expected a list of lane ids")
        object.__setattr__(self, "successors", tuple(self.successors))
        if self.speed_limit is not None:
            object.__setattr__(self, "speed_limit", _number(self.speed_limit, prefix + "speed_limit", positive=True))


def _polygon(value: Any, field_name: str) -> np.ndarray:
    arr = _array(value, field_name, 2, 2)
    if len(arr) < 3:
        raise SceneFormatError(field_name, f"a polygon needs at least 3 points, got {len(arr)}")
    return arr


@dataclass(frozen=True, eq=False)
class MapData:
    drivable_areas: tuple[np.ndarray, ...] = ()  # each [P, 2]; roadblocks / car parks
    intersections: tuple[np.ndarray, ...] = ()  # each [P, 2]; drivable too
    lanes: tuple[Lane, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "drivable_areas",
            tuple(_polygon(p, f"map.drivable_areas[{i}]") for i, p in enumerate(self.drivable_areas)),
        )
        object.__setattr__(
            self,
            "intersections",
            tuple(_polygon(p, f"map.intersections[{i}]") for i, p in enumerate(self.intersections)),
        )
        object.__setattr__(self, "lanes", tuple(self.lanes))
        ids = [lane.id for lane in self.lanes]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise SceneFormatError("map.lanes[].id", f"duplicate lane id {dup!r}")

    def lane(self, lane_id: str) -> Lane:
        for lane in self.lanes:
            if lane.id == lane_id:
                return lane
        raise KeyError(lane_id)


@dataclass(frozen=True, eq=False)
class Route:
    lane_ids: tuple[str, ...]
    centerline: np.ndarray  # [C, 2] in [m]; progress is measured along it

    def __post_init__(self) -> None:
        if not isinstance(self.lane_ids, (list, tuple)) or not all(isinstance(s, str) for s in self.lane_ids):
            raise SceneFormatError("route.lane_ids", "expected a list of lane ids")
        object.__setattr__(self, "lane_ids", tuple(self.lane_ids))
        line = _array(self.centerline, "route.centerline", 2, 2)
        if len(line) < 2:
            raise SceneFormatError("route.centerline", f"a polyline needs at least 2 points, got {len(line)}")
        object.__setattr__(self, "centerline", line)


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """A rear-axle reference from t = 0 (NAVSIM: the PDM-Closed output of the metric cache)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray

    def __post_init__(self) -> None:
        arrays = {name: _array(getattr(self, name), f"reference.{name}", limit=LIMITS[name]) for name in EGO_FIELDS}
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)
        _equal_lengths(arrays, "reference.")
        if abs(self.t[0]) > _T0_TOL_S:
            raise SceneFormatError("reference.t", f"must start at t = 0, starts at {self.t[0]}")
        if self.t[-1] < 4.0 - _T0_TOL_S:
            raise SceneFormatError("reference.t", f"must reach t = 4.0 s (the scored horizon), ends at {self.t[-1]}")


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene in ``r2se.scene/1``. Build with :func:`r2se.data.io.scene_from_dict` or directly."""

    token: str
    dt: float  # [s]
    ego: EgoTrack
    agents: tuple[AgentTrack, ...]
    map: MapData
    route: Route
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    log: str | None = None
    reference: ReferenceTrajectory | None = None
    meta: Mapping[str, Any] | None = None  # carried through unchanged (readers ignore unknown keys)

    def __post_init__(self) -> None:
        _string(self.token, "token")
        if not TOKEN_PATTERN.fullmatch(self.token):
            raise SceneFormatError("token", f"{self.token[:80]!r} is not a safe file name: use 1-200 letters, digits, "
                                            "'_', '-' or '.', not starting with '.' (tokens name files)")
        object.__setattr__(self, "dt", _number(self.dt, "dt", positive=True, limit=DT_LIMIT_S))
        if self.log is not None:
            _string(self.log, "log")
        object.__setattr__(self, "agents", tuple(self.agents))
        ids = [a.id for a in self.agents]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise SceneFormatError("agents[].id", f"duplicate agent id {dup!r}")
        lane_ids = {lane.id for lane in self.map.lanes}
        for lid in self.route.lane_ids:
            if lid not in lane_ids:
                raise SceneFormatError("route.lane_ids", f"lane {lid!r} is not in map.lanes")

    @property
    def has_future(self) -> bool:
        return bool(self.ego.t[-1] > _T0_TOL_S)

    def with_reference(self, reference: ReferenceTrajectory | None) -> "Scene":
        from dataclasses import replace

        return replace(self, reference=reference)


def polygon_list(polys: Sequence[np.ndarray]) -> list[list[list[float]]]:
    return [np.asarray(p).tolist() for p in polys]
