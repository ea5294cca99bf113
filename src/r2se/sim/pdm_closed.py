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
    """Arc length and signed lateral offset of points [N, 2] on the polyline."""
    a, b = line[:-1], line[1:]
    ab = b - a
    l2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    ap = pts[:, None, :] - a[None]
    u = np.clip((ap[..., 0] * ab[:, 0] + ap[..., 1] * ab[:, 1]) / l2, 0, 1)
    dx, dy = ap[..., 0] - u * ab[:, 0], ap[..., 1] - u * ab[:, 1]
    d2 = dx * dx + dy * dy
    k = np.argmin(d2, axis=1)
    rows = np.arange(len(pts))
    seg_len = np.sqrt(l2)
    s = np.concatenate([[0.0], np.cumsum(seg_len)])[k] + u[rows, k] * seg_len[k]
    cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
    lat = np.sign(cross) * np.sqrt(d2[rows, k])
    return s, lat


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


def idm_proposals(cache: "MetricCache") -> np.ndarray:
    """The 15 proposals as states [15, 51, 7] (x, y, heading, vx, vy, ax, ay), rear axle."""
    scene, v = cache.scene, cache.vehicle
    line, s_knots, path_heading = _polyline_frame(np.asarray(scene.route.centerline, dtype=np.float64))
    init = cache.initial_state
    s0, _ = _project(line, init[None, :2])
    s0 = float(s0[0])
    v0 = max(float(init[3]), 0.0)
    obs = cache.observation
    # constant-velocity forecasts of the objects present at t0
    present = obs.present[:, 0]
    ids = np.flatnonzero(present)
    vel = object_velocities_t0(cache)[ids]
    ox0, oy0 = obs.x[ids, 0], obs.y[ids, 0]
    limit = _speed_limit(cache)
    out = np.zeros((len(LATERAL_OFFSETS_M) * len(SPEED_FRACTIONS), N_STEPS + 1, 7))
    row = 0
    for offset in LATERAL_OFFSETS_M:
        for frac in SPEED_FRACTIONS:
            target = frac * limit
            s, speed = s0, v0
            ss, vs, accs = [s], [speed], [0.0]
            for step in range(N_STEPS):
                t = step * DT
                gap, lead_v = np.inf, 0.0
                if len(ids):
                    px = ox0 + vel[:, 0] * t
                    py = oy0 + vel[:, 1] * t
                    ps, plat = _project(line, np.stack([px, py], axis=1))
                    corridor = np.abs(plat - offset) < v.half_width + obs.half_width[ids]
                    front = s + v.rear_axle_to_center + v.half_length
                    ahead = corridor & (ps - obs.half_length[ids] > front - 0.5)
                    if np.any(ahead):
                        j = np.flatnonzero(ahead)[np.argmin(ps[ahead])]
                        gap = max(ps[j] - obs.half_length[ids][j] - front, 0.0)
                        lead_v = float(np.hypot(*vel[j]))
                s_star = MIN_GAP + speed * HEADWAY + speed * (speed - lead_v) / (2 * np.sqrt(ACCEL_MAX * DECEL_MAX))
                free = 1.0 - (speed / max(target, 1e-3)) ** IDM_DELTA
                interact = (max(s_star, 0.0) / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
                acc = float(np.clip(ACCEL_MAX * (free - interact), -DECEL_MAX, ACCEL_MAX))
                new_speed = max(speed + acc * DT, 0.0)
                s = s + 0.5 * (speed + new_speed) * DT
                speed = new_speed
                ss.append(s)
                vs.append(speed)
                accs.append(acc)
            x, y, h = _sample_path(line, s_knots, path_heading, np.asarray(ss), offset)
            out[row, :, 0], out[row, :, 1], out[row, :, 2] = x, y, h
            out[row, :, 3], out[row, :, 5] = vs, accs
            out[row, 0, :3] = init[:3]
            row += 1
    return out


def pdm_closed_reference(cache: "MetricCache") -> ReferenceTrajectory:
    """Best of the 15 IDM proposals by PDMS (EP normalised among them), unsimulated, 0 ... 5 s."""
    proposals = idm_proposals(cache)
    poses = proposals[:, : 41, :3]
    states = cache.rollout_global(poses)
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
    return ReferenceTrajectory(t=t, x=p[:, 0], y=p[:, 1], heading=p[:, 2], vx=p[:, 3], vy=np.zeros_like(t),
                               ax=p[:, 5], ay=np.zeros_like(t))
