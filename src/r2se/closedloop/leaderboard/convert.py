"""CARLA world state -> r2se scenes, and r2se plans -> CARLA vehicle controls (numpy only).

Frames. CARLA (Unreal) is left-handed: x forward, y to the right, z up, yaw in degrees turning
clockwise seen from above. r2se scenes are right-handed (y to the left, heading counter-clockwise
in radians). A CARLA point (x, y) is (x, -y) here, a yaw of psi degrees is a heading of
-radians(psi), a velocity (vx, vy) is (vx, -vy), and CARLA's steer (positive: right, in [-1, 1]
of the wheels' maximum angle) is minus r2se's steering angle over that maximum.

Nothing here imports ``carla``: ``r2se.closedloop.leaderboard.agent`` reads the world into the
plain states below (``ActorState``, ``WaypointSample``) and hands them to ``PlanningLoop``, which
keeps 2 s of 10 Hz history, cuts an r2se scene at 2 Hz, asks the planner for a plan and follows
it every tick with pure pursuit (steering) and TransFuser's speed PID (throttle, brake).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from r2se.closedloop.runner import plan_speed, steer_to
from r2se.data.geometry import relative_to_absolute, wrap_angle
from r2se.data.scene import AgentTrack, EgoTrack, Lane, MapData, Route, Scene, VehicleParams

HISTORY_S = 2.0  # [s] of history kept (the benchmark's scenes have 2 s)
HISTORY_DT_S = 0.1  # [s] the scenes' sampling (CARLA runs at 20 Hz in Bench2Drive: every other tick)
MAP_RADIUS_M = 120.0  # [m] lanes kept around the ego in a scene
ROUTE_BEHIND_M, ROUTE_AHEAD_M = 20.0, 150.0  # [m] route centerline kept around the ego


# --------------------------------------------------------------------------- frames
def xy_from_carla(xy) -> np.ndarray:
    """CARLA points [..., >= 2] -> r2se (x, y) [..., 2]: y flips."""
    arr = np.asarray(xy, dtype=np.float64)[..., :2].copy()
    arr[..., 1] *= -1.0
    return arr


def heading_from_carla(yaw_deg) -> np.ndarray | float:
    """CARLA yaw [deg, clockwise] -> r2se heading [rad, counter-clockwise], wrapped to (-pi, pi]."""
    return wrap_angle(-np.deg2rad(yaw_deg))


def steer_to_carla(steer_rad: float, max_steer_rad: float) -> float:
    """r2se steering angle [rad, positive left] -> CARLA's normalised steer [-1, 1] (positive right)."""
    return float(np.clip(-steer_rad / max_steer_rad, -1.0, 1.0))


_BICYCLES = ("crossbike", "century", "omafiets")  # CARLA's bicycle blueprints (vehicle.bh.crossbike, ...)


def object_type(type_id: str) -> str:
    """A CARLA blueprint id -> an r2se object type (``r2se.scene/1``)."""
    if type_id.startswith("walker."):
        return "pedestrian"
    if type_id.startswith("vehicle."):
        return "bicycle" if any(b in type_id for b in _BICYCLES) else "vehicle"
    if "cone" in type_id:
        return "traffic_cone"
    if "barrier" in type_id or "warning" in type_id:
        return "barrier"
    return "generic_object"


@dataclass(frozen=True)
class ActorState:
    """One actor at one tick, in r2se's frame: box centre, heading, global velocity, box size."""

    id: str
    type: str
    x: float  # [m]
    y: float  # [m]
    heading: float  # [rad]
    vx: float  # [m/s] global frame
    vy: float  # [m/s] global frame
    length: float  # [m]
    width: float  # [m]


def actor_state(actor_id, type_id: str, centre_xyz, yaw_deg: float, velocity_xyz, extent_xyz) -> ActorState:
    """An actor from CARLA quantities: the bounding-box centre in the world, yaw, velocity, and
    the box's half-extents (``actor.bounding_box.extent``)."""
    x, y = xy_from_carla(centre_xyz)
    vx, vy = xy_from_carla(velocity_xyz)
    ext = np.asarray(extent_xyz, dtype=np.float64)
    return ActorState(str(actor_id), object_type(type_id), float(x), float(y), float(heading_from_carla(yaw_deg)),
                      float(vx), float(vy), max(2.0 * float(ext[0]), 0.1), max(2.0 * float(ext[1]), 0.1))


