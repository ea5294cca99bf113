"""Plans read off a scene's logs: the expert's future and the PDM-Closed reference, as [8, 3] plans.

A plan is (x [m], y [m], heading [rad]) at t = 0.5 ... 4.0 s in the ego rear-axle frame at t0.
Both are privileged (the expert's plan is the future itself; the reference was computed with
ground-truth objects and map); they are the "human" and PDM-Closed rows of the evaluation.
"""

from __future__ import annotations

import numpy as np

from r2se.data.geometry import absolute_to_relative
from r2se.data.scene import Scene

PLAN_T_S = np.arange(1, 9) * 0.5  # [s]


def expert_plan(scene: Scene) -> np.ndarray:
    """The logged expert future as a plan [8, 3] (ego frame at t0), i.e. the "human" submission."""
    e = scene.ego
    i0 = e.index_t0
    idx = [int(np.argmin(np.abs(e.t - t))) for t in PLAN_T_S]
    poses = np.stack([e.x[idx], e.y[idx], e.heading[idx]], axis=1)
    return absolute_to_relative(np.array([e.x[i0], e.y[i0], e.heading[i0]]), poses)


def reference_plan(scene: Scene) -> np.ndarray:
    """The scene's stored PDM-Closed reference as a plan [8, 3]; ValueError if the scene has none."""
    ref = scene.reference
    if ref is None:
        raise ValueError(f"scene {scene.token}: no reference trajectory (compute one with r2se.sim.pdm_closed)")
    e = scene.ego
    i0 = e.index_t0
    heading = np.unwrap(ref.heading)
    poses = np.stack([np.interp(PLAN_T_S, ref.t, ref.x), np.interp(PLAN_T_S, ref.t, ref.y),
                      np.interp(PLAN_T_S, ref.t, heading)], axis=1)
    return absolute_to_relative(np.array([e.x[i0], e.y[i0], e.heading[i0]]), poses)
