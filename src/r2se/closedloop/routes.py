"""Closed-loop routes by ability (modelled on Bench2Drive's abilities) and their metrics.

Abilities (each route: a highway-env family, a test-split episode seed (val-split for choosing a
setting: ``routes(split="val")``, ``r2se closedloop --split val``), a situation set up at the takeover,
20 s of driving):
* ``merging``: the merge map, the ego starting on the on-ramp (join the main road's traffic);
* ``overtaking``: a stopped car 60 m ahead in the ego's lane (odd routes: a slow car at 5 m/s);
* ``emergency_brake``: the lead car 25 m ahead at the ego's speed brakes at 6 m/s^2 to a stop (odd
  routes: a cut-in, a car 25 m ahead in the next lane steers into the ego's lane and brakes there
  to 40 % of its speed);
* ``give_way``: the intersection and roundabout maps (alternating), yielding to crossing traffic;
* ``lane_keeping``: the racetrack (tight curves at speed).

Metrics (Bench2Drive / CARLA leaderboard 2.0; ``docs/closedloop.md`` cites each rule and lists
the deviations):
* route completion RC: the share of the route (the expert's path over the route's 20 s) reached
  in order, within a time budget of ``TIME_BUDGET_FACTOR`` x the expert's time; progress made off
  the map does not count; once the route is completed nothing after counts;
* infraction penalty IS: the product over every collision of 0.50 (pedestrian), 0.60 (vehicle)
  or 0.65 (static object), times (1 - share of the driven distance off the map);
* driving score DS = RC x IS per route; success = route completed with no infraction;
* efficiency = the ego's mean speed / the expert's; comfort = share of steps with
  |longitudinal acceleration| <= 4 m/s^2 and |jerk| <= 4 m/s^3 (nuPlan-like comfort bounds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from r2se.bench.build import episode_seed
from r2se.bench.episode import DT, EpisodeLog

ABILITIES = ("merging", "overtaking", "emergency_brake", "give_way", "lane_keeping")
# CARLA leaderboard 2.0 / Bench2Drive infraction coefficients (statistics manager), one per event
P_COLLISION_PEDESTRIAN = 0.50
P_COLLISION_VEHICLE = 0.60
P_COLLISION_STATIC = 0.65
SAME_OBJECT_S = 5.0  # [s] without contact before a collision with the same object counts again
TIME_BUDGET_FACTOR = 1.5  # the ego may drive this many times the expert's time on the route


@dataclass(frozen=True)
class Route:
    ability: str
    family: str
    seed: int
    index: int
    duration_s: float = 20.0

    @property
    def name(self) -> str:
        return f"{self.ability}_{self.index:03d}"


def routes(per_ability: int = 20, seed: int = 0, duration_s: float = 20.0, split: str = "test",
           first_episode: int = 500) -> list[Route]:
    """``per_ability`` routes of every ability, on ``split`` episode seeds of benchmark seed ``seed``
    (episode indices from ``first_episode``, beyond those the benchmark's windows come from)."""
    out = []
    for ability in ABILITIES:
        for i in range(per_ability):
            fam = {"merging": "merge", "overtaking": "highway", "emergency_brake": "highway",
                   "give_way": ("intersection", "roundabout")[i % 2], "lane_keeping": "racetrack"}[ability]
            out.append(Route(ability, fam, episode_seed(seed, split, fam, first_episode + i), i, duration_s))
    return out


RAMP_LANE = ("j", "k", 0)  # merge-v0's on-ramp
RAMP_START_M, RAMP_START_SPEED = 30.0, 18.0  # [m] along the ramp, [m/s]


def _on_ramp(road, ego) -> None:
    lane = road.network.get_lane(RAMP_LANE)
    ego.position = lane.position(RAMP_START_M, 0.0)
    ego.heading = lane.heading_at(RAMP_START_M)
    ego.speed = RAMP_START_SPEED
    ego.lane_index = ego.target_lane_index = RAMP_LANE
    ego.lane = lane


def start_for(route: Route):
    """Where ``route``'s ego starts (None: the map's own start). Merging routes start on the on-ramp:
    the ego must join the main road's traffic before the merge lane ends (merge-v0 puts its ego on
    the main road, where the benchmark's merge scenes have it)."""
    return _on_ramp if route.ability == "merging" else None


def expert_log(route: Route) -> EpisodeLog:
    """The IDM/MOBIL expert driving ``route``'s situation: the reference path of route completion
    and the route the planners are given."""
    from r2se.bench.episode import run_episode

    from r2se.bench.scenes import HISTORY_FRAMES

    return run_episode(route.family, route.seed, duration_s=HISTORY_FRAMES * DT + route.duration_s,
                       setup=setup_for(route), takeover_frame=HISTORY_FRAMES, stop_when_off_road=False,
                       start=start_for(route), keep_driving_after_collision=True)


def _car_ahead(road, ego, distance_m: float, speed: float, decel: float = 0.0):
    from highway_env.vehicle.kinematics import Vehicle

    lane = road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    car = Vehicle(road, lane.position(s + distance_m, 0.0), lane.heading_at(s + distance_m), speed)
    car.LENGTH, car.WIDTH = 4.8, 2.0
    car.action = {"acceleration": -decel, "steering": 0.0}
    road.vehicles.append(car)
    return car


class _Braker:
    """A lead car that brakes to a stop and stays there (a plain vehicle's speed may go negative)."""

    def __init__(self, car, decel):
        self.car, self.decel = car, decel
        inner = car.act

        def act(action=None):
            inner(action)
            if car.speed <= 0.0:
                car.speed = 0.0
                car.action = {"acceleration": 0.0, "steering": 0.0}
        car.act = act


def setup_for(route: Route):
    """The situation of ``route``, applied at the takeover (None: the map itself is the test)."""
    if route.ability == "overtaking":
        slow = route.index % 2 == 1

        def setup(road, ego, rng):
            car = _car_ahead(road, ego, 60.0, 5.0 if slow else 0.0)
            if slow:
                from highway_env.vehicle.behavior import IDMVehicle

                idm = IDMVehicle(road, car.position, car.heading, 5.0, target_speed=5.0)
                idm.LENGTH, idm.WIDTH = car.LENGTH, car.WIDTH
                road.vehicles[road.vehicles.index(car)] = idm
        return setup
    if route.ability == "emergency_brake":
        if route.index % 2 == 1:
            def setup(road, ego, rng):
                _cut_in(road, ego, CUT_IN_AHEAD_M, CUT_IN_DECEL)
            return setup

        def setup(road, ego, rng):
            _Braker(_car_ahead(road, ego, 25.0, float(ego.speed), decel=6.0), 6.0)
        return setup
    return None


CUT_IN_AHEAD_M = 25.0  # [m] the cut-in car's start ahead of the ego (centre to centre), in the next lane
CUT_IN_DECEL = 6.0  # [m/s^2] its braking once it is in the ego's lane
CUT_IN_LATERAL_M = 1.0  # [m] "in the ego's lane": within this of the lane's centre
CUT_IN_FINAL_SPEED = 0.4  # it brakes down to this share of its (the ego's) initial speed and holds it


def _cut_in(road, ego, ahead_m: float, decel: float):
    """A car in the lane next to the ego (the left one where there is one), ``ahead_m`` ahead at
    the ego's speed, steers into the ego's lane (highway-env's lane-following controller) and,
    once there, brakes at ``decel`` down to ``CUT_IN_FINAL_SPEED`` of its initial speed and holds it."""
    from highway_env.vehicle.controller import ControlledVehicle

    frm, to, idx = ego.lane_index
    n_lanes = len(road.network.graph[frm][to])
    side = idx - 1 if idx > 0 else idx + 1
    if not 0 <= side < n_lanes:
        raise ValueError(f"cut-in route: lane {ego.lane_index} has no neighbour")
    lane = road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    other = road.network.get_lane((frm, to, side))

    class CutIn(ControlledVehicle):
        braking = False

        def act(self, action=None):
            target = self.road.network.get_lane(self.target_lane_index)
            lateral = abs(target.local_coordinates(self.position)[1])
            self.braking = self.braking or lateral < CUT_IN_LATERAL_M
            steering = float(np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                                     self.MAX_STEERING_ANGLE))
            acc = -decel if self.braking and self.speed > self.final_speed else 0.0
            super(ControlledVehicle, self).act({"steering": steering, "acceleration": acc})

        def step(self, dt):
            super().step(dt)
            if self.braking and self.speed < self.final_speed:
                self.speed = self.final_speed

    car = CutIn(road, other.position(s + ahead_m, 0.0), other.heading_at(s + ahead_m), float(ego.speed),
                target_lane_index=ego.lane_index, target_speed=float(ego.speed))
    car.final_speed = CUT_IN_FINAL_SPEED * float(ego.speed)
    car.LENGTH, car.WIDTH = 4.8, 2.0
    road.vehicles.append(car)
    return car


