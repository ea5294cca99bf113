"""NAVSIM v2's Extended PDM Score (EPDMS), one frame, as navsim v2 computes it (``pdm_scorer.py``,
``evaluate/pdm_score.py``, ``docs/metrics.md``):

    EPDMS = NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC) / 14

* LK (lane keeping, {0, 1}): 0 when the ego box centre is more than 0.5 m from the route centerline
  for >= ceil(2.0 s / 0.1 s) = 20 consecutive 10 Hz states; states whose centre is in an
  intersection are skipped (they neither count nor reset the run, as navsim's ``continue``).
* HC (history comfort, {0, 1}): NAVSIM v1's six comfort checks over the logged ego history at 10 Hz
  (the 1.5 s of NAVSIM's 4 history frames, t0 excluded) followed by the simulated states.
* TLC (traffic-light compliance, {0, 1}): 0 when the ego box intersects the polygon of a route lane
  connector whose light is red, at any simulated step. Scenes converted from NAVSIM logs carry the
  current frame's light states (``meta.navsim.traffic_lights``); r2se holds them for the whole
  horizon (navsim v2 reads each future frame's states). The embedded benchmark has no traffic
  lights: TLC = 1 there.
* EP is normalised as in v1, but against the reference masked by all four multipliers.
* The human penalty filter: the logged expert future is scored the same way on its own; every
  sub-score on which the human gets 0 is set to 1 for the agent, then EPDMS is recomputed.
* EC (two-frame extended comfort) compares plans of successive frames; navsim excludes it from a
  frame's score (it enters only the two-stage aggregation), and so does this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from r2se.sim import subscores as S
from r2se.sim.pdms import ep_against_reference
from r2se.sim.rollout import SIM_DT_S

EPDMS_WEIGHTS = {"EP": 5.0, "TTC": 5.0, "LK": 2.0, "HC": 2.0}
MULTIPLIERS = ("NC", "DAC", "DDC", "TLC")
SUBSCORES_V2 = ("NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC")


@dataclass(frozen=True)
class EPDMSConfig:
    lane_keeping_deviation_limit_m: float = 0.5  # [m]
    lane_keeping_horizon_s: float = 2.0  # [s] of consecutive deviation that fails LK
    history_s: float = 1.5  # [s] of logged ego history in HC (NAVSIM's 4 history frames at 0.5 s)
    human_penalty_filter: bool = True


def lane_keeping(deviation_m: np.ndarray, in_intersection: np.ndarray, limit_m: float, steps_required: int) -> np.ndarray:
    """LK [M] in {0, 1} from the centre's distance to the centerline [M, T] and intersection flags [M, T]."""
    m, t = deviation_m.shape
    out = np.ones(m)
    run = np.zeros(m, dtype=np.int64)
    failed = np.zeros(m, dtype=bool)
    for k in range(t):
        counted = ~in_intersection[:, k]
        exceeds = deviation_m[:, k] > limit_m
        run = np.where(counted, np.where(exceeds, run + 1, 0), run)  # intersections: skipped, no reset
        failed |= counted & (run >= steps_required)
    out[failed] = 0.0
    return out


def history_comfort(history_states: np.ndarray | None, states: np.ndarray, dt: float = SIM_DT_S) -> np.ndarray:
    """HC [M] in {0, 1}: comfort over the history states [H, 9] (t < 0) followed by states [M, T, 9]."""
    if history_states is None or len(history_states) == 0:
        return S.comfort(states, dt)
    padded = np.concatenate([np.broadcast_to(history_states, (len(states), *history_states.shape)), states], axis=1)
    return S.comfort(padded, dt)


def red_light_lanes(scene) -> list[str]:
    """Lane connectors on the route whose light is red at t0 (``meta.navsim.traffic_lights``, as
    :mod:`r2se.navsim.logs` keeps it: [lane_connector_id, is_red]); [] for scenes without lights."""
    lights = ((scene.meta or {}).get("navsim") or {}).get("traffic_lights") or []
    route = set(scene.route.lane_ids)
    return [str(i) for i, red in lights if red and str(i) in route]


