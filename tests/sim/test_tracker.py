"""The LQR tracker + bicycle model against a literal, NAVSIM-formulated implementation."""

import numpy as np
import pytest

from r2se.data.geometry import wrap_angle
from r2se.sim.rollout import interpolate_plans
from r2se.sim.tracker import TrackerConfig, curvature_profile, simulate, velocity_profile


def navsim_profiles(poses, dt=0.1):
    """Velocity / curvature fits written as NAVSIM's batch_lqr_utils does (pinv, einsum, banding)."""
    d = np.diff(poses, axis=1)
    xy, dh = d[..., :2], wrap_angle(d[..., 2])
    b, n, _ = xy.shape
    y = xy.reshape(b, -1)
    h = poses[:, :-1, 2]
    col = np.zeros(y.shape)
    col[:, 0::2], col[:, 1::2] = np.cos(h), np.sin(h)
    A = np.repeat(col[..., None] * dt**2, n, axis=2)
    A[..., 0] = col * dt
    A[:, np.repeat(np.triu(np.ones((n, n), bool), k=1), 2, axis=0)] = 0.0
    band = np.zeros((n - 2, n - 1))
    band[:, 1:] = np.eye(n - 2)
    band[:, :-1] = -np.eye(n - 2)  # overwrites: nuPlan's banded matrix as written
    R = np.block([np.zeros((n - 2, 1)), band])
    At = A.transpose(0, 2, 1)
    x = np.einsum("bij,bj->bi", np.linalg.pinv(At @ A + 1e-4 * R.T @ R) @ At, y)
    v = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * dt, axis=1), [(0, 0), (1, 0)])
    A2 = np.repeat(np.tri(n)[None], b, axis=0)
    A2[:, :, 0] = v * dt
    A2[:, 1:, 1:] *= (v * dt**2)[:, None, 1:].transpose(0, 2, 1)
    Q = 1e-2 * np.eye(n)
    Q[0, 0] = 1e-10
    A2t = A2.transpose(0, 2, 1)
    x2 = np.einsum("bij,bj->bi", np.linalg.pinv(A2t @ A2 + Q) @ A2t, dh)
    k = x2[:, :1] + np.pad(np.cumsum(x2[:, 1:] * dt, axis=1), [(0, 0), (1, 0)])
    return v, k


def navsim_simulate(init, poses, L=3.089, dt=0.1, H=10):
    """Step loop with 3x3 matrix products, as BatchLQRTracker + BatchKinematicBicycleModel."""
    b, n, _ = poses.shape
    vp, kp = navsim_profiles(poses)
    st = np.zeros((b, n, 9))
    st[:, 0, :7] = init
    for i in range(n - 1):
        s = st[:, i]
        rh = poses[:, i, 2]
        lat = -(s[:, 0] - poses[:, i, 0]) * np.sin(rh) + (s[:, 1] - poses[:, i, 1]) * np.cos(rh)
        lat_s = np.stack([lat, wrap_angle(s[:, 2] - rh), s[:, 7]], -1)
        r = min(i + H, n - 2)
        kw = np.zeros((b, H))
        kw[:, : r - i] = kp[:, i:r]
        kw[:, r - i:] = kp[:, r, None]
        v0, vref = s[:, 3], vp[:, r]
        stop = (vref <= 0.2) & (v0 <= 0.2)
        acc = np.where(stop, -0.5 * (v0 - vref), -(1.0 * 10) / (1.0 * 10 * 1.0 + 1) * (v0 - vref))
        vj = v0[:, None] + np.arange(H) * dt * acc[:, None]
        A, B, g = np.tile(np.eye(3), (b, 1, 1)), np.zeros((b, 3, 1)), np.zeros((b, 3))
        for j in range(H):
            M = np.tile(np.eye(3), (b, 1, 1))
            M[:, 0, 1], M[:, 1, 2] = vj[:, j] * dt, vj[:, j] * dt / L
            aff = np.zeros((b, 3))
            aff[:, 1] = -vj[:, j] * kw[:, j] * dt
            A, B, g = M @ A, M @ B + np.array([[0], [0], [dt]]), np.einsum("bij,bj->bi", M, g) + aff
        e = np.einsum("bij,bj->bi", A, lat_s) + g
        e[:, 1:] = np.arctan2(np.sin(e[:, 1:]), np.cos(e[:, 1:]))
        Q = np.diag([1.0, 10.0, 0.0])
        BtQ = B.transpose(0, 2, 1) @ Q
        sr = np.where(stop, 0.0, (-1 / ((BtQ @ B)[:, 0, 0] + 1.0)) * (BtQ @ e[..., None])[:, 0, 0])
        a_new = s[:, 5] + dt / (dt + 0.2) * (acc - s[:, 5])
        d_f = s[:, 7] + dt / (dt + 0.05) * (dt * sr)
        rate = (d_f - s[:, 7]) / dt
        o = st[:, i + 1]
        o[:, 0] = s[:, 0] + s[:, 3] * np.cos(s[:, 2]) * dt
        o[:, 1] = s[:, 1] + s[:, 3] * np.sin(s[:, 2]) * dt
        o[:, 2] = (s[:, 2] + s[:, 3] * np.tan(s[:, 7]) / L * dt + np.pi) % (2 * np.pi) - np.pi
        o[:, 3] = s[:, 3] + a_new * dt
        o[:, 5], o[:, 7], o[:, 8] = a_new, np.clip(s[:, 7] + rate * dt, -np.pi / 3, np.pi / 3), rate
    return st


