"""PDM-Closed: the privileged rule-based planner that NAVSIM's metric cache uses as EP normaliser.

Used when a scene has no ``reference``. Following NAVSIM v1.1's ``MetricCacheProcessor``
(``docs/pdms.md`` section 7): 3 paths (the route centerline shifted by -1, 0, +1 m) x 5 IDM target
speeds (0.2 ... 1.0 of the lane speed limit, 15 m/s when none) = 15 proposals over 5 s at 10 Hz;
IDM (min gap 1 m, headway 1.5 s, a_max 1.5 m/s^2, b 3 m/s^2) follows the closest object ahead on
the path, objects forecast at constant velocity from t0. The proposals are simulated with the
same LQR + bicycle model, scored with the same scorer (EP normalised among the 15) and the best
one (first on ties) is returned *unsimulated*, as NAVSIM caches it.

Simplifications against nuPlan's implementation (documented, not hidden): the path is the route
centerline itself (no Dijkstra over roadblocks), leading objects are found by projecting object
centres on the path (corridor of the two half-widths), and red lights are not modelled (the
scene format carries none).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from r2se.data.scene import ReferenceTrajectory
from r2se.sim.observation import Observation, constant_velocity_observation
from r2se.sim.pdms import aggregate, normalized_progress

if TYPE_CHECKING:
    from r2se.sim.scorer import MetricCache

LATERAL_OFFSETS_M = (-1.0, 0.0, 1.0)
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
FALLBACK_SPEED = 15.0  # [m/s]
MIN_GAP = 1.0  # [m]
HEADWAY = 1.5  # [s]
ACCEL_MAX = 1.5  # [m/s^2]
DECEL_MAX = 3.0  # [m/s^2]
IDM_DELTA = 4.0
N_STEPS = 50  # 5 s at 0.1 s
DT = 0.1


def _polyline_frame(line: np.ndarray):
    seg = np.diff(line, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    keep = np.concatenate([[True], length > 1e-9])
    line = line[keep]
    seg = np.diff(line, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.concatenate([[0.0], np.cumsum(length)])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    return line, s, np.concatenate([heading, heading[-1:]])


def _sample_path(line: np.ndarray, s_knots: np.ndarray, heading: np.ndarray, s: np.ndarray, offset: float):
    """Pose (x, y, heading) at arc length s [K], shifted ``offset`` m to the left."""
    s = np.clip(s, 0.0, s_knots[-1])
    x = np.interp(s, s_knots, line[:, 0])
    y = np.interp(s, s_knots, line[:, 1])
    idx = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(heading) - 2)
    h = heading[idx]
    return x - np.sin(h) * offset, y + np.cos(h) * offset, h


def _project(line: np.ndarray, pts: np.ndarray):
    """Arc length and signed lateral offset (left positive) of points [N, 2] on the polyline."""
    from r2se.sim.subscores import project_on_polyline

    return project_on_polyline(pts, line, with_lateral=True)


def _speed_limit(cache: "MetricCache") -> float:
    scene = cache.scene
    for lid in scene.route.lane_ids:
        lane = scene.map.lane(lid)
        if lane.speed_limit is not None:
            return float(lane.speed_limit)
    return FALLBACK_SPEED


def object_velocities_t0(cache: "MetricCache") -> np.ndarray:
    """[N, 2] global velocity of every observation object at t0 (0 for stopped / static ones)."""
    obs = cache.observation
    agents = {a.id: a for a in cache.scene.agents}
    out = np.zeros((obs.n, 2))
    for i, oid in enumerate(obs.ids):
        a = agents[oid]
        if not obs.stopped[i] and obs.present[i, 0]:
            k = int(np.argmin(np.abs(a.t)))
            out[i] = a.vx[k], a.vy[k]
    return out


@njit(cache=True)
def _idm_unroll(s0, v0, offsets, targets, ps, plat, half_w, half_l, lead_speed, ego):  # pragma: no cover
    """IDM along each proposal's path: arc length, speed and acceleration [P, N_STEPS + 1].

    The leader is the closest object ahead whose projection lies in the proposal's corridor
    (|lateral - offset| < ego half-width + object half-width) at that step.
    """
    n_p = len(offsets)
    n_obj = ps.shape[1]
    ss = np.zeros((n_p, N_STEPS + 1))
    vs = np.zeros((n_p, N_STEPS + 1))
    accs = np.zeros((n_p, N_STEPS + 1))
    sqrt_ab = 2.0 * np.sqrt(ACCEL_MAX * DECEL_MAX)
    for p in range(n_p):
        s, speed = s0, v0
        ss[p, 0], vs[p, 0] = s, speed
        for step in range(N_STEPS):
            front = s + ego[0]
            gap = np.inf
            lead_v = 0.0
            for o in range(n_obj):
                if abs(plat[step, o] - offsets[p]) < ego[1] + half_w[o]:
                    rear = ps[step, o] - half_l[o]
                    if rear > front - 0.5 and rear - front < gap:
                        gap = rear - front
                        lead_v = lead_speed[o]
            s_star = max(MIN_GAP + speed * HEADWAY + speed * (speed - lead_v) / sqrt_ab, 0.0)
            free = 1.0 - (speed / max(targets[p], 1e-3)) ** IDM_DELTA
            interact = (s_star / max(max(gap, 0.0), 0.1)) ** 2 if np.isfinite(gap) else 0.0
            acc = min(max(ACCEL_MAX * (free - interact), -DECEL_MAX), ACCEL_MAX)
            new_speed = max(speed + acc * DT, 0.0)
            s = s + 0.5 * (speed + new_speed) * DT
            speed = new_speed
            ss[p, step + 1], vs[p, step + 1], accs[p, step + 1] = s, speed, acc
    return ss, vs, accs


def idm_proposals(cache: "MetricCache") -> np.ndarray:
    """The 15 proposals as states [15, 51, 7] (x, y, heading, vx, vy, ax, ay), rear axle.

    The IDM runs for all 15 proposals at once; object forecasts are projected on the path once.
    """
    scene, v = cache.scene, cache.vehicle
    line, s_knots, path_heading = _polyline_frame(np.asarray(scene.route.centerline, dtype=np.float64))
    init = cache.initial_state
    s0 = float(_project(line, init[None, :2])[0][0])
    v0 = max(float(init[3]), 0.0)
    obs = cache.observation
    ids = np.flatnonzero(obs.present[:, 0])
    vel = object_velocities_t0(cache)[ids]
    limit = _speed_limit(cache)
    offsets = np.repeat(np.asarray(LATERAL_OFFSETS_M), len(SPEED_FRACTIONS))  # [P]
    targets = np.tile(np.asarray(SPEED_FRACTIONS), len(LATERAL_OFFSETS_M)) * limit  # [P]
    n_p = len(offsets)
    if len(ids):
        t = np.arange(N_STEPS) * DT
        px = obs.x[ids, 0][None] + vel[None, :, 0] * t[:, None]  # [T, N]
        py = obs.y[ids, 0][None] + vel[None, :, 1] * t[:, None]
        ps, plat = _project(line, np.stack([px.reshape(-1), py.reshape(-1)], axis=1))
        ps, plat = ps.reshape(len(t), -1), plat.reshape(len(t), -1)
        half_w = obs.half_width[ids]
        half_l = obs.half_length[ids]
        lead_speed = np.hypot(vel[:, 0], vel[:, 1])
    if not len(ids):
        ps = plat = np.zeros((N_STEPS, 0))
        half_w = half_l = lead_speed = np.zeros(0)
    ego = np.array([v.rear_axle_to_center + v.half_length, v.half_width])
    ss_a, vs_a, acc_a = _idm_unroll(s0, v0, offsets, targets, np.ascontiguousarray(ps), np.ascontiguousarray(plat),
                                    half_w, half_l, lead_speed, ego)  # [P, 51] each
    out = np.zeros((n_p, N_STEPS + 1, 7))
    x, y, h = _sample_path(line, s_knots, path_heading, ss_a, offsets[:, None])  # all proposals at once
    out[:, :, 0], out[:, :, 1], out[:, :, 2] = x, y, h
    out[:, :, 3], out[:, :, 5] = vs_a, acc_a
    out[:, 0, :3] = init[:3]
    return out


def pdm_closed_reference(cache: "MetricCache", return_states: bool = False, extra_poses: np.ndarray | None = None):
    """Best of the 15 IDM proposals by PDMS (EP normalised among them), unsimulated, 0 ... 5 s.

    With ``return_states``, also the best proposal's simulated states [1, 41, 9] (they are what
    simulating the returned reference gives, so the caller need not simulate it again).
    ``extra_poses`` [K, 41, 3] (global) are simulated in the same batch; their states come back
    as a third value.
    """
    proposals = idm_proposals(cache)
    poses = proposals[:, : 41, :3]
    n_prop = len(poses)
    if extra_poses is not None and len(extra_poses):
        poses = np.concatenate([poses, extra_poses])
    all_states = cache.rollout_global(poses)
    states, extra_states = all_states[:n_prop], all_states[n_prop:]
    forecast: Observation = constant_velocity_observation(cache.observation, object_velocities_t0(cache))
    ev = cache._evaluate(states, forecast)
    mult = ev.nc * ev.dac
    ep = normalized_progress(ev.progress, mult, cache.cfg.progress_distance_threshold_m)
    cfg = cache.cfg
    pdms = aggregate(ev.nc, ev.dac, ev.ttc, ep, ev.c, ev.ddc,
                     (cfg.progress_weight, cfg.ttc_weight, cfg.comfort_weight, cfg.driving_direction_weight))
    best = int(np.argmax(pdms))
    p = proposals[best]
    t = np.arange(N_STEPS + 1) * DT
    ref = ReferenceTrajectory(t=t, x=p[:, 0], y=p[:, 1], heading=p[:, 2], vx=p[:, 3], vy=np.zeros_like(t),
                              ax=p[:, 5], ay=np.zeros_like(t))
    if extra_poses is not None:
        return ref, states[best:best + 1], extra_states
    return (ref, states[best:best + 1]) if return_states else ref
