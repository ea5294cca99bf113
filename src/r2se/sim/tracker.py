"""NAVSIM v1.1's LQR tracker and kinematic bicycle model, vectorised over a batch of M references.

Pure functions over numpy arrays; constants as in NAVSIM's ``BatchLQRTracker`` and
``BatchKinematicBicycleModel`` (``docs/pdms.md`` section "Simulation"). The LQR is the one-step
formulation of nuPlan: the input is held over a 10-step horizon and the error at the horizon's
end is penalised.

Two exact rewrites make it fast (both are algebraically identical to NAVSIM's ``pinv`` solves and
agree to ~1e-12, see ``tests/sim/test_tracker.py``):

* velocity fit: A^T A does not depend on the headings (cos^2 + sin^2 = 1), so the regularised
  normal matrix is a constant [40, 40] that is inverted once;
* curvature fit: in terms of the curvature profile kappa (instead of kappa_0 and its rates), the
  normal equations are tridiagonal and are solved by the Thomas algorithm for all M at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import math

import numpy as np
from numba import njit

from r2se.data.geometry import wrap_angle

# State layout of simulated rows (a subset of nuPlan's StateIndex that scoring needs).
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE = range(9)
N_STATE = 9


@dataclass(frozen=True)
class TrackerConfig:
    """LQR tracker + bicycle constants (NAVSIM v1.1 defaults). Units in brackets."""

    dt: float = 0.1  # [s] simulation step
    horizon: int = 10  # [steps] LQR lookahead
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering
    r_lateral: float = 1.0
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2  # [m/s]
    max_steering_angle: float = np.pi / 3  # [rad]
    accel_time_constant: float = 0.2  # [s]
    steering_time_constant: float = 0.05  # [s]

    def __post_init__(self) -> None:
        if self.dt <= 0:
            raise ValueError(f"TrackerConfig.dt must be > 0, got {self.dt}")
        if self.horizon < 2:
            raise ValueError("TrackerConfig.horizon must be >= 2 (else steering has no effect)")
        for name in ("jerk_penalty", "curvature_rate_penalty", "initial_curvature_penalty"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrackerConfig.{name} must be > 0")


@lru_cache(maxsize=8)
def _velocity_solver(n: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """G [n, n] with x = G @ d, x = [v0, a_0..a_{n-2}], d_k = displacement k along heading k."""
    c = np.zeros((n, n))
    c[:, 0] = dt
    c[np.tril_indices(n, -1)[0], np.tril_indices(n, -1)[1] + 1] = dt * dt  # C[k, 1..k] = dt^2
    # nuPlan's ``_make_banded_difference_matrix`` assigns ``[:, 1:] = eye`` and then
    # ``[:, :-1] = -eye``; the second assignment overwrites the first everywhere but the last
    # row, so the "jerk" penalty is in effect a penalty on a_0..a_{n-3} (plus one difference).
    # NAVSIM's scores depend on it, so it is kept.
    band = np.zeros((n - 2, n - 1))
    band[:, 1:] = np.eye(n - 2)
    band[:, :-1] = -np.eye(n - 2)
    r = np.hstack([np.zeros((n - 2, 1)), band])
    g = np.linalg.inv(c.T @ c + jerk_penalty * r.T @ r) @ c.T
    g.setflags(write=False)
    return g


def velocity_profile(poses: np.ndarray, dt: float, jerk_penalty: float) -> np.ndarray:
    """Least-squares speed profile [M, N-1] of pose sequences [M, N, 3] (N = 41 -> 40 values)."""
    d = np.diff(poses[..., :2], axis=1)  # [M, N-1, 2]
    h = poses[:, :-1, 2]
    along = d[..., 0] * np.cos(h) + d[..., 1] * np.sin(h)  # [M, N-1] = A^T y rows
    n = along.shape[1]
    x = along @ _velocity_solver(n, dt, jerk_penalty).T  # [M, n]
    v0, acc = x[:, 0], x[:, 1:]
    out = np.empty_like(x)
    out[:, 0] = v0
    out[:, 1:] = v0[:, None] + np.cumsum(acc * dt, axis=1)
    return out


def curvature_profile(poses: np.ndarray, speeds: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    """Least-squares curvature profile [M, N-1] (1/m) given the speed profile [M, N-1]."""
    dt = cfg.dt
    y = wrap_angle(np.diff(poses[..., 2], axis=1))  # [M, n]
    w = speeds * dt  # model: dtheta_k = w_k * kappa_k
    m, n = y.shape
    mu = cfg.curvature_rate_penalty / dt**2  # penalty on (kappa_j - kappa_{j-1}) / dt
    diag = w * w
    diag[:, 0] += cfg.initial_curvature_penalty + mu
    diag[:, 1:-1] += 2.0 * mu
    diag[:, -1] += mu
    off = -mu  # constant sub/super diagonal
    rhs = w * y
    # Thomas algorithm, vectorised over M.
    cp = np.empty((m, n))
    dp = np.empty((m, n))
    cp[:, 0] = off / diag[:, 0]
    dp[:, 0] = rhs[:, 0] / diag[:, 0]
    for i in range(1, n):
        denom = diag[:, i] - off * cp[:, i - 1]
        cp[:, i] = off / denom
        dp[:, i] = (rhs[:, i] - off * dp[:, i - 1]) / denom
    kappa = np.empty((m, n))
    kappa[:, -1] = dp[:, -1]
    for i in range(n - 2, -1, -1):
        kappa[:, i] = dp[:, i] - cp[:, i] * kappa[:, i + 1]
    return kappa


@njit(cache=True)
def _track_kernel(init, ref, vel, kap, wheel_base, dt, hz, k_lon, stop_v, stop_gain, q0, q1, q2, r_lat, a_f, s_f,
                  max_steer, out):  # pragma: no cover - compiled
    """The LQR + bicycle loop, one trajectory after the other (numba; see :func:`simulate`).

    Lateral LTV system over the horizon in closed form: Phi_j = [[1, pa_j, 0], [0, 1, pb_j],
    [0, 0, 1]], b = [0, 0, dt], g_j = [0, -v_j kappa_j dt, 0] with pa_j = v_j dt, pb_j = pa_j / L,
    v_j = v + j a dt; the products A = prod Phi_j, B, g reduce to running sums.
    """
    m, n = ref.shape[0], ref.shape[1]
    n_prof = n - 1
    for b in range(m):
        x, y, th = init[b, 0], init[b, 1], init[b, 2]
        v, acc = init[b, 3], init[b, 5]
        delta = 0.0
        for k in range(7):
            out[b, 0, k] = init[b, k]
        for i in range(n - 1):
            rh = ref[b, i, 2]
            e_lat = -(x - ref[b, i, 0]) * math.sin(rh) + (y - ref[b, i, 1]) * math.cos(rh)
            d = th - rh
            e_head = math.atan2(math.sin(d), math.cos(d))
            r = min(i + hz, n_prof - 1)
            v_ref = vel[b, r]
            if v_ref <= stop_v and v <= stop_v:  # stopping P controller
                a_cmd = -stop_gain * (v - v_ref)
                sr_cmd = 0.0
            else:
                a_cmd = k_lon * (v - v_ref)
                a01 = a02 = a12 = b0 = b1 = g0 = g1 = 0.0
                for j in range(hz):
                    kj = kap[b, i + j] if i + j < r else kap[b, r]
                    pa = (v + j * dt * a_cmd) * dt
                    pb = pa / wheel_base
                    a02 += pa * a12
                    a01 += pa
                    a12 += pb
                    b0 += pa * b1
                    b1 += pb * (j * dt)
                    g0 += pa * g1
                    g1 += -pa * kj
                b2 = hz * dt
                e0 = e_lat + a01 * e_head + a02 * delta + g0
                d = e_head + a12 * delta + g1
                e1 = math.atan2(math.sin(d), math.cos(d))
                e2 = math.atan2(math.sin(delta), math.cos(delta))
                num = q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2
                den = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2 + r_lat
                sr_cmd = -num / den
            # kinematic bicycle with first-order actuator lag; Euler with the old v, heading, steering
            acc_new = acc + a_f * (a_cmd - acc)
            delta_f = delta + s_f * (dt * sr_cmd)
            rate = (delta_f - delta) / dt
            x_new = x + v * math.cos(th) * dt
            y_new = y + v * math.sin(th) * dt
            h = th + v * math.tan(delta) / wheel_base * dt
            th = (h + math.pi) % (2.0 * math.pi) - math.pi
            x, y = x_new, y_new
            v = v + acc_new * dt
            acc = acc_new
            delta = min(max(delta + rate * dt, -max_steer), max_steer)
            out[b, i + 1, 0] = x
            out[b, i + 1, 1] = y
            out[b, i + 1, 2] = th
            out[b, i + 1, 3] = v
            out[b, i + 1, 5] = acc
            out[b, i + 1, 7] = delta
            out[b, i + 1, 8] = rate


def simulate(initial_state: np.ndarray, ref_poses: np.ndarray, wheel_base: float,
             cfg: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """Track reference poses with the LQR + bicycle model.

    Args:
        initial_state: [7] or [M, 7] (x, y, heading, vx, vy, ax, ay) of the rear axle at t = 0;
            vx..ay in the vehicle frame. Steering angle and rate start at 0, as in NAVSIM.
        ref_poses: [M, N, 3] global rear-axle reference poses at dt spacing, N = 41 for 4 s.
        wheel_base: [m].

    Returns:
        states [M, N, 9] (x, y, heading, vx, vy, ax, ay, steering, steering_rate); row 0 is the
        initial state.
    """
    m, n, _ = ref_poses.shape
    dt, hz = cfg.dt, cfg.horizon
    init = np.broadcast_to(np.asarray(initial_state, dtype=np.float64), (m, 7))
    vel = velocity_profile(ref_poses, dt, cfg.jerk_penalty)  # [M, n-1]
    kap = curvature_profile(ref_poses, vel, cfg)  # [M, n-1]
    q0, q1, q2 = cfg.q_lateral
    b_lon = hz * dt
    k_lon = -(b_lon * cfg.q_longitudinal) / (b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal)
    a_f = dt / (dt + cfg.accel_time_constant)
    s_f = dt / (dt + cfg.steering_time_constant)

    states = np.zeros((m, n, N_STATE))
    _track_kernel(np.ascontiguousarray(init), np.ascontiguousarray(ref_poses), np.ascontiguousarray(vel),
                  np.ascontiguousarray(kap), float(wheel_base), float(dt), int(hz), float(k_lon),
                  float(cfg.stopping_velocity), float(cfg.stopping_gain), float(q0), float(q1), float(q2),
                  float(cfg.r_lateral), float(a_f), float(s_f), float(cfg.max_steering_angle), states)
    return states
