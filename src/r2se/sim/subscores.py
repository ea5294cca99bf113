"""NAVSIM v1.1 sub-scores as pure functions of simulated states and the scene's precomputed data.

Each function takes arrays with explicit shapes and returns one value per trajectory. The rules,
constants and their order follow NAVSIM v1.1's ``PDMScorer`` (``docs/pdms.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from r2se.sim.collision import boxes_overlap, find_hits, first_per_pair
from r2se.sim.observation import STOPPED_SPEED_THRESHOLD, Observation


@dataclass(frozen=True)
class ScorerConfig:
    """Weights and thresholds of PDMS v1.1 (NAVSIM ``default_scoring_parameters.yaml``)."""

    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    driving_direction_weight: float = 0.0  # v1.1: reported, not scored
    driving_direction_horizon_s: float = 1.0  # [s]
    driving_direction_compliance_m: float = 2.0  # [m]
    driving_direction_violation_m: float = 6.0  # [m]
    ttc_stopped_speed: float = 5e-3  # [m/s] ego below this is not checked for TTC
    progress_distance_threshold_m: float = 5.0  # [m] EP "5 m rule"
    ttc_offsets_steps: tuple[int, ...] = (0, 3, 6, 9)  # {0, 0.3, 0.6, 0.9} s at 0.1 s
    ep_normalization: str = "reference"  # "reference" (NAVSIM pdm_score) or "batch"

    def __post_init__(self) -> None:
        if self.ep_normalization not in ("reference", "batch"):
            raise ValueError(
                f"ScorerConfig.ep_normalization must be 'reference' or 'batch', got {self.ep_normalization!r}"
            )
        for name in ("progress_weight", "ttc_weight", "comfort_weight", "driving_direction_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"ScorerConfig.{name} must be >= 0")
        if self.progress_weight + self.ttc_weight + self.comfort_weight + self.driving_direction_weight <= 0:
            raise ValueError("ScorerConfig: the weights must not all be 0")


# ------------------------------------------------------------------------------ ego areas
def ego_area_flags(corners: np.ndarray, center: np.ndarray, rear_axle: np.ndarray, layers) -> dict[str, np.ndarray]:
    """Per-state flags [M, T] from the map.

    Args:
        corners: [M, T, 4, 2] ego box corners (FL, RL, RR, FR); center, rear_axle: [M, T, 2].
        layers: :class:`r2se.sim.scorer.MapLayers` (``drivable`` and ``lanes`` polygon layers,
            bit masks ``intersection_mask`` and ``route_mask`` of their intersection / on-route
            members).

    Returns:
        ``multiple_lanes``: > 1 lane polygon holds a corner and no lane holds all four;
        ``non_drivable``: some corner lies in no drivable polygon;
        ``oncoming``: the centre lies in no on-route lane;
        ``in_intersection``: the rear axle lies in an intersection polygon.
    """
    m, t = corners.shape[:2]
    n_c = m * t * 4
    # two queries: drivable polygons (intersections among them) for corners + rear axles, and
    # lane polygons (on-route ones among them) for corners + centres
    pd = np.concatenate([corners.reshape(-1, 2), rear_axle.reshape(-1, 2)])
    bits_d = layers.drivable.bits(pd[:, 0], pd[:, 1])
    non_drivable = ~np.all(np.any(bits_d[:n_c] != 0, axis=1).reshape(m, t, 4), axis=-1)
    in_inter = np.any((bits_d[n_c:] & layers.intersection_mask) != 0, axis=1).reshape(m, t)
    pl = np.concatenate([corners.reshape(-1, 2), center.reshape(-1, 2)])
    bits_l = layers.lanes.bits(pl[:, 0], pl[:, 1])
    bits = bits_l[:n_c].reshape(m, t, 4, -1)
    union = bits[:, :, 0] | bits[:, :, 1] | bits[:, :, 2] | bits[:, :, 3]
    inter = bits[:, :, 0] & bits[:, :, 1] & bits[:, :, 2] & bits[:, :, 3]
    n_union = np.bitwise_count(union).sum(axis=-1)
    multiple = (n_union > 1) & np.all(inter == 0, axis=-1)
    oncoming = ~np.any((bits_l[n_c:] & layers.route_mask) != 0, axis=1).reshape(m, t)
    return {"multiple_lanes": multiple, "non_drivable": non_drivable, "oncoming": oncoming, "in_intersection": in_inter}


def _relative_angle(rx, ry, heading, ox, oy) -> np.ndarray:
    """nuPlan's ``get_agent_relative_angle``: arccos(ego heading . unit(ego rear axle -> object)).

    Unlike nuPlan, the dot product is clipped into [-1, 1]: for an object exactly on the ego's
    line it can round to 1 + 1e-16, and nuPlan's arccos then gives NaN (neither ahead nor behind)
    depending on the last bit of the state. Clipped, the answer follows the geometry and does not
    change under a rigid transform of the scene (docs/pdms.md, "Quirks"). An object exactly at
    the rear axle still gives NaN (0 / 0), as in nuPlan.
    """
    vx, vy = ox - rx, oy - ry
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.hypot(vx, vy)
        dot = np.cos(heading) * (vx / norm) + np.sin(heading) * (vy / norm)
        return np.arccos(np.clip(dot, -1.0, 1.0))


_AHEAD_RAD = np.deg2rad(30.0)
_BEHIND_RAD = np.deg2rad(150.0)


# ------------------------------------------------------------------------------ NC
def no_at_fault_collision(states: np.ndarray, center: np.ndarray, half_length: float, half_width: float,
                          obs: Observation, flags: dict[str, np.ndarray], dt: float,
                          hits: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """NC [M] in {0, 0.5, 1} and the first at-fault collision step [M] (inf if none).

    For each (trajectory, object) only the first overlap matters: a non-at-fault first overlap
    makes NAVSIM ignore that object from then on; an at-fault one sets NC to 0 (agents) or 0.5
    (static objects), and NC only decreases afterwards.
    """
    m_all = states.shape[0]
    speed = np.hypot(states[..., 3], states[..., 4])
    heading = states[..., 2]
    nc = np.ones(m_all)
    first_step = np.full(m_all, np.inf)
    if hits is None:
        m, a, t, _ = find_hits(center[..., 0], center[..., 1], heading, speed, half_length, half_width, obs, (0,), dt)
    else:  # hits of a TTC search: keep offset 0 (index 0 of the offsets, which must be 0)
        m, a, t, k = hits
        m, a, t = m[k == 0], a[k == 0], t[k == 0]
    idx = first_per_pair(m, a)
    if len(idx) == 0:
        return nc, first_step
    m, a, t = m[idx], a[idx], t[idx]
    ego_stopped = speed[m, t] <= STOPPED_SPEED_THRESHOLD
    track_stopped = obs.stopped[a]
    ox, oy = obs.x[a, t], obs.y[a, t]
    rx, ry, h = states[m, t, 0], states[m, t, 1], heading[m, t]
    behind = _relative_angle(rx, ry, h, ox, oy) > _BEHIND_RAD
    # front bumper: the FL-FR segment, a box of half-extents (0, half_width) at the front
    bx = center[m, t, 0] + np.cos(h) * half_length
    by = center[m, t, 1] + np.sin(h) * half_length
    front = boxes_overlap(bx, by, h, 0.0, half_width, ox, oy, obs.heading[a, t], obs.half_length[a], obs.half_width[a])
    lateral_at_fault = flags["multiple_lanes"][m, t] | flags["non_drivable"][m, t]
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral_at_fault)))
    value = np.where(obs.is_agent[a], 0.0, 0.5)
    fm = m[at_fault]
    np.minimum.at(nc, fm, value[at_fault])
    np.minimum.at(first_step, fm, t[at_fault].astype(float))
    return nc, first_step


# ------------------------------------------------------------------------------ TTC
def time_to_collision(states: np.ndarray, center: np.ndarray, half_length: float, half_width: float,
                      obs: Observation, flags: dict[str, np.ndarray], dt: float,
                      cfg: ScorerConfig, hits: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """TTC [M] in {0, 1} and the first violating step [M] (inf if none).

    The ego box at step t, moved ahead by speed * k * dt for k in {0, 3, 6, 9}, is checked against
    the objects of frame t + k. Per (trajectory, object) the first overlap (in (t, k) order, ego
    speed >= 5 mm/s) decides: a violation if the object is ahead (< 30 deg), or if the ego is in
    multiple lanes / off the drivable area / in an intersection and the object is not behind
    (<= 150 deg); otherwise the object is ignored from then on.
    """
    m_all = states.shape[0]
    speed = np.hypot(states[..., 3], states[..., 4])
    heading = states[..., 2]
    ttc = np.ones(m_all)
    first_step = np.full(m_all, np.inf)
    offsets = cfg.ttc_offsets_steps
    if hits is None:
        hits = find_hits(center[..., 0], center[..., 1], heading, speed, half_length, half_width, obs, offsets, dt)
    m, a, t, k = hits
    keep = speed[m, t] >= cfg.ttc_stopped_speed
    m, a, t, k = m[keep], a[keep], t[keep], k[keep]
    idx = first_per_pair(m, a)
    if len(idx) == 0:
        return ttc, first_step
    m, a, t, k = m[idx], a[idx], t[idx], k[idx]
    frame = t + np.asarray(offsets)[k]
    ang = _relative_angle(states[m, t, 0], states[m, t, 1], heading[m, t], obs.x[a, frame], obs.y[a, frame])
    ahead = ang < _AHEAD_RAD
    not_behind = ~(ang > _BEHIND_RAD)
    risky = flags["multiple_lanes"][m, t] | flags["non_drivable"][m, t] | flags["in_intersection"][m, t]
    viol = ahead | (risky & not_behind)
    ttc[m[viol]] = 0.0
    np.minimum.at(first_step, m[viol], t[viol].astype(float))
    return ttc, first_step


# ------------------------------------------------------------------------------ DAC / DDC
def drivable_area_compliance(non_drivable: np.ndarray) -> np.ndarray:
    """DAC [M]: 0 if any state [M, T] has a corner off the drivable area."""
    return np.where(non_drivable.any(axis=1), 0.0, 1.0)


def driving_direction_compliance(center: np.ndarray, oncoming: np.ndarray, dt: float, cfg: ScorerConfig) -> np.ndarray:
    """DDC [M] in {0, 0.5, 1}: max distance travelled against traffic within any 1 s window."""
    step = np.zeros(oncoming.shape)
    step[:, 1:] = np.linalg.norm(center[:, 1:] - center[:, :-1], axis=-1)
    step[~oncoming] = 0.0
    horizon = int(cfg.driving_direction_horizon_s / dt)
    csum = np.concatenate([np.zeros((len(step), 1)), np.cumsum(step, axis=1)], axis=1)
    t = np.arange(step.shape[1])
    lo = np.maximum(0, t - horizon)
    window = csum[:, t + 1] - csum[:, lo]
    worst = window.max(axis=1)
    return np.where(worst < cfg.driving_direction_compliance_m, 1.0,
                    np.where(worst < cfg.driving_direction_violation_m, 0.5, 0.0))


# ------------------------------------------------------------------------------ EP
def project_on_polyline(points: np.ndarray, line: np.ndarray, chunk: int = 512, tree=None,
                        with_lateral: bool = False):
    """Arc length [N] of the nearest point of polyline ``line`` [S+1, 2] to each point [N, 2].

    Same as shapely's ``LineString.project``: the first segment at minimum distance wins. Exact:
    a point's distance to its nearest vertex bounds its distance to the line, so per chunk of
    points (ordered by nearest vertex) only segments within that bound are examined.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = line[:-1]
    b = line[1:]
    ab = b - a  # [S, 2]
    seg_len2 = np.einsum("ij,ij->i", ab, ab)
    seg_len = np.sqrt(seg_len2)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    safe = np.where(seg_len2 > 0, seg_len2, 1.0)
    seg_lo = np.minimum(a, b)
    seg_hi = np.maximum(a, b)
    d_vertex, nearest = (tree if tree is not None else cKDTree(line)).query(points)
    order = np.argsort(nearest, kind="stable")
    out = np.empty(len(points))
    lateral = np.empty(len(points)) if with_lateral else None
    for s in range(0, len(points), chunk):
        sel = order[s:s + chunk]
        p = points[sel]
        bound = float(d_vertex[sel].max()) + 1e-9
        lo, hi = p.min(axis=0) - bound, p.max(axis=0) + bound
        segs = np.flatnonzero(np.all(seg_hi >= lo, axis=1) & np.all(seg_lo <= hi, axis=1))
        aa, abv = a[segs], ab[segs]
        ap = p[:, None, :] - aa[None]  # [n, S', 2]
        u = np.clip((ap[..., 0] * abv[:, 0] + ap[..., 1] * abv[:, 1]) / safe[segs], 0.0, 1.0)
        u = np.where(seg_len2[segs] > 0, u, 0.0)
        dx = ap[..., 0] - u * abv[:, 0]
        dy = ap[..., 1] - u * abv[:, 1]
        d2 = dx * dx + dy * dy
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        out[sel] = cum[segs[best]] + u[rows, best] * seg_len[segs[best]]
        if with_lateral:  # signed distance, positive to the left of the line's direction
            cross = abv[best, 0] * ap[rows, best, 1] - abv[best, 1] * ap[rows, best, 0]
            lateral[sel] = np.sign(cross) * np.sqrt(d2[rows, best])
    return (out, lateral) if with_lateral else out


