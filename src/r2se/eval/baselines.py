"""Reference planners for the evaluation table: each maps a scene to one plan [8, 3] (ego frame).

* ``constant_velocity``: keeps the current speed and heading (uses ego status only);
* ``expert``: the logged expert future (NAVSIM's "human" row; privileged: it is the future);
* ``pdm_closed``: the scene's PDM-Closed reference (privileged: ground-truth objects and map).

The learned planners (ego-status MLP, the generalist) come with the planner contract (issue 4).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from r2se.data.plans import PLAN_T_S, expert_plan, reference_plan
from r2se.data.scene import Scene

PLAN_T = PLAN_T_S


def constant_velocity(scene: Scene) -> np.ndarray:
    e = scene.ego
    v = float(e.vx[e.index_t0])
    return np.stack([v * PLAN_T, np.zeros(8), np.zeros(8)], axis=1)


def expert(scene: Scene) -> np.ndarray:
    return expert_plan(scene)


def pdm_closed(scene: Scene) -> np.ndarray:
    if scene.reference is None:
        from dataclasses import replace

        from r2se.sim.scorer import MetricCache

        scene = replace(scene, reference=MetricCache(scene).reference)
    return reference_plan(scene)


BASELINES: dict[str, Callable[[Scene], np.ndarray]] = {
    "constant_velocity": constant_velocity,
    "expert": expert,
    "pdm_closed": pdm_closed,
}