def path_progress(path: np.ndarray, xy: np.ndarray, max_offset_m: float = 6.0, window_m: float = 30.0,
                  valid: np.ndarray | None = None) -> np.ndarray:
    """Arc length [m] along ``path`` [P, 2] reached by each point of ``xy`` [F, 2], in order (NaN
    when farther than ``max_offset_m`` from the part of the path searched).

    As CARLA's route-completion test walks the route's waypoints in order, each point is matched
    only to the path from the progress made so far up to ``window_m`` beyond it: a path that comes
    back near itself (a racetrack loop, a roundabout) cannot be completed by cutting across it.
    Points where ``valid`` is False (the ego off the map) make no progress."""
    seg = np.diff(path, axis=0)
    L2 = np.maximum((seg ** 2).sum(1), 1e-12)
    s0 = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    out = np.full(len(xy), np.nan)
    reached = 0.0
    for i, p in enumerate(xy):
        if valid is not None and not valid[i]:
            continue
        cand = np.flatnonzero((s0[1:] >= reached - 1e-9) & (s0[:-1] <= reached + window_m))
        if not len(cand):
            continue
        d = p - path[cand]
        u = np.clip((d * seg[cand]).sum(1) / L2[cand], 0, 1)
        proj = path[cand] + u[:, None] * seg[cand]
        dist = np.hypot(*(p - proj).T)
        j = int(np.argmin(dist))
        if dist[j] <= max_offset_m:
            out[i] = s0[cand[j]] + u[j] * np.sqrt(L2[cand[j]])
            reached = max(reached, out[i])
    return out