def raw_progress(center: np.ndarray, centerline: np.ndarray, tree=None) -> np.ndarray:
    """Progress [M] in [m] of the box centre along the route centerline, t = 0 -> end, >= 0."""
    starts, inverse = np.unique(center[:, 0], axis=0, return_inverse=True)  # candidates share t0
    s0 = project_on_polyline(starts, centerline, tree=tree)[inverse.reshape(-1)]
    s1 = project_on_polyline(center[:, -1], centerline, tree=tree)
    return np.clip(s1 - s0, 0.0, None)


# ------------------------------------------------------------------------------ comfort
COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),  # [m/s^2]
    "lat_accel": 4.89,  # [m/s^2]
    "jerk": 8.37,  # [m/s^3]
    "lon_jerk": 4.13,  # [m/s^3]
    "yaw_accel": 1.93,  # [rad/s^2]
    "yaw_rate": 0.95,  # [rad/s]
}


def _phase_unwrap(h: np.ndarray) -> np.ndarray:
    adj = np.zeros_like(h)
    adj[..., 1:] = np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
    return h - 2 * np.pi * adj


@lru_cache(maxsize=32)
def _savgol_operator(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """[n, n] matrix K with savgol_filter(y) == y @ K for signals of length n (the filter is linear)."""
    op = savgol_filter(np.eye(n), window_length=window, polyorder=poly, deriv=deriv, delta=delta, axis=-1)
    op.setflags(write=False)
    return op


def _savgol(y: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """scipy's ``savgol_filter`` (mode 'interp') along the last axis, as one matrix product."""
    window = min(window, y.shape[-1])
    poly = min(poly, window - 1)
    return y @ _savgol_operator(y.shape[-1], window, poly, deriv, float(delta))


def comfort_checks(states: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Each of NAVSIM v1.1's six comfort checks [M] bool over the simulated states [M, T, 9]."""
    n = states.shape[1]
    ax, ay = states[..., 5], states[..., 6]

    def acc(sig: np.ndarray, window: int) -> np.ndarray:
        return np.round(_savgol(sig, window, 2), 8)

    def jerk(sig: np.ndarray) -> np.ndarray:
        return np.round(_savgol(acc(sig, 8), n, 2, deriv=1, delta=dt), 8)

    heading = _phase_unwrap(states[..., 2])
    yaw_rate = np.round(_savgol(heading, 5, 2, deriv=1, delta=dt), 8)
    yaw_acc = np.round(_savgol(heading, 5, 3, deriv=2, delta=dt), 8)
    lo, hi = COMFORT_BOUNDS["lon_accel"]
    lon = acc(ax, n)
    return {
        "lon_accel": np.all((lon > lo) & (lon < hi), axis=-1),
        "lat_accel": np.all(np.abs(acc(ay, n)) < COMFORT_BOUNDS["lat_accel"], axis=-1),
        "jerk": np.all(np.abs(jerk(np.hypot(ax, ay))) < COMFORT_BOUNDS["jerk"], axis=-1),
        "lon_jerk": np.all(np.abs(jerk(ax)) < COMFORT_BOUNDS["lon_jerk"], axis=-1),
        "yaw_accel": np.all(np.abs(yaw_acc) < COMFORT_BOUNDS["yaw_accel"], axis=-1),
        "yaw_rate": np.all(np.abs(yaw_rate) < COMFORT_BOUNDS["yaw_rate"], axis=-1),
    }


def comfort(states: np.ndarray, dt: float) -> np.ndarray:
    """C [M] in {0, 1}: all six checks hold at every state."""
    checks = comfort_checks(states, dt)
    return np.all(np.stack(list(checks.values())), axis=0).astype(np.float64)
