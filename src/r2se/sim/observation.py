"""The scoring observation: every object's box at 10 Hz over t = 0 ... 5 s (51 frames).

As NAVSIM's ``PDMObservation`` built from the logged future: a frame holds an object when the
frame time lies within the object's first and last sample (linear interpolation of x, y,
unwrapped heading, vx, vy in between; exact samples are used as they are); a track with a single
sample is copied into every frame. An object's first appearance in the observation decides
whether it counts as stopped (speed <= 0.05 m/s); static object types always count as stopped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from r2se.data.scene import AGENT_TYPES, Scene

N_FRAMES = 51  # t = 0.0 ... 5.0 s
FRAME_DT_S = 0.1
STOPPED_SPEED_THRESHOLD = 5e-2  # [m/s] nuPlan's collision classification threshold
_EPS_S = 1e-6


@dataclass(frozen=True, eq=False)
class Observation:
    ids: tuple[str, ...]
    types: tuple[str, ...]
    present: np.ndarray  # [N, 51] bool
    x: np.ndarray  # [N, 51] box centre [m]; undefined where not present
    y: np.ndarray  # [N, 51]
    heading: np.ndarray  # [N, 51] [rad]
    half_length: np.ndarray  # [N] [m]
    half_width: np.ndarray  # [N] [m]
    is_agent: np.ndarray  # [N] bool: vehicle / pedestrian / bicycle (at-fault NC 0) vs static (0.5)
    stopped: np.ndarray  # [N] bool: at first appearance

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def radius(self) -> np.ndarray:
        return np.hypot(self.half_length, self.half_width)


def build_observation(scene: Scene) -> Observation:
    times = np.arange(N_FRAMES) * FRAME_DT_S
    n = len(scene.agents)
    present = np.zeros((n, N_FRAMES), dtype=bool)
    xs, ys, hs = (np.zeros((n, N_FRAMES)) for _ in range(3))
    stopped = np.zeros(n, dtype=bool)
    for i, a in enumerate(scene.agents):
        if len(a.t) == 1:
            present[i] = True
            xs[i], ys[i], hs[i] = a.x[0], a.y[0], a.heading[0]
            vx0, vy0 = a.vx[0], a.vy[0]
        else:
            mask = (times >= a.t[0] - _EPS_S) & (times <= a.t[-1] + _EPS_S)
            present[i] = mask
            frames = np.flatnonzero(mask)
            # fast path: the track has a sample exactly at every frame it spans (10 Hz logs)
            k = np.rint(a.t / FRAME_DT_S).astype(np.int64)
            on_frame = (np.abs(a.t - k * FRAME_DT_S) <= _EPS_S) & (k >= 0) & (k < N_FRAMES)
            if len(frames) and np.count_nonzero(on_frame) == len(frames) and np.array_equal(k[on_frame], frames):
                sel = np.flatnonzero(on_frame)
                xs[i, frames], ys[i, frames], hs[i, frames] = a.x[sel], a.y[sel], a.heading[sel]
                vx0, vy0 = a.vx[sel[0]], a.vy[sel[0]]
                stopped[i] = a.is_static_type or float(np.hypot(vx0, vy0)) <= STOPPED_SPEED_THRESHOLD
                continue
            tq = np.clip(times[mask], a.t[0], a.t[-1])
            xs[i, mask] = np.interp(tq, a.t, a.x)
            ys[i, mask] = np.interp(tq, a.t, a.y)
            hs[i, mask] = np.interp(tq, a.t, np.unwrap(a.heading))
            vxs = np.interp(tq, a.t, a.vx)
            vys = np.interp(tq, a.t, a.vy)
            # snap frames that coincide with a sample to the sample itself (bit-exact boxes)
            k = np.searchsorted(a.t, tq)
            k = np.clip(k, 0, len(a.t) - 1)
            hit = np.abs(a.t[k] - tq) <= _EPS_S
            idx = np.flatnonzero(mask)
            xs[i, idx[hit]], ys[i, idx[hit]], hs[i, idx[hit]] = a.x[k[hit]], a.y[k[hit]], a.heading[k[hit]]
            vxs[hit], vys[hit] = a.vx[k[hit]], a.vy[k[hit]]
            vx0, vy0 = (vxs[0], vys[0]) if len(vxs) else (0.0, 0.0)
        stopped[i] = a.is_static_type or float(np.hypot(vx0, vy0)) <= STOPPED_SPEED_THRESHOLD
    return Observation(
        ids=tuple(a.id for a in scene.agents),
        types=tuple(a.type for a in scene.agents),
        present=present,
        x=xs,
        y=ys,
        heading=hs,
        half_length=np.array([a.length / 2.0 for a in scene.agents]),
        half_width=np.array([a.width / 2.0 for a in scene.agents]),
        is_agent=np.array([a.type in AGENT_TYPES for a in scene.agents], dtype=bool),
        stopped=stopped,
    )


def constant_velocity_observation(obs: Observation, velocities: np.ndarray) -> Observation:
    """Objects present at t0 moved at constant velocity [N, 2] (global, m/s) over all 51 frames.

    PDM-Closed plans and scores its proposals against such forecasts, not the logged future.
    """
    keep = np.flatnonzero(obs.present[:, 0])
    t = np.arange(N_FRAMES) * FRAME_DT_S
    v = velocities[keep]
    return Observation(
        ids=tuple(obs.ids[i] for i in keep),
        types=tuple(obs.types[i] for i in keep),
        present=np.ones((len(keep), N_FRAMES), dtype=bool),
        x=obs.x[keep, :1] + v[:, :1] * t,
        y=obs.y[keep, :1] + v[:, 1:] * t,
        heading=np.repeat(obs.heading[keep, :1], N_FRAMES, axis=1),
        half_length=obs.half_length[keep],
        half_width=obs.half_width[keep],
        is_agent=obs.is_agent[keep],
        stopped=obs.stopped[keep],
    )