def _box(x: float, y: float, h: float, length: float, width: float):
    import shapely

    c, s_ = np.cos(h), np.sin(h)
    dx, dy = length / 2, width / 2
    pts = [(x + c * a - s_ * b, y + s_ * a + c * b) for a, b in ((dx, dy), (-dx, dy), (-dx, -dy), (dx, -dy))]
    return shapely.Polygon(pts)


def collision_events(log: EpisodeLog, start: int, contact_margin_m: float = 0.5) -> list[dict]:
    """Collisions of the ego from frame ``start`` on, one event per object and contact: at every
    frame highway-env marks the ego crashed, the object whose box touches the ego's (within
    ``contact_margin_m``; else the nearest) is the one hit; contact with the same object counts
    again only after ``SAME_OBJECT_S`` without contact (the leaderboard's collision test does not
    repeat an actor within a few seconds either). [{"frame", "id", "type"}], frames from ``start``."""
    from r2se.bench.episode import EGO_LENGTH, EGO_WIDTH

    events: list[dict] = []
    last_contact: dict[str, int] = {}
    gap = int(round(SAME_OBJECT_S / DT))
    for f in np.flatnonzero(log.ego_crashed[start:]) + start:
        ego = _box(*log.ego[f, :3], EGO_LENGTH, EGO_WIDTH).buffer(contact_margin_m)
        best, best_d = None, np.inf
        for name, arr in log.agents.items():
            a = arr[f]
            if not np.isfinite(a[0]):
                continue
            d = float(np.hypot(a[0] - log.ego[f, 0], a[1] - log.ego[f, 1]))
            if _box(a[0], a[1], a[2], a[4], a[5]).intersects(ego):
                d -= 1e6  # touching beats merely near
            if d < best_d:
                best, best_d = name, d
        name = best or "unknown"
        if name not in last_contact or f - last_contact[name] > gap:
            events.append({"frame": int(f - start), "id": name,
                           "type": log.agent_types.get(name, "vehicle") if best else "vehicle"})
        last_contact[name] = int(f)
    return events