# --------------------------------------------------------------------------- map
@dataclass(frozen=True)
class WaypointSample:
    """One CARLA map waypoint (``carla.Map.generate_waypoints``), in CARLA's frame."""

    road_id: int
    section_id: int
    lane_id: int
    s: float  # [m] OpenDRIVE arc length along the road
    x: float  # [m]
    y: float  # [m]
    yaw_deg: float  # lane direction [deg]
    lane_width: float  # [m]
    is_junction: bool = False


def map_from_waypoints(samples: Iterable[WaypointSample], speed_limit: float | None = None) -> MapData:
    """Lanes (centreline +- half the lane width) from waypoints grouped by (road, section, lane),
    ordered along the direction of travel. Junction lanes go to ``intersections``, the others to
    ``drivable_areas``; every lane also keeps its polygon and centreline."""
    groups: dict[tuple[int, int, int], list[WaypointSample]] = {}
    for w in samples:
        groups.setdefault((w.road_id, w.section_id, w.lane_id), []).append(w)
    lanes, drivable, junctions = [], [], []
    for (road, section, lane_id), ws in sorted(groups.items()):
        ws = sorted(ws, key=lambda w: w.s)
        if len(ws) < 2:
            continue
        c = xy_from_carla(np.array([[w.x, w.y] for w in ws]))
        h = np.asarray(heading_from_carla(np.array([w.yaw_deg for w in ws])), dtype=np.float64)
        travel = c[-1] - c[0]
        if travel @ np.array([np.cos(h.mean()), np.sin(h.mean())]) < 0:  # OpenDRIVE s runs against travel
            c, h, ws = c[::-1], h[::-1], ws[::-1]
        half = np.array([w.lane_width for w in ws]) / 2.0
        left = np.stack([-np.sin(h), np.cos(h)], axis=1)
        poly = np.concatenate([c + half[:, None] * left, (c - half[:, None] * left)[::-1]])
        lanes.append(Lane(f"{road}_{section}_{lane_id}", poly, c, speed_limit=speed_limit))
        (junctions if any(w.is_junction for w in ws) else drivable).append(poly)
    return MapData(drivable_areas=tuple(drivable), intersections=tuple(junctions), lanes=tuple(lanes))


