"""Closed-loop routes by ability (modelled on Bench2Drive's abilities) and their metrics.

Abilities (each route: a highway-env family, a test-split episode seed, a situation set up at the
takeover, 20 s of driving):
* ``merging``: the merge map, the ego starting on the on-ramp (join the main road's traffic);
* ``overtaking``: a stopped car 60 m ahead in the ego's lane (odd routes: a slow car at 5 m/s);
* ``emergency_brake``: the lead car 25 m ahead at the ego's speed brakes at 6 m/s^2 to a stop (odd
  routes: a cut-in, a car 25 m ahead in the next lane steers into the ego's lane and brakes there
  to 40 % of its speed);
* ``give_way``: the intersection and roundabout maps (alternating), yielding to crossing traffic;
* ``lane_keeping``: the racetrack (tight curves at speed).

Metrics (Bench2Drive / CARLA leaderboard 2.0, adopted constants):
* route completion RC: the share of the expert's path over the same 20 s (the IDM/MOBIL expert
  driving the same situation) that the ego covers on the road; progress made off the map does not
  count (CARLA reduces completion by the off-road distance);
* infraction penalty IS = 0.60 ^ (collisions with vehicles) x 0.7 ^ (route timeouts), the
  leaderboard's coefficients for vehicle collisions and for an agent that stops progressing
  (here: less than 10 % of the expert's path); a collision counts once per other vehicle;
* driving score DS = RC x IS per route; success = RC >= 0.95 and no infraction;
* efficiency = the ego's mean speed / the expert's; comfort = share of steps with
  |longitudinal acceleration| <= 4 m/s^2 and |jerk| <= 4 m/s^3 (nuPlan-like comfort bounds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from r2se.bench.build import episode_seed
from r2se.bench.episode import DT, EpisodeLog

ABILITIES = ("merging", "overtaking", "emergency_brake", "give_way", "lane_keeping")
P_COLLISION_VEHICLE = 0.60  # CARLA leaderboard 2.0 / Bench2Drive penalty per vehicle collision
P_TIMEOUT = 0.70  # scenario / route timeout penalty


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
                       start=start_for(route))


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


def route_metrics(ego_log: EpisodeLog, expert_log: EpisodeLog, start: int, on_map: np.ndarray,
                  collided_with: int, expert_on_map: np.ndarray | None = None) -> dict:
    """Bench2Drive-style metrics of one closed-loop route against the expert on the same route.

    Where the map itself ends (merge ramps, junction exits: the expert is off the map too at that
    frame) the route ends: the expert's path is cut at its first off-map frame. Once the ego has
    completed the route (reached its end within 1 m) the route is over, as in CARLA: leaving the
    map after that (driving on past the end of a merge road) is no infraction."""
    ex = expert_log.ego[start:, :2]
    if expert_on_map is not None and not expert_on_map.all():
        ex = ex[: max(int(np.argmin(expert_on_map)), 2)]
    eg = ego_log.ego[start:, :2]
    path_len = float(np.hypot(*np.diff(ex, axis=0).T).sum())
    prog = path_progress(ex, eg, valid=on_map[: len(eg)])
    done = np.flatnonzero(prog >= path_len - 1.0)  # NaN compares False
    on_map = on_map.copy()
    if len(done):
        on_map[done[0]:] = True
    off = np.flatnonzero(~on_map)
    reached = float(np.nanmax(prog)) if np.isfinite(prog).any() else 0.0
    rc = 1.0 if len(done) else float(np.clip(reached / max(path_len, 1e-6), 0.0, 1.0))  # complete within 1 m
    timeout = rc < 0.10
    penalty = P_COLLISION_VEHICLE ** collided_with * (P_TIMEOUT if timeout else 1.0)
    v = ego_log.ego[start:, 3]
    acc = np.gradient(v, DT)
    jerk = np.gradient(acc, DT)
    return {"RC": rc, "IS": float(penalty), "DS": rc * penalty, "collisions": int(collided_with),
            "timeout": bool(timeout), "off_road_frames": int((~on_map).sum()),
            "first_off_road": int(off[0]) if len(off) else None,
            "success": bool(rc >= 0.95 and collided_with == 0 and not timeout and on_map.all()),
            "efficiency": float(np.mean(v) / max(np.mean(expert_log.ego[start:, 3]), 1e-6)),
            "comfort": float(np.mean((np.abs(acc) <= 4.0) & (np.abs(jerk) <= 4.0)))}