def collision_penalty(kind: str) -> float:
    """The leaderboard's coefficient for a collision with an object of r2se type ``kind``."""
    if kind == "pedestrian":
        return P_COLLISION_PEDESTRIAN
    if kind in ("vehicle", "bicycle"):
        return P_COLLISION_VEHICLE
    return P_COLLISION_STATIC


def route_metrics(ego_log: EpisodeLog, expert_log: EpisodeLog, start: int, on_map: np.ndarray,
                  collisions: list[dict], expert_on_map: np.ndarray | None = None) -> dict:
    """Bench2Drive-style metrics of one closed-loop route (``collisions`` from ``collision_events``).

    The route is the expert's path over the route's duration; where the map itself ends (merge
    ramps, junction exits: the expert is off the map too at that frame) the route ends at the
    expert's first off-map frame. The ego has the whole log (the time budget) to complete it; once
    it has (reached the end within 1 m) the route is over, as in CARLA: nothing after that counts.
    RC = share of the route reached in order, progress off the map not counting; IS = the product
    of every collision's coefficient x (1 - share of the driven distance off the map), the
    leaderboard's outside-route-lanes rule; DS = RC x IS; success = completed with no infraction."""
    ex = expert_log.ego[start:, :2]
    if expert_on_map is not None and not expert_on_map.all():
        ex = ex[: max(int(np.argmin(expert_on_map)), 2)]
    eg = ego_log.ego[start:, :2]
    path_len = float(np.hypot(*np.diff(ex, axis=0).T).sum())
    prog = path_progress(ex, eg, valid=on_map[: len(eg)])
    done = np.flatnonzero(prog >= path_len - 1.0)  # NaN compares False
    end = int(done[0]) + 1 if len(done) else len(eg)  # frames that count
    on = on_map[:end].copy()
    off = np.flatnonzero(~on)
    reached = float(np.nanmax(prog[:end])) if np.isfinite(prog[:end]).any() else 0.0
    rc = 1.0 if len(done) else float(np.clip(reached / max(path_len, 1e-6), 0.0, 1.0))
    step = np.concatenate([[0.0], np.hypot(*np.diff(eg[:end], axis=0).T)])
    off_share = float(step[~on].sum() / max(step.sum(), 1e-6)) if len(off) else 0.0
    counted = [c for c in collisions if c["frame"] < end]
    penalty = float(np.prod([collision_penalty(c["type"]) for c in counted])) * (1.0 - off_share)
    v = ego_log.ego[start:start + end, 3]
    acc = np.gradient(v, DT) if len(v) > 1 else np.zeros_like(v)
    jerk = np.gradient(acc, DT) if len(v) > 1 else np.zeros_like(v)
    kinds = [c["type"] for c in counted]
    return {"RC": rc, "IS": penalty, "DS": rc * penalty, "collisions": len(counted),
            "collisions_vehicle": sum(k in ("vehicle", "bicycle") for k in kinds),
            "collisions_static": sum(k not in ("vehicle", "bicycle", "pedestrian") for k in kinds),
            "collisions_pedestrian": sum(k == "pedestrian" for k in kinds),
            "completed": bool(len(done)), "timeout": not bool(len(done)), "frames": int(end),
            "off_road_frames": int((~on).sum()), "off_road_share": off_share,
            "first_off_road": int(off[0]) if len(off) else None,
            "success": bool(len(done) and penalty == 1.0),
            "efficiency": float(np.mean(v) / max(np.mean(expert_log.ego[start:, 3]), 1e-6)),
            "comfort": float(np.mean((np.abs(acc) <= 4.0) & (np.abs(jerk) <= 4.0)))}