def densify(line: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """A polyline [N, 2] resampled every ``step_m`` metres (the leaderboard hands routes sparse)."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    line, s = line[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    if len(line) < 2:
        raise ValueError("a route needs at least two distinct points")
    t = np.arange(0.0, s[-1], step_m)
    t = np.append(t, s[-1]) if s[-1] - t[-1] > 1e-6 else t
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], axis=1)


def _crop_map(map_data: MapData, centre: np.ndarray, radius_m: float) -> MapData:
    near = lambda p: bool((np.hypot(*(p - centre).T) < radius_m).any())  # noqa: E731
    return MapData(drivable_areas=tuple(p for p in map_data.drivable_areas if near(p)),
                   intersections=tuple(p for p in map_data.intersections if near(p)),
                   lanes=tuple(lane for lane in map_data.lanes if near(lane.centerline)))


def _route_near(route_xy: np.ndarray, ego_xy: np.ndarray) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route_xy, axis=0).T))])
    s0 = s[int(np.argmin(np.hypot(*(route_xy - ego_xy).T)))]
    keep = (s >= s0 - ROUTE_BEHIND_M) & (s <= s0 + ROUTE_AHEAD_M)
    out = route_xy[keep]
    return out if len(out) >= 2 else route_xy[-2:]


def _route_lanes(map_data: MapData, route_xy: np.ndarray, tol_m: float = 1.0) -> tuple[str, ...]:
    """Lanes whose centreline passes within ``tol_m`` of the route."""
    out = []
    for lane in map_data.lanes:
        d = np.hypot(*(lane.centerline[:, None, :] - route_xy[None, :, :]).transpose(2, 0, 1))
        if (d.min(axis=1) < tol_m).sum() >= 2:
            out.append(lane.id)
    return tuple(out)


# --------------------------------------------------------------------------- history -> scene
class SceneBuilder:
    """2 s of 10 Hz history of the ego and the other actors, cut into r2se scenes on demand."""

    def __init__(self, vehicle: VehicleParams, history_s: float = HISTORY_S, dt_s: float = HISTORY_DT_S):
        self.vehicle, self.dt = vehicle, dt_s
        self.frames: deque = deque(maxlen=int(round(history_s / dt_s)) + 1)  # (t, ego, {id: ActorState})

    def record(self, t_s: float, ego: ActorState, others: Iterable[ActorState]) -> bool:
        """Keep the tick when a 0.1 s step has passed since the last kept one (True if kept)."""
        if self.frames and t_s < self.frames[-1][0] + self.dt - 1e-6:
            return False
        self.frames.append((float(t_s), ego, {a.id: a for a in others if a.id != ego.id}))
        return True

    def scene(self, map_data: MapData, route_xy: np.ndarray, token: str) -> Scene:
        """The scene at the latest kept tick (t = 0), with the history before it (no future)."""
        if not self.frames:
            raise ValueError("SceneBuilder.scene: no tick recorded yet")
        t_now = self.frames[-1][0]
        t = np.array([f[0] - t_now for f in self.frames])
        t = np.round(t / self.dt) * self.dt  # on the 0.1 s grid (CARLA's timestamps jitter by float error)
        ego = [f[1] for f in self.frames]
        h = np.array([e.heading for e in ego])
        rac = self.vehicle.rear_axle_to_center
        x = np.array([e.x for e in ego]) - rac * np.cos(h)
        y = np.array([e.y for e in ego]) - rac * np.sin(h)
        vg = np.array([[e.vx, e.vy] for e in ego])  # [T, 2] global (box centre ~ rear axle on a rigid body at low yaw rate)
        ag = np.gradient(vg, t, axis=0) if len(t) > 1 else np.zeros_like(vg)
        c, s = np.cos(h), np.sin(h)
        to_ego = lambda v: (c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1])  # noqa: E731
        vx, vy = to_ego(vg)
        ax, ay = to_ego(ag)
        track = EgoTrack(t=t, x=x, y=y, heading=h, vx=vx, vy=vy, ax=ax, ay=ay)
        agents = []
        ids = list(dict.fromkeys(i for f in self.frames for i in f[2]))
        for aid in ids:
            rows = [(tk, f[2][aid]) for tk, f in zip(t, self.frames) if aid in f[2]]
            last = rows[-1][1]
            agents.append(AgentTrack(
                id=aid, type=last.type, length=last.length, width=last.width, t=np.array([r[0] for r in rows]),
                x=np.array([r[1].x for r in rows]), y=np.array([r[1].y for r in rows]),
                heading=np.array([r[1].heading for r in rows]), vx=np.array([r[1].vx for r in rows]),
                vy=np.array([r[1].vy for r in rows])))
        centre = np.array([ego[-1].x, ego[-1].y])
        local = _crop_map(map_data, centre, MAP_RADIUS_M)
        route = _route_near(np.asarray(route_xy, dtype=np.float64), centre)
        return Scene(token=token, dt=self.dt, ego=track, agents=tuple(agents), map=local,
                     route=Route(lane_ids=_route_lanes(local, route), centerline=route), vehicle=self.vehicle,
                     log="carla", meta={"source": "carla"})


# --------------------------------------------------------------------------- control
@dataclass(frozen=True)
class ControlConfig:
    """Longitudinal constants of TransFuser's CARLA agents (team_code config: speed PID 5.0 / 0.5 /
    1.0 over a 20-tick window, throttle <= 0.75, brake below 0.4 m/s desired or above 1.1x it,
    speed error clipped to 0.25 m/s); steering by pure pursuit on the plan (r2se's tracker)."""

    replan_s: float = 0.5  # [s] 2 Hz
    speed_preview_s: float = 0.5  # [s] the desired speed is the plan's speed this far ahead
    lookahead_s: float = 1.0  # [s] pure-pursuit lookahead (distance max(4 m, v * t))
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 20  # ticks
    clip_throttle: float = 0.75
    brake_speed: float = 0.4  # [m/s] desired speed below which it brakes
    brake_ratio: float = 1.1  # speed / desired speed above which it brakes
    clip_delta: float = 0.25  # [m/s] speed error fed to the PID at most

    def __post_init__(self) -> None:
        if self.replan_s <= 0 or self.speed_preview_s <= 0 or self.speed_window < 2:
            raise ValueError("ControlConfig: replan_s > 0, speed_preview_s > 0 and speed_window >= 2 required")
        if not 0 < self.clip_throttle <= 1:
            raise ValueError("ControlConfig.clip_throttle: in (0, 1]")


@dataclass
class SpeedPID:
    """PID on the speed error: P on the latest error, I on the window's mean, D on its last step."""

    kp: float
    ki: float
    kd: float
    window: int
    errors: deque = field(default_factory=deque)

    def step(self, error: float) -> float:
        self.errors.append(float(error))
        while len(self.errors) > self.window:
            self.errors.popleft()
        e = np.asarray(self.errors)
        d = e[-1] - e[-2] if len(e) >= 2 else 0.0
        return self.kp * e[-1] + self.ki * float(e.mean()) + self.kd * d


def longitudinal(desired: float, speed: float, pid: SpeedPID, cfg: ControlConfig) -> tuple[float, float]:
    """(throttle, brake) for a desired speed, TransFuser's rule: brake fully when the desired speed
    is below ``brake_speed`` or the ego is more than ``brake_ratio`` times faster; otherwise the
    PID on the clipped speed error gives the throttle."""
    brake = desired < cfg.brake_speed or (desired > 0 and speed / desired > cfg.brake_ratio)
    delta = float(np.clip(desired - speed, 0.0, cfg.clip_delta))
    throttle = float(np.clip(pid.step(delta), 0.0, cfg.clip_throttle))
    return (0.0, 1.0) if brake else (throttle, 0.0)


class PlanningLoop:
    """What the leaderboard agent does every CARLA tick, on plain states.

    ``step`` records the tick (10 Hz history), replans every ``replan_s`` from an r2se scene of the
    live world (``planner``: scene -> plan [8, 3] in the ego rear-axle frame), and returns the
    control that follows the current plan: {"throttle", "steer", "brake"} in CARLA's conventions."""

    def __init__(self, planner: Callable[[Scene], np.ndarray], vehicle: VehicleParams, map_data: MapData,
                 route_xy: np.ndarray, max_steer_rad: float, cfg: ControlConfig = ControlConfig()):
        self.planner, self.vehicle, self.map, self.cfg = planner, vehicle, map_data, cfg
        self.route = densify(np.asarray(route_xy, dtype=np.float64))
        self.max_steer = float(max_steer_rad)
        self.history = SceneBuilder(vehicle)
        self.pid = SpeedPID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_window)
        self.plan_world: np.ndarray | None = None  # [9, 3] rear-axle poses, t = 0 ... 4 s
        self.t_plan = -np.inf
        self.replans = 0

    def step(self, t_s: float, ego: ActorState, others: Iterable[ActorState]) -> dict[str, float]:
        kept = self.history.record(t_s, ego, others)  # replanning happens on kept ticks: t = 0 of the scene is now
        rac = self.vehicle.rear_axle_to_center
        rear = np.array([ego.x - rac * np.cos(ego.heading), ego.y - rac * np.sin(ego.heading)])
        speed = float(np.hypot(ego.vx, ego.vy))
        if kept and (self.plan_world is None or t_s - self.t_plan >= self.cfg.replan_s - 1e-6):
            scene = self.history.scene(self.map, self.route, f"carla_{t_s:09.3f}")
            plan = np.asarray(self.planner(scene), dtype=np.float64)  # [8, 3] ego rear-axle frame
            start = np.array([rear[0], rear[1], ego.heading])
            self.plan_world = np.vstack([start, relative_to_absolute(start, plan)])
            self.t_plan, self.replans = t_s, self.replans + 1
        since = t_s - self.t_plan
        desired = plan_speed(self.plan_world, since + self.cfg.speed_preview_s)
        throttle, brake = longitudinal(desired, speed, self.pid, self.cfg)
        steer, ahead = steer_to(self.plan_world, rear, ego.heading, speed, self.cfg.lookahead_s, self.vehicle.wheel_base)
        if not ahead and desired < self.cfg.brake_speed:
            steer = 0.0
        return {"throttle": throttle, "steer": steer_to_carla(steer, self.max_steer), "brake": brake}
