"""Log-replay rollout of planned trajectories: ego-frame poses -> 41 states at 10 Hz -> simulation.

A plan is 8 poses (x, y, heading) at t = 0.5 ... 4.0 s in the ego rear-axle frame at t0, exactly
as a NAVSIM submission. As NAVSIM v1.1 does, the poses are made global, prefixed with the real
initial ego pose, interpolated piecewise-linearly in time (headings unwrapped) to t = 0, 0.1, ...
4.0 s, and tracked by the LQR + kinematic bicycle model of :mod:`r2se.sim.tracker`. All metrics are
computed on the simulated states.
"""

from __future__ import annotations

import numpy as np

from r2se.data.geometry import relative_to_absolute, wrap_angle
from r2se.data.scene import ReferenceTrajectory
from r2se.sim.tracker import TrackerConfig, simulate

PLAN_POSES = 8  # poses per plan
PLAN_INTERVAL_S = 0.5  # [s] between plan poses
HORIZON_S = 4.0  # [s] scored horizon
SIM_DT_S = 0.1  # [s]
N_SIM = int(round(HORIZON_S / SIM_DT_S)) + 1  # 41 states, t = 0 ... 4.0 s


class PlanError(ValueError):
    """Candidate plans with the wrong shape."""


def check_plans(poses: np.ndarray, source: str = "poses") -> np.ndarray:
    """Validate candidate plans: a float array [M, 8, 3] (a single [8, 3] plan becomes M = 1).

    Non-finite values are *not* an error here: such candidates are scored 0 with the reason
    ``non_finite_pose`` (see :func:`finite_mask`). A wrong shape is a :class:`PlanError`.
    """
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise PlanError(f"{source}: expected numbers of shape [M, 8, 3] ({type(exc).__name__}: {exc})") from None
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (PLAN_POSES, 3):
        raise PlanError(
            f"{source}: expected shape [M, {PLAN_POSES}, 3] (x, y, heading at t = 0.5 ... 4.0 s in the ego "
            f"rear-axle frame), got {list(arr.shape)}"
        )
    if len(arr) == 0:
        raise PlanError(f"{source}: no candidates (shape [0, {PLAN_POSES}, 3]); give at least one plan")
    return arr


PLAN_LIMIT_M = 1e3  # [m] |x|, |y| of a plan pose in 4 s (250 m/s): beyond it the plan is scored 0, "implausible_pose"
PLAN_HEADING_LIMIT_RAD = 1e2  # [rad]


def plausible_mask(poses: np.ndarray) -> np.ndarray:
    """[M] True where a (finite) plan stays within :data:`PLAN_LIMIT_M` and :data:`PLAN_HEADING_LIMIT_RAD`."""
    a = np.abs(poses)
    return (a[..., :2].max(axis=(1, 2)) <= PLAN_LIMIT_M) & (a[..., 2].max(axis=1) <= PLAN_HEADING_LIMIT_RAD)


def call_planner(planner, scene, passthrough: tuple[type[BaseException], ...] = ()) -> tuple[np.ndarray | None, str]:
    """``planner(scene)`` as a plan [8, 3], or None and why it is unusable: it raised
    (``planner_error: ...``), has the wrong shape (``bad_plan_shape [...]``), holds NaN / inf
    (``non_finite_pose``) or leaves :data:`PLAN_LIMIT_M` (``implausible_pose``). A user's planner
    failing is a score of 0 for that scene, not the end of an evaluation. Exceptions of the types in
    ``passthrough`` are raised, not caught."""
    try:
        plan = np.asarray(planner(scene), dtype=np.float64)
    except passthrough:
        raise
    except Exception as exc:
        return None, f"planner_error: {type(exc).__name__}: {str(exc)[:120]}"
    if plan.shape != (PLAN_POSES, 3):
        return None, f"bad_plan_shape {list(plan.shape)} (expected [{PLAN_POSES}, 3])"
    if not finite_mask(plan[None])[0]:
        return None, "non_finite_pose"
    if not plausible_mask(plan[None])[0]:
        return None, "implausible_pose"
    return plan, ""


def finite_mask(poses: np.ndarray) -> np.ndarray:
    """[M] True where a plan's 24 numbers are all finite."""
    return np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)


def interpolate_plans(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Ego-frame plans [M, 8, 3] -> global rear-axle poses [M, 41, 3] at 10 Hz (t = 0 ... 4 s).

    Knots: the initial pose ``origin`` [3] at t = 0 and the 8 plan poses at 0.5 s spacing. Every
    sample time falls on a knot or on a fixed fraction k / 5 of a knot interval, so the linear
    interpolation is one fixed weighting.
    """
    m = len(poses)
    glob = relative_to_absolute(origin, poses)  # [M, 8, 3]
    knots = np.empty((m, PLAN_POSES + 1, 3))
    knots[:, 0] = origin
    knots[:, 1:] = glob
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    per = int(round(PLAN_INTERVAL_S / SIM_DT_S))  # 5 samples per knot interval
    frac = np.arange(per) / per  # [5]
    lo = knots[:, :-1, None, :]  # [M, 8, 1, 3]
    hi = knots[:, 1:, None, :]
    seg = lo + (hi - lo) * frac[None, None, :, None]  # [M, 8, 5, 3]
    out = np.empty((m, N_SIM, 3))
    out[:, :-1] = seg.reshape(m, -1, 3)
    out[:, -1] = knots[:, -1]
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def sample_reference(reference: ReferenceTrajectory) -> np.ndarray:
    """Reference poses [1, 41, 3] at t = 0 ... 4 s (linear in time, headings unwrapped)."""
    times = np.arange(N_SIM) * SIM_DT_S
    heading = np.unwrap(reference.heading)
    out = np.empty((1, N_SIM, 3))
    out[0, :, 0] = np.interp(times, reference.t, reference.x)
    out[0, :, 1] = np.interp(times, reference.t, reference.y)
    out[0, :, 2] = wrap_angle(np.interp(times, reference.t, heading))
    return out


def rollout(initial_state: np.ndarray, global_poses: np.ndarray, wheel_base: float,
            cfg: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """Simulate global reference poses [M, 41, 3] from the initial ego state [7]: states [M, 41, 9]."""
    return simulate(initial_state, global_poses, wheel_base, cfg)
