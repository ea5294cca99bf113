"""SE(2) geometry on numpy arrays: angle wrapping, frame changes, oriented boxes.

Poses are ``[..., 3]`` arrays of (x [m], y [m], heading [rad]).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi] via atan2 (NAVSIM's ``normalize_angle``)."""
    a = np.asarray(angle, dtype=np.float64)
    return np.arctan2(np.sin(a), np.cos(a))


def principal_value(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi) via modulo (nuPlan's ``principal_value``, used by the bicycle model)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def relative_to_absolute(origin: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """Compose ``origin`` [3] with relative poses ``rel`` [..., 3] (origin frame -> global)."""
    x0, y0, h0 = float(origin[0]), float(origin[1]), float(origin[2])
    c, s = np.cos(h0), np.sin(h0)
    out = np.empty(np.shape(rel), dtype=np.float64)
    out[..., 0] = x0 + c * rel[..., 0] - s * rel[..., 1]
    out[..., 1] = y0 + s * rel[..., 0] + c * rel[..., 1]
    out[..., 2] = wrap_angle(h0 + rel[..., 2])
    return out


def absolute_to_relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Express global poses [..., 3] in the frame of ``origin`` [3] (inverse of the above)."""
    x0, y0, h0 = float(origin[0]), float(origin[1]), float(origin[2])
    c, s = np.cos(h0), np.sin(h0)
    dx, dy = poses[..., 0] - x0, poses[..., 1] - y0
    out = np.empty(np.shape(poses), dtype=np.float64)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(poses[..., 2] - h0)
    return out


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, half_length: float | np.ndarray,
                half_width: float | np.ndarray) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes in NAVSIM's order FL, RL, RR, FR (centre x, y)."""
    c, s = np.cos(heading), np.sin(heading)
    hl = np.asarray(half_length)
    hw = np.asarray(half_width)
    lx, ly = c * hl, s * hl  # half-length along heading
    wx, wy = -s * hw, c * hw  # half-width to the left
    out = np.empty(np.shape(x) + (4, 2), dtype=np.float64)
    out[..., 0, 0], out[..., 0, 1] = x + lx + wx, y + ly + wy  # front left
    out[..., 1, 0], out[..., 1, 1] = x - lx + wx, y - ly + wy  # rear left
    out[..., 2, 0], out[..., 2, 1] = x - lx - wx, y - ly - wy  # rear right
    out[..., 3, 0], out[..., 3, 1] = x + lx - wx, y + ly - wy  # front right
    return out
