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

import numpy as np

from r2se.data.geometry import principal_value, wrap_angle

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


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi]; equals atan2(sin a, cos a) up to rounding, without the trigonometry."""
    return a - _TWO_PI * np.round(a / _TWO_PI)


_TWO_PI = 2.0 * np.pi


def _principal_value(a: np.ndarray) -> np.ndarray:
    """nuPlan's ``principal_value`` ((a + pi) mod 2 pi - pi), without the modulo where |a| < pi."""
    out = a.copy()
    big = np.abs(a) >= np.pi
    if big.any():
        out[big] = principal_value(a[big])
    return out


def _prefix_sum_stack(a: np.ndarray) -> np.ndarray:
    """Cumulative sum along axis 1 of [K, H, M] (see :func:`_prefix_sum`)."""
    if a.shape[2] < 256:
        return np.cumsum(a, axis=1)
    out = np.empty_like(a)
    out[:, 0] = a[:, 0]
    for j in range(1, a.shape[1]):
        np.add(out[:, j - 1], a[:, j], out=out[:, j])
    return out


def _prefix_sum(a: np.ndarray) -> np.ndarray:
    """Cumulative sum along axis 0 of a short [H, M] array (numpy's cumsum is slow on axis 0 for
    large M; for small M the loop's overhead is larger)."""
    if a.shape[1] < 256:
        return np.cumsum(a, axis=0)
    out = np.empty_like(a)
    out[0] = a[0]
    for j in range(1, len(a)):
        np.add(out[j - 1], a[j], out=out[j])
    return out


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
    n_prof = n - 1
    q0, q1, q2 = cfg.q_lateral
    b_lon = hz * dt
    k_lon = -(b_lon * cfg.q_longitudinal) / (b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal)
    a_f = dt / (dt + cfg.accel_time_constant)
    s_f = dt / (dt + cfg.steering_time_constant)
    j_steps = np.arange(hz, dtype=np.float64)
    jdt = (j_steps * dt)[:, None]
    kap_t = np.ascontiguousarray(kap.T)  # [n-1, M]

    # Time-major, contiguous copies: every per-step slice below is a contiguous [M] row.
    ref_x = np.ascontiguousarray(ref_poses[..., 0].T)  # [n, M]
    ref_y = np.ascontiguousarray(ref_poses[..., 1].T)
    ref_h = np.ascontiguousarray(ref_poses[..., 2].T)
    sin_ref, cos_ref = np.sin(ref_h), np.cos(ref_h)
    vel_t = np.ascontiguousarray(vel.T)  # [n-1, M]
    states = np.zeros((m, n, N_STATE))
    states[:, 0, :7] = init

    x, y, th = init[:, 0].copy(), init[:, 1].copy(), init[:, 2].copy()
    v, acc = init[:, 3].copy(), init[:, 5].copy()
    delta = np.zeros(m)
    kwin = np.empty((hz, m))  # [hz, M]: time first, so prefix sums run across the batch
    terms = np.empty((4, hz, m))  # pa, pb, pb * j dt, gj
    for i in range(n - 1):
        e_lat = -(x - ref_x[i]) * sin_ref[i] + (y - ref_y[i]) * cos_ref[i]
        e_head = _wrap(th - ref_h[i])
        r_idx = min(i + hz, n_prof - 1)
        v_ref = vel_t[r_idx]
        length = r_idx - i
        kwin[:length] = kap_t[i:r_idx]
        kwin[length:] = kap_t[r_idx]

        stop = (v_ref <= cfg.stopping_velocity) & (v <= cfg.stopping_velocity)
        a_cmd = np.where(stop, -cfg.stopping_gain * (v - v_ref), k_lon * (v - v_ref))

        # Lateral LTV system over the horizon, composed in closed form:
        # Phi_j = [[1, pa_j, 0], [0, 1, pb_j], [0, 0, 1]], b = [0, 0, dt], g_j = [0, gj, 0] with
        # pa_j = v_j dt, pb_j = v_j dt / L, gj = -v_j kappa_j dt, v_j = v + j a dt. Products of such
        # matrices are prefix sums: a01 = sum pa, a12 = sum pb, a02 = sum_j pa_j sum_{i<j} pb_i;
        # b2 = hz dt, b1 = sum_j pb_j (j dt), b0 = sum_j pa_j b1_{<j}; g1 = sum gj, g0 = sum_j pa_j g1_{<j}.
        pa = (v + jdt * a_cmd) * dt  # [hz, M]
        terms[0] = pa
        np.divide(pa, wheel_base, out=terms[1])  # pb
        np.multiply(terms[1], jdt, out=terms[2])  # pb * j dt
        np.multiply(pa, kwin, out=terms[3])
        np.negative(terms[3], out=terms[3])  # gj
        cs = _prefix_sum_stack(terms)  # [4, hz, M]
        sums = cs[:, -1]  # [4, M]: sum pa, sum pb, sum pb j dt, sum gj
        cross = np.einsum("jm,kjm->km", pa, cs[1:] - terms[1:])  # a02, b0, g0
        a01, a12, b1, g1 = sums[0], sums[1], sums[2], sums[3]
        a02, b0, g0 = cross[0], cross[1], cross[2]
        b2 = hz * dt
        e0 = e_lat + a01 * e_head + a02 * delta + g0
        e1 = _wrap(e_head + a12 * delta + g1)
        e2 = delta  # |steering| <= pi / 3: wrapping is the identity
        num = q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2
        den = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2 + cfg.r_lateral
        steer_rate_cmd = np.where(stop, 0.0, -num / den)

        # Kinematic bicycle with first-order actuator lag; Euler with the old v, heading, steering.
        acc_new = acc + a_f * (a_cmd - acc)
        delta_ideal = delta + dt * steer_rate_cmd
        delta_f = delta + s_f * (delta_ideal - delta)
        steer_rate = (delta_f - delta) / dt
        x = x + v * np.cos(th) * dt
        y = y + v * np.sin(th) * dt
        th = _principal_value(th + v * np.tan(delta) / wheel_base * dt)
        v = v + acc_new * dt
        acc = acc_new
        delta = np.clip(delta + steer_rate * dt, -cfg.max_steering_angle, cfg.max_steering_angle)
        row = states[:, i + 1]
        row[:, X], row[:, Y], row[:, HEADING], row[:, VX], row[:, AX], row[:, STEER], row[:, STEER_RATE] = (
            x, y, th, v, acc, delta, steer_rate)
    return states
