"""Driving logs from highway-env: an IDM/MOBIL expert ego in reactive traffic, logged at 10 Hz.

highway-env (``docs/benchmark.md`` says why it and not SUMO) is driven as a log generator: the
env's controlled vehicle is replaced by an :class:`IDMVehicle` that keeps its route, and the road
is stepped directly (no actions, no rewards). Traffic density, speeds, vehicle sizes and driver
aggressiveness are drawn from the episode's seed, so the same seed gives the same log, bit for
bit, and different seeds give cut-ins, sudden braking and junction conflicts.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # never 'dummy' (blank frames); no display needed

DT = 0.1  # [s] simulation and logging step
OFF_ROAD_STOP_STEPS = 10  # stop an episode after the expert has been off the lanes this long
EGO_LENGTH, EGO_WIDTH = 5.176, 2.297  # [m] the Pacifica box NAVSIM scores with
EGO_REAR_AXLE_TO_CENTER = 1.461  # [m]

# IDM / MOBIL class constants of highway-env, restored before every episode (some envs change
# them on the class, which would leak from one episode into the next).
_IDM_DEFAULTS = {"COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0, "TIME_WANTED": 1.5, "DISTANCE_WANTED": 10.0,
                 "DELTA": 4.0, "POLITENESS": 0.0, "LANE_CHANGE_MIN_ACC_GAIN": 0.2, "LANE_CHANGE_DELAY": 1.0}


@dataclass(frozen=True)
class FamilySpec:
    """One scenario family: a highway-env map and how traffic varies by seed."""

    name: str
    env_id: str
    config: dict = field(default_factory=dict)
    vehicles_count: tuple[int, int] | None = None  # drawn in [lo, hi] if the env has that key
    vehicles_density: tuple[float, float] | None = None  # drawn in [lo, hi] (highway-env's spacing factor)
    speed_scale: tuple[float, float] = (0.8, 1.2)  # traffic target speed multiplier
    crop_m: float = 120.0  # drop vehicles farther from the ego (O(n^2) steps)
    spawn_every_s: float | None = None  # intersection: clear/spawn vehicles this often
    max_episode_s: float | None = None  # the road ends: the expert leaves the map after about this long


FAMILIES: dict[str, FamilySpec] = {
    "highway": FamilySpec("highway", "highway-v0", {"lanes_count": 3, "duration": 10_000}, vehicles_count=(14, 24),
                          vehicles_density=(1.3, 2.5), speed_scale=(0.7, 1.1), crop_m=100.0),
    "merge": FamilySpec("merge", "merge-v0", {}, speed_scale=(0.7, 1.2), max_episode_s=22.0),
    "intersection": FamilySpec("intersection", "intersection-v0", {"duration": 10_000, "spawn_probability": 0.6},
                               speed_scale=(0.8, 1.2), spawn_every_s=1.0, max_episode_s=24.0),
    "roundabout": FamilySpec("roundabout", "roundabout-v0", {"duration": 10_000}, speed_scale=(0.8, 1.2)),
    "racetrack": FamilySpec("racetrack", "racetrack-v0", {"duration": 10_000, "other_vehicles": 4},
                            speed_scale=(0.8, 1.2)),
}


@dataclass
class EpisodeLog:
    """Per-frame logs [F] of one episode, plus the static road."""

    family: str
    seed: int
    t: np.ndarray  # [F] s from the first logged frame
    ego: np.ndarray  # [F, 6] centre x, y, heading, speed, accel command, steering command
    ego_lane: list  # [F] lane index (from, to, id) of the ego
    ego_crashed: np.ndarray  # [F] bool
    agents: dict[str, np.ndarray]  # id -> [F, 6] x, y, heading, speed, length, width (NaN when absent)
    road: object  # highway_env Road (network for the map)
    agent_types: dict[str, str] = field(default_factory=dict)  # id -> r2se object type (absent: "vehicle")


def _take_over(road, u, ego):
    """Replace the IDM expert by a plain kinematic vehicle in the same state (closed loop)."""
    from highway_env.vehicle.kinematics import Vehicle

    new = Vehicle(road, ego.position.copy(), ego.heading, ego.speed)
    new.LENGTH, new.WIDTH = ego.LENGTH, ego.WIDTH
    new.action = {"acceleration": 0.0, "steering": 0.0}
    road.vehicles[road.vehicles.index(ego)] = new
    u.controlled_vehicles[0] = new
    return new


STATIC_OBJECT_TYPE = "barrier"  # highway-env's collidable road objects (the merge lane's end) as r2se static objects


def _partial_log(family, seed, ego_rows, lanes, crashed, agent_rows, road, agent_types=None) -> EpisodeLog:
    """The log of the frames simulated so far (the whole episode once it has ended)."""
    n = len(ego_rows)
    agents = {}
    for name, rows in agent_rows.items():
        arr = np.full((n, 6), np.nan)
        for f, row in rows.items():
            arr[f] = row
        agents[name] = arr
    return EpisodeLog(family=family, seed=seed, t=np.arange(n) * DT, ego=np.asarray(ego_rows, dtype=np.float64),
                      ego_lane=list(lanes), ego_crashed=np.asarray(crashed), agents=agents, road=road,
                      agent_types=dict(agent_types or {}))


def _seeded_idm(vehicle, rng: np.random.Generator, aggressive: float) -> None:
    """Per-vehicle driver parameters (instance attributes shadow the class constants)."""
    vehicle.TIME_WANTED = float(np.clip(1.5 - 0.9 * aggressive + rng.normal(0, 0.1), 0.4, 2.5))
    vehicle.DISTANCE_WANTED = float(np.clip(6.0 - 3.0 * aggressive + rng.normal(0, 0.5), 2.0, 12.0))
    vehicle.COMFORT_ACC_MAX = float(np.clip(2.0 + 2.0 * aggressive + rng.normal(0, 0.2), 1.0, 5.0))
    vehicle.COMFORT_ACC_MIN = float(np.clip(-3.0 - 3.0 * aggressive + rng.normal(0, 0.3), -7.0, -2.0))
    vehicle.POLITENESS = float(np.clip(0.5 - 0.5 * aggressive, 0.0, 1.0))
    vehicle.LANE_CHANGE_MIN_ACC_GAIN = float(np.clip(0.3 - 0.25 * aggressive, 0.02, 1.0))


EXPERT_LATERAL_ACC_MAX = 3.0  # [m/s^2] the expert slows for curves to keep |v^2 kappa| below this
EXPERT_CURVE_PREVIEW_S = 4.0  # [s] how far ahead (at the current speed) it looks for curves
EXPERT_CURVE_STEP_M = 2.0  # [m] path sampling of that preview
EXPERT_CURVE_BASE_M = 6.0  # [m] curvature is measured as the heading change over this arc length


def _expert_class():
    """highway-env's IDM/MOBIL driver with a curve-speed law: the IDM acceleration is capped by the
    deceleration needed to reach sqrt(a_lat / kappa) at every curve within the preview ahead.

    highway-env's IDM ignores curvature: its expert took junction turns, the roundabout and the
    racetrack at up to 6-8 m/s^2 of lateral acceleration (twice a comfortable human's ~3 m/s^2,
    beyond NAVSIM's comfort bound of 4.89), paths that no plan tracked from a straight wheel (as
    NAVSIM's tracker starts) can follow (``docs/benchmark.md``)."""
    from highway_env.vehicle.behavior import IDMVehicle

    class ExpertVehicle(IDMVehicle):
        def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
            a = super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
            if ego_vehicle is self:
                a = min(a, self.curve_acceleration())
            return a

        def curve_acceleration(self) -> float:
            v = float(max(self.speed, 0.0))
            kappa, dist = path_curvature_ahead(self.road.network, self.lane_index, self.position, self.route,
                                               max(20.0, v * EXPERT_CURVE_PREVIEW_S))
            if not len(kappa):
                return np.inf
            v_max2 = EXPERT_LATERAL_ACC_MAX / np.maximum(kappa, 1e-6)
            need = (v_max2 - v * v) / (2.0 * np.maximum(dist, 2.0))
            return float(np.min(need))

    return ExpertVehicle


def _next_lane(network, index, route):
    """The lane after ``index``: the vehicle's route's next edge where it has one, else the
    successor edge that turns least; the same lane id where that edge has it (no randomness,
    unlike highway-env's ``next_lane`` without a route)."""
    _, to, lane_id = index
    nexts = network.graph.get(to, {})
    if not nexts:
        return None
    edge = next((r[1] for r in (route or []) if r[0] == to and r[1] in nexts), None)
    if edge is None:
        h0 = network.get_lane(index).heading_at(network.get_lane(index).length)
        turn = {b: abs(np.angle(np.exp(1j * (network.get_lane((to, b, 0)).heading_at(0.0) - h0)))) for b in nexts}
        edge = min(sorted(turn), key=turn.get)
    k = lane_id if lane_id is not None and lane_id < len(nexts[edge]) else 0
    return (to, edge, k)


def path_curvature_ahead(network, lane_index, position, route, horizon_m: float):
    """|curvature| [1/m] [N] and distance ahead [m] [N] of the lane path from ``position`` over
    ``horizon_m`` (following ``route`` where the lane ends, else the network's next lane)."""
    lane = network.get_lane(lane_index)
    s, _ = lane.local_coordinates(position)
    s = float(np.clip(s, 0.0, lane.length))
    heads, dists = [], []
    d = 0.0
    idx = lane_index
    while d <= horizon_m + EXPERT_CURVE_BASE_M:
        if s > lane.length:
            nxt = _next_lane(network, idx, route)
            if nxt is None:
                break
            s -= lane.length
            idx, lane = nxt, network.get_lane(nxt)
            if lane.length <= 0:
                break
            continue
        heads.append(lane.heading_at(s))
        dists.append(d)
        s += EXPERT_CURVE_STEP_M
        d += EXPERT_CURVE_STEP_M
    h = np.unwrap(np.asarray(heads, dtype=np.float64))
    k = int(round(EXPERT_CURVE_BASE_M / EXPERT_CURVE_STEP_M))
    if len(h) <= k:
        return np.zeros(0), np.zeros(0)
    kappa = np.abs(h[k:] - h[:-k]) / EXPERT_CURVE_BASE_M
    return kappa, np.asarray(dists[:-k])


def run_episode(family: str, seed: int, duration_s: float, warmup_s: float = 1.0, controller=None,
                takeover_frame: int = 20, setup=None, stop_when_off_road: bool = True, start=None,
                keep_driving_after_collision: bool = False, stop=None) -> EpisodeLog:
    """Simulate one episode of ``duration_s`` seconds (after ``warmup_s``) and log it at 10 Hz.

    Closed loop: with ``controller`` (called as ``controller(frame, get_log, ego)`` every step from
    ``takeover_frame`` on, returning {"acceleration": m/s^2, "steering": rad}), the IDM expert hands
    the ego over to a plain kinematic vehicle driven by the controller; traffic keeps reacting to it.
    ``setup(road, ego, rng)`` may change the traffic once, at ``takeover_frame`` (a stopped car ahead, ...),
    with or without a controller (so the expert can drive the same situation). ``start(road, ego)``
    may move the ego to another start state right after the reset, before the warm-up (the
    closed-loop merging routes start the ego on the on-ramp). ``keep_driving_after_collision``:
    a collision is logged (``ego_crashed``) but does not stop the ego (highway-env would brake it
    to a standstill for good; in CARLA a car drives on and every collision counts). ``stop(frame,
    ego)``: end the episode after that frame is logged when it returns True."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)
    from highway_env.vehicle.behavior import IDMVehicle

    from r2se.bench.lane_index import index_network

    spec = FAMILIES[family]
    if spec.max_episode_s is not None and controller is None:  # a planner may be slower than the expert
        duration_s = min(duration_s, spec.max_episode_s)
    for k, v in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, k, v)
    rng = np.random.default_rng([seed, 0x52325345])
    config = {"simulation_frequency": int(round(1 / DT)), "policy_frequency": int(round(1 / DT)), **spec.config}
    if spec.vehicles_count is not None:
        config["vehicles_count"] = int(rng.integers(spec.vehicles_count[0], spec.vehicles_count[1] + 1))
    if spec.vehicles_density is not None:
        config["vehicles_density"] = float(rng.uniform(*spec.vehicles_density))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(spec.env_id, config=config, disable_env_checker=True)
        env.reset(seed=int(seed))
    u = env.unwrapped
    road = u.road
    index_network(road.network)  # the same closest-lane answers, fewer lane evaluations (r2se.bench.lane_index)
    old = u.vehicle
    Expert = _expert_class()
    if hasattr(old, "target_lane_index"):
        ego = Expert.create_from(old)
    else:  # the racetrack's ego is a plain Vehicle
        ego = Expert(road, old.position, old.heading, old.speed)
    road.vehicles[road.vehicles.index(old)] = ego
    u.controlled_vehicles[0] = ego
    ego.LENGTH, ego.WIDTH = EGO_LENGTH, EGO_WIDTH
    if start is not None:
        start(road, ego)
    ego_aggr = float(rng.uniform(0.0, 0.6))
    _seeded_idm(ego, rng, ego_aggr)
    speed_scale = float(rng.uniform(*spec.speed_scale))
    aggressiveness = float(rng.uniform(0.0, 1.0))  # of the traffic, episode-wide mean
    styled: set[int] = {id(ego)}
    keep_alive: list = [ego]

    def style_new_vehicles() -> None:
        for v in road.vehicles:
            if id(v) in styled:
                continue
            styled.add(id(v))
            keep_alive.append(v)  # ids are never reused while we hold the object
            v.LENGTH = float(np.clip(rng.normal(4.8, 0.4), 3.8, 6.5))
            v.WIDTH = float(np.clip(rng.normal(1.95, 0.1), 1.7, 2.3))
            if isinstance(v, IDMVehicle):
                _seeded_idm(v, rng, float(np.clip(aggressiveness + rng.normal(0, 0.25), 0, 1)))
                v.target_speed = float(v.target_speed * speed_scale * rng.uniform(0.9, 1.1))

    style_new_vehicles()
    n_warm = int(round(warmup_s / DT))
    n_log = int(round(duration_s / DT)) + 1
    names: dict[int, str] = {}
    ego_rows, lanes, crashed = [], [], []
    agent_rows: dict[str, dict[int, tuple]] = {}
    agent_types: dict[str, str] = {}
    spawn_every = int(round(spec.spawn_every_s / DT)) if spec.spawn_every_s else 0
    off_road = 0
    for step in range(n_warm + n_log):
        if spawn_every and step % spawn_every == 0 and step > 0:
            u._clear_vehicles()
            u._spawn_vehicle(spawn_probability=u.config["spawn_probability"])
            style_new_vehicles()
        if spec.crop_m:
            road.vehicles = [v for v in road.vehicles
                             if v is ego or np.hypot(*(v.position - ego.position)) < spec.crop_m]
        if step >= n_warm:
            f = step - n_warm
            if controller is not None and f == takeover_frame:
                ego = _take_over(road, u, ego)
                keep_alive.append(ego)
                styled.add(id(ego))
            if setup is not None and f == takeover_frame:
                setup(road, ego, rng)
                style_new_vehicles()
            act = getattr(ego, "action", {}) or {}
            ego_rows.append((ego.position[0], ego.position[1], ego.heading, ego.speed,
                             float(act.get("acceleration", 0.0)), float(act.get("steering", 0.0))))
            lanes.append(tuple(ego.lane_index) if ego.lane_index is not None else None)
            crashed.append(bool(ego.crashed))
            for v in road.vehicles:
                if v is ego:
                    continue
                if id(v) not in names:
                    names[id(v)] = f"veh_{len(names):03d}"
                agent_rows.setdefault(names[id(v)], {})[f] = (v.position[0], v.position[1], v.heading, v.speed,
                                                              v.LENGTH, v.WIDTH)
            # every collidable road object (merge-v0's obstacle at the end of the merge lane) is
            # logged as a static object: highway-env crashes vehicles into it (``road.objects``)
            for k, o in enumerate(getattr(road, "objects", [])):
                if not getattr(o, "collidable", True):
                    continue
                if np.hypot(*(np.asarray(o.position) - ego.position)) >= (spec.crop_m or np.inf):
                    continue
                name = f"obj_{k:03d}"
                agent_types[name] = STATIC_OBJECT_TYPE
                agent_rows.setdefault(name, {})[f] = (o.position[0], o.position[1], o.heading, 0.0, o.LENGTH, o.WIDTH)
            # the road ended (merge, junction and roundabout exits): once the expert has been off
            # its lanes for 1 s no further window can keep it on the map, so stop simulating
            off_road = 0 if ego.on_road else off_road + 1
            if stop_when_off_road and off_road >= OFF_ROAD_STOP_STEPS:
                break
            if keep_driving_after_collision and ego.crashed:
                ego.crashed = False
            if stop is not None and f >= takeover_frame and stop(f, ego):
                break
            if controller is not None and f >= takeover_frame:
                ego.action = controller(f, lambda: _partial_log(family, seed, ego_rows, lanes, crashed, agent_rows, road,
                                                                     agent_types),
                                        ego)
        road.act()
        road.step(DT)
        style_new_vehicles()
    env.close()
    return _partial_log(family, seed, ego_rows, lanes, crashed, agent_rows, road, agent_types)