def traffic_light_compliance(corners: np.ndarray, red_polygons: list) -> np.ndarray:
    """TLC [M]: 0 where the ego box (corners [M, T, 4, 2]) intersects a red-light polygon at any step,
    else 1 (navsim v2 ``_calculate_traffic_light_compliance``: the red lane connectors are objects of
    the observation, matched by the ``intersects`` predicate)."""
    import shapely

    m = corners.shape[0]
    out = np.ones(m)
    if not red_polygons:
        return out
    boxes = shapely.polygons(corners.reshape(-1, 4, 2))  # [M T]
    tree = shapely.STRtree(red_polygons)
    hit, _ = tree.query(boxes, predicate="intersects")
    out[np.unique(hit // corners.shape[1])] = 0.0
    return out


def aggregate_epdms(sub: dict[str, np.ndarray]) -> np.ndarray:
    """EPDMS [M] = prod(NC, DAC, DDC, TLC) * (5 EP + 5 TTC + 2 LK + 2 HC) / 14."""
    mult = np.prod([sub[k] for k in MULTIPLIERS], axis=0)
    w = sum(EPDMS_WEIGHTS.values())
    return mult * sum(EPDMS_WEIGHTS[k] * sub[k] for k in EPDMS_WEIGHTS) / w


def human_filter(agent: dict[str, np.ndarray], human: dict[str, float]) -> dict[str, np.ndarray]:
    """Sub-scores on which the human scores 0 are set to 1 for the agent (navsim v2's human penalty filter)."""
    out = {k: np.array(v, dtype=np.float64, copy=True) for k, v in agent.items()}
    for k in SUBSCORES_V2:
        if k in out and human.get(k, 1.0) == 0.0:
            out[k][:] = 1.0
    return out


def _history_states(scene, seconds: float) -> np.ndarray:
    """The logged ego states at 10 Hz over [-seconds, 0) as simulator states [H, 9] (steering columns 0)."""
    e = scene.ego
    t = np.round(np.arange(-seconds, -1e-9, SIM_DT_S), 6)
    t = t[t >= e.t[0] - 1e-9]
    if len(t) == 0:
        return np.zeros((0, 9))
    heading = np.unwrap(e.heading)
    cols = [np.interp(t, e.t, x) for x in (e.x, e.y, heading, e.vx, e.vy, e.ax, e.ay)]
    return np.stack(cols + [np.zeros_like(t), np.zeros_like(t)], axis=1)


class EPDMSScorer:
    """EPDMS of candidate plans [M, 8, 3] of one scene, on top of its :class:`r2se.sim.scorer.MetricCache`."""

    def __init__(self, cache, cfg: EPDMSConfig = EPDMSConfig()):
        from shapely import LineString

        import shapely

        self.cache, self.cfg = cache, cfg
        self.line = LineString(cache.centerline)
        red = set(red_light_lanes(cache.scene))
        self.red_polygons = [shapely.Polygon(lane.polygon) for lane in cache.scene.map.lanes if lane.id in red]
        self.history = _history_states(cache.scene, cfg.history_s)
        self.steps = int(math.ceil(cfg.lane_keeping_horizon_s / SIM_DT_S - 1e-9))
        ref = self._subscores(cache.reference_states)
        self.reference = {k: float(v[0]) for k, v in ref.items()}
        self.human = None
        scene = cache.scene
        if cfg.human_penalty_filter and scene.has_future:
            from r2se.data.plans import expert_plan

            hp = expert_plan(scene)[None]
            hs = cache.simulate(hp)
            if np.isfinite(hs).all():
                sub = self._subscores(hs)
                sub["EP"] = np.ones(1)  # alone among its proposals, the human's own progress normalises to 1
                self.human = {k: float(v[0]) for k, v in sub.items()}

    def _subscores(self, states: np.ndarray) -> dict[str, np.ndarray]:
        import shapely

        c = self.cache
        ev = c._evaluate(states)
        center, corners = c._geometry(states)
        dev = shapely.distance(shapely.points(center.reshape(-1, 2)), self.line).reshape(center.shape[:2])
        bits = c.layers.drivable.bits(center[..., 0].reshape(-1), center[..., 1].reshape(-1))
        inter = np.any((bits & c.layers.intersection_mask) != 0, axis=1).reshape(center.shape[:2])
        return {"NC": ev.nc, "DAC": ev.dac, "DDC": ev.ddc, "TLC": traffic_light_compliance(corners, self.red_polygons), "TTC": ev.ttc,
                "LK": lane_keeping(dev, inter, self.cfg.lane_keeping_deviation_limit_m, self.steps),
                "HC": history_comfort(self.history, states), "raw": ev.progress}

    def score(self, poses: np.ndarray) -> dict[str, np.ndarray]:
        """{NC, DAC, DDC, TLC, EP, TTC, LK, HC, EPDMS: [M]} (after the human filter) and ``reason`` [M]."""
        from r2se.sim.rollout import check_plans, finite_mask, plausible_mask

        poses = check_plans(poses)
        m = len(poses)
        with np.errstate(invalid="ignore"):
            ok = finite_mask(poses) & plausible_mask(poses)
        sub = {k: np.zeros(m) for k in (*SUBSCORES_V2, "raw")}
        reason = ["" if o else "non_finite_or_implausible_pose" for o in ok]
        idx = np.flatnonzero(ok)
        if len(idx):
            with np.errstate(over="ignore", invalid="ignore"):
                states = self.cache.simulate(poses[idx])
            good = np.isfinite(states).all(axis=(1, 2))
            for i in idx[~good]:
                reason[i] = "simulation_diverged"
            if good.any():
                got = self._subscores(states[good])
                for k, v in got.items():
                    sub[k][idx[good]] = v
        mult = np.prod([sub[k] for k in MULTIPLIERS], axis=0)
        ref_mult = float(np.prod([self.reference[k] for k in MULTIPLIERS]))
        thr = self.cache.cfg.progress_distance_threshold_m
        sub["EP"] = ep_against_reference(sub["raw"], mult, self.reference["raw"], ref_mult, thr)
        valid = np.array([r == "" for r in reason])
        sub["EP"] = np.where(valid, sub["EP"], 0.0)
        sub.pop("raw")
        if self.human is not None:
            sub = human_filter(sub, self.human)
            for k in SUBSCORES_V2:
                sub[k] = np.where(valid, sub[k], 0.0)
        sub["EPDMS"] = aggregate_epdms(sub)
        return {**sub, "reason": reason}

