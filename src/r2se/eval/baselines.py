"""Reference planners for the evaluation table: each maps a scene to one plan [8, 3] (ego frame).

* ``constant_velocity``: keeps the current speed and heading (uses ego status only);
* ``expert``: the logged expert future (NAVSIM's "human" row; privileged: it is the future);
* ``pdm_closed``: the scene's PDM-Closed reference (privileged: ground-truth objects and map).

The learned planners (ego-status MLP, the generalist) come with the planner contract (issue 4).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from r2se.bench.scenes import expert_plan
from r2se.data.geometry import absolute_to_relative
from r2se.data.scene import Scene

PLAN_T = np.arange(1, 9) * 0.5  # [s]


def constant_velocity(scene: Scene) -> np.ndarray:
    e = scene.ego
    v = float(e.vx[e.index_t0])
    return np.stack([v * PLAN_T, np.zeros(8), np.zeros(8)], axis=1)


def expert(scene: Scene) -> np.ndarray:
    return expert_plan(scene)


def pdm_closed(scene: Scene) -> np.ndarray:
    ref = scene.reference
    if ref is None:
        from r2se.sim.scorer import MetricCache

        ref = MetricCache(scene).reference
    e = scene.ego
    i0 = e.index_t0
    heading = np.unwrap(ref.heading)
    poses = np.stack([np.interp(PLAN_T, ref.t, ref.x), np.interp(PLAN_T, ref.t, ref.y),
                      np.interp(PLAN_T, ref.t, heading)], axis=1)
    return absolute_to_relative(np.array([e.x[i0], e.y[i0], e.heading[i0]]), poses)


BASELINES: dict[str, Callable[[Scene], np.ndarray]] = {
    "constant_velocity": constant_velocity,
    "expert": expert,
    "pdm_closed": pdm_closed,
}
