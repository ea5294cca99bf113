"""Closed-loop driving in the embedded simulator (groundwork of the closed-loop issue).

The planner replans at 2 Hz from a scene built from the live simulation's logs (history only: the
sensor model never reads t > 0; the window's future is padded with the last frame), a pure-pursuit
+ proportional-speed controller follows its plan at 10 Hz, and the highway-env traffic (IDM/MOBIL)
reacts to the ego. Deterministic in (family, seed). Infractions per step: collision (highway-env's
``crashed``) and off-road (the ego's centre off every lane).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from r2se.bench.episode import DT, EGO_REAR_AXLE_TO_CENTER, EpisodeLog, run_episode
from r2se.bench.scenes import FUTURE_FRAMES, HISTORY_FRAMES, RoadGeometry, window_scene
from r2se.data.geometry import relative_to_absolute
from r2se.data.scene import Scene
from r2se.sim.rollout import call_planner

PLAN_T_S = np.arange(0, 9) * 0.5  # [s] the current pose and the 8 plan poses
ROADS_MARGIN_M = 250.0  # [m] map sampled around the path driven so far ...
ROADS_REBUILD_M = 100.0  # [m] ... and re-sampled after this much driving (a window needs 120 m around the ego)


@dataclass(frozen=True)
class ClosedLoopConfig:
    duration_s: float = 20.0  # [s] of closed-loop driving after the 2 s handover history
    replan_s: float = 0.5  # [s] 2 Hz
    lookahead_s: float = 1.0  # [s] pure-pursuit lookahead time (distance = max(min_lookahead_m, v * t))
    speed_preview_s: float = 0.5  # [s] the plan's speed this far ahead is the speed target
    min_lookahead_m: float = 3.0  # [m] pure-pursuit lookahead floor
    position_gain: float = 0.5  # [1/s^2] speed law's feedback on the arc-length lag behind the plan
    max_accel: float = 4.0  # [m/s^2]
    max_brake: float = 8.0  # [m/s^2]
    max_steer_rad: float = float(np.pi / 3)  # highway-env's steering limit (ControlledVehicle.MAX_STEERING_ANGLE)
    stop_when_completed: bool = True  # end the episode once the route log's end is reached

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.replan_s < DT or self.speed_preview_s < DT:
            raise ValueError("ClosedLoopConfig: duration_s > 0, replan_s >= 0.1 s and speed_preview_s >= 0.1 s required")


def padded(log: EpisodeLog, frames: int, future_lanes: list | None = None) -> EpisodeLog:
    """``log`` with ``frames`` copies of its last frame appended (for a window's unused future).

    ``future_lanes``: the lanes the route takes after the last frame (the scene's route follows
    the ego's lanes, past and future); they replace the padded frames' lanes (as many as fit,
    then the last one repeated). Without them the padded frames repeat the current lane."""
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], frames, axis=0)])  # noqa: E731
    lanes = [li for li in (future_lanes or []) if li is not None][:frames]
    lanes += [lanes[-1] if lanes else log.ego_lane[-1]] * (frames - len(lanes))
    return EpisodeLog(family=log.family, seed=log.seed, t=np.arange(len(log.t) + frames) * DT, ego=pad(log.ego),
                      ego_lane=list(log.ego_lane) + lanes, ego_crashed=pad(log.ego_crashed),
                      agents={k: pad(v) for k, v in log.agents.items()}, road=log.road,
                      agent_types=dict(log.agent_types))


def route_progress(route_xy: np.ndarray, pos: np.ndarray, k_from: int, window: int = 100) -> int:
    """The frame of the route log nearest to ``pos``, searched in [k_from, k_from + window) so that
    progress only moves forward (racetrack loops pass the same place twice)."""
    hi = min(len(route_xy), k_from + window)
    if hi <= k_from:
        return len(route_xy) - 1
    return k_from + int(np.argmin(np.hypot(*(route_xy[k_from:hi] - pos).T)))


def kinematic_path(plan_world: np.ndarray, length_m: float) -> np.ndarray:
    """The plan [9, 3] (rear-axle poses, world frame) moved to the point that highway-env's bicycle
    model steers about: its vehicles turn about the point ``length / 2`` behind the box centre
    (heading rate = v sin(beta) / (L / 2), beta = atan(tan(delta) / 2)), ``length / 2 - 1.461 m``
    behind NAVSIM's rear axle."""
    back = length_m / 2 - EGO_REAR_AXLE_TO_CENTER
    out = plan_world.copy()
    out[:, 0] -= back * np.cos(plan_world[:, 2])
    out[:, 1] -= back * np.sin(plan_world[:, 2])
    return out


def plan_speed(plan_world: np.ndarray, t_s: float) -> float:
    """The plan's speed [m/s] at ``t_s`` after its start: segment speeds (8 per 0.5 s) held at the
    segment midpoints and interpolated linearly between them (constant beyond the ends)."""
    seg = np.hypot(*np.diff(plan_world[:, :2], axis=0).T)  # [8] m per 0.5 s
    return float(np.interp(t_s, PLAN_T_S[1:] - 0.25, seg / 0.5))


def plan_arc_length(plan_world: np.ndarray, t_s: float) -> float:
    """Arc length [m] of the plan [9, 3] from its start to where it is at ``t_s`` (linear between
    the 0.5 s poses, constant after the end)."""
    seg = np.hypot(*np.diff(plan_world[:, :2], axis=0).T)
    return float(np.interp(t_s, PLAN_T_S, np.concatenate([[0.0], np.cumsum(seg)])))


def progress_on_plan(plan_world: np.ndarray, xy: np.ndarray) -> float:
    """Arc length [m] along the plan's polyline [9, 3] of the point nearest to ``xy`` (beyond the
    end, the plan's last direction of travel is extended: an ego past where the plan stops is
    ahead of it)."""
    a, b = plan_world[:-1, :2], plan_world[1:, :2]
    seg = b - a
    L2 = np.maximum((seg ** 2).sum(1), 1e-12)
    u = np.clip(((xy - a) * seg).sum(1) / L2, 0.0, 1.0)
    d = np.hypot(*(a + u[:, None] * seg - xy).T)
    j = int(np.argmin(d))
    s0 = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    s = float(s0[j] + u[j] * np.sqrt(L2[j]))
    moving = np.flatnonzero(L2 > 1e-10)
    if len(moving) and s >= s0[moving[-1] + 1] - 1e-6:  # past the plan's end: extend its last direction
        k = moving[-1]
        s += max(0.0, float((xy - b[-1]) @ (seg[k] / np.sqrt(L2[k]))))
    return s


def steer_to(plan_world: np.ndarray, rear_xy: np.ndarray, heading: float, speed: float, lookahead_s: float,
             wheelbase_m: float, min_lookahead_m: float = 3.0) -> tuple[float, bool]:
    """Pure-pursuit steering angle [rad] (positive: left) toward the point max(min_lookahead_m,
    v * lookahead_s) ahead on the plan, and whether such a point exists (False: the whole plan
    lies inside the lookahead)."""
    ld = max(min_lookahead_m, speed * lookahead_s)
    d = np.hypot(*(plan_world[:, :2] - rear_xy).T)
    ahead = np.flatnonzero(d >= ld)
    if len(ahead):  # the point at distance ld, between the last pose inside and the first outside
        k = ahead[0]
        if k > 0:
            a, b = plan_world[k - 1, :2], plan_world[k, :2]
            u = (ld - d[k - 1]) / max(d[k] - d[k - 1], 1e-9)
            target = a + np.clip(u, 0.0, 1.0) * (b - a)
        else:
            target = plan_world[k, :2]
    else:
        target = plan_world[-1, :2]
    alpha = np.arctan2(target[1] - rear_xy[1], target[0] - rear_xy[0]) - heading
    alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
    return float(np.arctan2(2.0 * wheelbase_m * np.sin(alpha), max(ld, 1e-3))), bool(len(ahead))


def pure_pursuit(plan_world: np.ndarray, rear_xy: np.ndarray, heading: float, speed: float, t_since_plan: float,
                 cfg: ClosedLoopConfig, wheelbase_m: float) -> dict[str, float]:
    """Acceleration and steering that follow a plan [9, 3] (world frame, t = 0 ... 4 s).

    Longitudinal: the speed the plan has ``speed_preview_s`` ahead is reached in that time,
    a = (v_plan(t + tau) - v) / tau + k_s (s_plan(t) - s_ego) (a feed-forward of the plan's own
    acceleration, which a plain proportional law lags by half when the plan is renewed every 0.5 s,
    plus feedback on the arc length the ego lags behind where the plan is at t, so that it stops
    where the plan stops and not past it), never into reverse. Lateral: pure pursuit of the point max(min_lookahead_m, v * lookahead_s) ahead on the plan,
    delta = atan(2 L sin(alpha) / l_d), L the wheelbase about ``rear_xy``.
    """
    v_target = plan_speed(plan_world, t_since_plan + cfg.speed_preview_s)
    lag_m = plan_arc_length(plan_world, t_since_plan) - progress_on_plan(plan_world, rear_xy)
    accel = (v_target - speed) / cfg.speed_preview_s + cfg.position_gain * lag_m
    accel = max(accel, -speed / DT)  # brake to a stop, never into reverse
    accel = float(np.clip(accel, -cfg.max_brake, cfg.max_accel))
    steer, ahead = steer_to(plan_world, rear_xy, heading, speed, cfg.lookahead_s, wheelbase_m, cfg.min_lookahead_m)
    if not ahead and v_target < 0.5:  # the plan stops: hold the wheel straight, brake
        steer = 0.0
    return {"acceleration": accel, "steering": float(np.clip(steer, -cfg.max_steer_rad, cfg.max_steer_rad))}


@dataclass
class ClosedLoopResult:
    family: str
    seed: int
    frames: int  # closed-loop steps driven
    collision_frame: int | None  # first frame with a collision (None: none)
    off_road_frames: int  # steps with the ego off every lane
    distance_m: float  # path length driven under the planner
    replans: int
    off_map_frame: int | None  # frame at which the ego left the map (then it is stopped), else None
    log: EpisodeLog
    plans: list = field(default_factory=list)  # (frame, plan [9, 3] world rear-axle poses t = 0 ... 4 s) per replan
    planner_failures: int = 0  # replans at which the planner raised or returned an unusable plan (the ego braked)
    failure_reason: str = ""  # the first such failure


def with_route_lanes(log: EpisodeLog, f0: int, route_log: EpisodeLog) -> EpisodeLog:
    """``log`` whose ego lanes after frame ``f0`` are those ``route_log`` takes from the ego's
    progress along it at ``f0`` on (a window cut at ``f0`` then has the route's lanes as its route)."""
    from dataclasses import replace

    route_xy = np.asarray(route_log.ego[:, :2])
    k, f = HISTORY_FRAMES, HISTORY_FRAMES
    while f < f0:  # follow the progress forward, as the closed loop does every replan
        f = min(f + 5, f0)
        k = route_progress(route_xy, log.ego[f, :2], k)
    future = [li for li in route_log.ego_lane[k + 1:] if li is not None]
    n = len(log.ego_lane) - f0 - 1
    lanes = (future[:n] + [future[-1] if future else log.ego_lane[f0]] * n)[:n]
    return replace(log, ego_lane=list(log.ego_lane[:f0 + 1]) + lanes)


def run_closed_loop(family: str, seed: int, planner: Callable[[Scene], np.ndarray],
                    cfg: ClosedLoopConfig = ClosedLoopConfig(), setup: Callable | None = None,
                    route_log: EpisodeLog | None = None, start: Callable | None = None,
                    takeover: Callable[[int], Callable[[Scene], np.ndarray] | None] | None = None) -> ClosedLoopResult:
    """Drive one route of ``family`` from the start state of episode ``seed`` with ``planner``
    (scene -> plan [8, 3] in the ego rear-axle frame).

    ``route_log``: the log whose ego path is the route to drive (the expert driving the same
    situation, as ``r2se closedloop`` measures route completion along it). Each scene's route then
    follows the lanes that log takes from the ego's progress along it on, as a navigation route
    would (the open-loop scenes' routes are the expert's lanes likewise). Without it the route
    continues from the current lane through the map's first successors. ``start``: moves the ego
    to its start state after the reset (``r2se.closedloop.routes.start_for``). ``takeover``: frame ->
    the planner that drives from that frame instead of ``planner`` (None: ``planner`` drives); a change of
    driver replans at once (online hard cases with a rule-based recovery, ``closedloop/online.py``)."""
    state: dict = {"plan": None, "t_plan": 0.0, "roads": None, "replans": 0, "k": HISTORY_FRAMES, "plans": [],
                   "failures": 0, "failure_reason": "", "driver": planner}
    route_xy = None if route_log is None else np.asarray(route_log.ego[:, :2])
    every = int(round(cfg.replan_s / DT))

    def controller(f: int, get_log, ego) -> dict[str, float]:
        heading = float(ego.heading)
        direction = np.array([np.cos(heading), np.sin(heading)])
        rear = np.asarray(ego.position) - EGO_REAR_AXLE_TO_CENTER * direction  # NAVSIM's rear axle
        pivot = np.asarray(ego.position) - float(ego.LENGTH) / 2 * direction  # what the bicycle model turns about
        if state.get("off_map"):
            return {"acceleration": -cfg.max_brake, "steering": 0.0}
        driver = planner if takeover is None else (takeover(f) or planner)
        if state["plan"] is None or (f - HISTORY_FRAMES) % every == 0 or driver is not state["driver"]:
            state["driver"] = driver
            log = get_log()
            pos = np.asarray(ego.position)
            if state["roads"] is None or np.hypot(*(pos - state["roads_at"])) > ROADS_REBUILD_M:
                state["roads"], state["roads_at"] = RoadGeometry(log, margin_m=ROADS_MARGIN_M), pos.copy()
            future = None
            if route_xy is not None:  # the route's lanes from the ego's progress along it on
                state["k"] = route_progress(route_xy, pos, state["k"])
                future = list(route_log.ego_lane[state["k"] + 1:])
            try:
                scene = window_scene(padded(log, max(FUTURE_FRAMES + 1, len(future or [])), future), state["roads"], f,
                                     f"{family}_{seed}_cl{f:04d}", "closedloop", with_reference=False)
            except ValueError:  # no lane within the map radius: the ego has left the map; stop it
                state["off_map"] = f
                return {"acceleration": -cfg.max_brake, "steering": 0.0}
            plan, why = call_planner(driver, scene)
            if plan is None:  # brake to a stop: a plan that stays where the ego is
                state["failures"] += 1
                state["failure_reason"] = state["failure_reason"] or why
                plan = np.zeros((len(PLAN_T_S) - 1, 3))
            world = relative_to_absolute(np.array([rear[0], rear[1], heading]), plan)
            rear_plan = np.vstack([[rear[0], rear[1], heading], world])
            state["plans"].append((f, rear_plan))
            state["plan"] = kinematic_path(rear_plan, float(ego.LENGTH))
            state["t_plan"] = f * DT
            state["replans"] += 1
        return pure_pursuit(state["plan"], pivot, heading, float(ego.speed), f * DT - state["t_plan"], cfg,
                            wheelbase_m=float(ego.LENGTH))  # highway-env: heading rate = v tan(delta) / L

    def completed(f: int, ego) -> bool:  # the route's end reached (within 1 m): the route is over
        return (route_xy is not None and state["k"] >= len(route_xy) - 11
                and float(np.hypot(*(np.asarray(ego.position) - route_xy[-1]))) <= 1.0)

    log = run_episode(family, seed, duration_s=HISTORY_FRAMES * DT + cfg.duration_s, controller=controller,
                      takeover_frame=HISTORY_FRAMES, setup=setup, stop_when_off_road=False, start=start,
                      keep_driving_after_collision=True, stop=completed if cfg.stop_when_completed else None)
    closed = slice(HISTORY_FRAMES, len(log.t))
    crashed = np.flatnonzero(log.ego_crashed[closed])
    xy = log.ego[closed, :2]
    return ClosedLoopResult(family=family, seed=seed, frames=len(xy),
                            collision_frame=int(crashed[0]) if len(crashed) else None,
                            off_road_frames=_off_road(log, closed),
                            distance_m=float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0,
                            replans=state["replans"], off_map_frame=state.get("off_map"), log=log,
                            plans=state["plans"], planner_failures=state["failures"],
                            failure_reason=state["failure_reason"])


def _off_road(log: EpisodeLog, closed: slice) -> int:
    """Steps whose ego centre lies outside the drivable area (lane polygons + shoulder) of the map."""
    roads = RoadGeometry(log)
    return int((~roads.on_map(log.ego[closed, :2])).sum())


class ContractPlanner:
    """A planner of the contract (``r2se.planner.base.Planner``) as scene -> plan [8, 3]: the live
    scene goes through the sensor model (what the planner may see), then ``planner.mode``.

    ``device`` (cpu, cuda, cuda:N or auto) is where the network runs. It is resolved, and the
    network moved there, at the first call, i.e. inside the closed-loop worker that drives the
    route, so the parent process never opens a CUDA context before its workers start. The object
    pickles (the ``spawn`` start method and Ray hand it to the workers that way)."""

    def __init__(self, planner, sensor_seed: int = 0, device: str = "cpu"):
        from r2se.config import check_device_name

        check_device_name(device, "closedloop --device")
        self.planner, self.sensor_seed, self.device = planner.eval(), sensor_seed, device
        self._dev = None

    def __call__(self, scene: Scene) -> np.ndarray:
        import torch

        from r2se.data.sensors import sense
        from r2se.planner.base import Observation
        from r2se.planner.device import resolve_device

        if self._dev is None:
            self._dev = resolve_device(self.device)
            self.planner.to(self._dev).eval()
        frame = sense(scene, seed=self.sensor_seed)
        obs = Observation(torch.from_numpy(frame.bev)[None], torch.from_numpy(frame.ego_status)[None]).to(self._dev)
        with torch.no_grad():
            return self.planner.mode(obs)[0].double().cpu().numpy()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_dev": None}  # a worker resolves the device itself


def contract_planner(planner, sensor_seed: int = 0, device: str = "cpu") -> ContractPlanner:
    """:class:`ContractPlanner` of ``planner`` (the closed loop's, the CARLA agent's and online refinement's)."""
    return ContractPlanner(planner, sensor_seed, device)