def random_plans(rng, m=24):
    t = np.arange(1, 9) * 0.5
    v0 = rng.uniform(0, 15, (m, 1))
    acc = rng.uniform(-4, 3, (m, 1))
    s = np.maximum(v0 * t + 0.5 * acc * t**2, 0)
    h = rng.normal(0, 0.02, (m, 1)) * s
    return np.stack([s * np.cos(h), s * np.sin(h) + rng.normal(0, 0.3, (m, 8)), h], -1), v0[:, 0]


def test_profiles_equal_navsim_formulation(rng):
    plans, _ = random_plans(rng)
    poses = interpolate_plans(np.array([5.0, -3.0, 0.7]), plans)
    v_ref, k_ref = navsim_profiles(poses)
    v = velocity_profile(poses, 0.1, 1e-4)
    k = curvature_profile(poses, v, TrackerConfig())
    np.testing.assert_allclose(v, v_ref, atol=1e-9)
    np.testing.assert_allclose(k, k_ref, atol=1e-9)


def test_simulation_equals_navsim_formulation(rng):
    plans, v0 = random_plans(rng)
    origin = np.array([5.0, -3.0, 0.7])
    poses = interpolate_plans(origin, plans)
    for speed in (0.0, 0.1, 8.0):
        init = np.array([*origin, speed, 0.0, 0.5, 0.0])
        np.testing.assert_allclose(simulate(init, poses, 3.089)[..., :8], navsim_simulate(init, poses)[..., :8],
                                   atol=1e-9)


def test_constant_speed_straight_is_exact():
    # 10 m/s along x from rest pose: every state is x = 10 t, v = 10, a = 0.
    plans = np.zeros((1, 8, 3))
    plans[0, :, 0] = 10.0 * np.arange(1, 9) * 0.5
    poses = interpolate_plans(np.zeros(3), plans)
    st = simulate(np.array([0, 0, 0, 10.0, 0, 0, 0]), poses, 3.089)
    np.testing.assert_allclose(st[0, :, 0], 10.0 * np.arange(41) * 0.1, atol=1e-9)
    np.testing.assert_allclose(st[0, :, 3], 10.0, atol=1e-9)
    np.testing.assert_allclose(st[0, :, [1, 2, 5]], 0.0, atol=1e-9)


def test_first_bicycle_step_by_hand():
    # From 8 m/s with a stand-still reference the stopping controller is not active (v > 0.2):
    # a_cmd = -(10/11) (8 - v_ref); the actuator lag gives a_1 = (0.1 / 0.3) a_cmd and
    # x_1 = 8 * 0.1 (Euler with the old speed), v_1 = 8 + 0.1 a_1.
    poses = interpolate_plans(np.zeros(3), np.zeros((1, 8, 3)))
    init = np.array([0, 0, 0, 8.0, 0, 0, 0])
    st = simulate(init, poses, 3.089)
    v_ref = velocity_profile(poses, 0.1, 1e-4)[0, 10]
    a_cmd = -(10 / 11) * (8.0 - v_ref)
    assert st[0, 1, 5] == pytest.approx(a_cmd / 3.0)
    assert st[0, 1, 0] == pytest.approx(0.8)
    assert st[0, 1, 3] == pytest.approx(8.0 + 0.1 * a_cmd / 3.0)
