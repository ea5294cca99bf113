"""Score candidate plans of a scene with NAVSIM v1.1's PDM score.

:class:`MetricCache` precomputes everything per scene that scoring needs (map layers, the 10 Hz
observation, the simulated reference and its metrics), as NAVSIM's metric cache does; then
:meth:`MetricCache.score` scores M candidates at once, vectorised, simulation included.

EP normalisation: by default each candidate is normalised against the reference alone, exactly
as NAVSIM's ``pdm_score`` (one call per candidate with rows [PDM-Closed, candidate]), so a
candidate's score never depends on the other candidates. ``ScorerConfig(ep_normalization="batch")``
normalises against the best of the reference and *all* candidates instead (what one
``score_proposals`` call over the whole batch would do).

Bad candidates: a plan of the wrong shape raises :class:`r2se.sim.rollout.PlanError`; a plan with
NaN / inf values, or whose simulation diverges, is scored 0 on every sub-score with ``reason``
``non_finite_pose`` / ``simulation_diverged``; it never crashes and never passes silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from r2se.data.geometry import box_corners
from r2se.data.scene import ReferenceTrajectory, Scene
from r2se.sim import subscores as S
from r2se.sim.collision import find_hits
from r2se.sim.map_layers import GridFrame, PolygonLayer
from r2se.sim.observation import Observation, build_observation
from r2se.sim.pdms import ScoreTable, aggregate, ep_against_reference, normalized_progress
from r2se.sim.rollout import (SIM_DT_S, check_plans, finite_mask, interpolate_plans, plausible_mask, rollout,
                              sample_reference)
from r2se.sim.subscores import ScorerConfig
from r2se.sim.tracker import TrackerConfig

SCORE_CHUNK = 4096  # candidates simulated at once (~16 MB of states each block): bounded memory for any M
PRESIMULATED_MAX = 65536  # a presimulated set (the score cache's vocabulary) is matched up to this size


def _bit_mask(indices: list[int], n: int) -> np.ndarray:
    """uint64 words [W] with the given polygon indices set (layout of PolygonLayer.bits)."""
    mask = np.zeros(max(1, (n + 63) // 64), dtype=np.uint64)
    for i in indices:
        mask[i // 64] |= np.uint64(1) << np.uint64(i % 64)
    return mask


@dataclass
class MapLayers:
    drivable: PolygonLayer  # drivable areas, then intersections (which are drivable too)
    lanes: PolygonLayer  # all lane / lane-connector polygons
    intersection_mask: np.ndarray  # bits of ``drivable`` that are intersections
    route_mask: np.ndarray  # bits of ``lanes`` that are on the route
    frame: GridFrame | None = None  # shared cell grid of all layers

    @classmethod
    def from_scene(cls, scene: Scene, center: tuple[float, float]) -> "MapLayers":
        m = scene.map
        route = set(scene.route.lane_ids)
        frame = GridFrame.around(center[0], center[1])
        n_d, n_i = len(m.drivable_areas), len(m.intersections)
        return cls(frame=frame,
                   drivable=PolygonLayer(list(m.drivable_areas) + list(m.intersections), frame),
                   lanes=PolygonLayer([lane.polygon for lane in m.lanes], frame),
                   intersection_mask=_bit_mask(list(range(n_d, n_d + n_i)), n_d + n_i),
                   route_mask=_bit_mask([i for i, lane in enumerate(m.lanes) if lane.id in route], len(m.lanes)))


@dataclass
class _Evaluated:
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    progress: np.ndarray


class MetricCache:
    """Per-scene precomputation for scoring; build once, score many candidate sets."""

    def __init__(self, scene: Scene, scorer: ScorerConfig | None = None, tracker: TrackerConfig | None = None,
                 presimulate: np.ndarray | None = None):
        """``presimulate``: plans [K, 8, 3] to simulate in the same batch as PDM-Closed's proposals
        (when the scene has no reference); a later ``score`` of exactly these plans reuses them."""
        self.scene = scene
        self.cfg = scorer or ScorerConfig()
        self.tracker = tracker or TrackerConfig()
        self.vehicle = scene.vehicle
        self.initial_state = scene.ego.state_at_t0()  # [7]
        self.origin = self.initial_state[:3]
        self.layers = MapLayers.from_scene(scene, (float(self.origin[0]), float(self.origin[1])))
        self.observation: Observation = build_observation(scene)
        self.centerline = scene.route.centerline
        from scipy.spatial import cKDTree

        self._centerline_tree = cKDTree(self.centerline)
        reference = scene.reference
        self._presimulated: dict[bytes, np.ndarray] = {}
        if reference is None:
            from r2se.sim.pdm_closed import pdm_closed_reference

            if presimulate is not None:
                pre = check_plans(presimulate)
                if np.all(np.isfinite(pre)):
                    reference, ref_states, extra = pdm_closed_reference(
                        self, extra_poses=interpolate_plans(self.origin, pre))
                    self._presimulated[pre.tobytes()] = extra
                else:
                    reference, ref_states = pdm_closed_reference(self, return_states=True)
            else:
                reference, ref_states = pdm_closed_reference(self, return_states=True)
        else:
            ref_states = rollout(self.initial_state, sample_reference(reference), self.vehicle.wheel_base,
                                 self.tracker)
        self.reference: ReferenceTrajectory = reference
        self.reference_states = ref_states
        self._preevaluated: dict[bytes, _Evaluated] = {}
        if self._presimulated:  # evaluate the reference and the presimulated plans in one pass
            key, extra = next(iter(self._presimulated.items()))
            both = self._evaluate(np.concatenate([ref_states, extra]))
            ref = _Evaluated(*(getattr(both, f)[:1] for f in _Evaluated.__dataclass_fields__))
            self._preevaluated[key] = _Evaluated(*(getattr(both, f)[1:] for f in _Evaluated.__dataclass_fields__))
        else:
            ref = self._evaluate(self.reference_states)
        self.reference_multiplier = float(ref.nc[0] * ref.dac[0])
        self.reference_raw_progress_m = float(ref.progress[0])
        self.reference_metrics = {"NC": float(ref.nc[0]), "DAC": float(ref.dac[0]),
                                  "raw_progress_m": self.reference_raw_progress_m}

    # ---------------------------------------------------------------- simulation
    def simulate(self, poses: np.ndarray) -> np.ndarray:
        """Ego-frame plans [M, 8, 3] -> simulated states [M, 41, 9] (global, rear axle)."""
        return self.rollout_global(interpolate_plans(self.origin, poses))

    def rollout_global(self, global_poses: np.ndarray) -> np.ndarray:
        """Global rear-axle reference poses [M, 41, 3] at 10 Hz -> simulated states [M, 41, 9]."""
        return rollout(self.initial_state, global_poses, self.vehicle.wheel_base, self.tracker)

    def _geometry(self, states: np.ndarray):
        v = self.vehicle
        h = states[..., 2]
        c, s = np.cos(h), np.sin(h)
        center = np.stack([states[..., 0] + v.rear_axle_to_center * c, states[..., 1] + v.rear_axle_to_center * s],
                          axis=-1)
        corners = box_corners(center[..., 0], center[..., 1], h, v.half_length, v.half_width)
        return center, corners

    def _evaluate(self, states: np.ndarray, observation: Observation | None = None) -> _Evaluated:
        v, cfg, dt = self.vehicle, self.cfg, SIM_DT_S
        obs = self.observation if observation is None else observation
        center, corners = self._geometry(states)
        flags = S.ego_area_flags(corners, center, states[..., :2], self.layers)
        speed = np.hypot(states[..., 3], states[..., 4])
        hits = None
        if cfg.ttc_offsets_steps[0] == 0:  # one search serves TTC and (its offset-0 part) NC
            hits = find_hits(center[..., 0], center[..., 1], states[..., 2], speed, v.half_length, v.half_width, obs,
                             cfg.ttc_offsets_steps, dt)
        nc, _ = S.no_at_fault_collision(states, center, v.half_length, v.half_width, obs, flags, dt, hits)
        ttc, _ = S.time_to_collision(states, center, v.half_length, v.half_width, obs, flags, dt, cfg, hits)
        return _Evaluated(
            nc=nc,
            dac=S.drivable_area_compliance(flags["non_drivable"]),
            ddc=S.driving_direction_compliance(center, flags["oncoming"], dt, cfg),
            ttc=ttc,
            c=S.comfort(states, dt),
            progress=S.raw_progress(center, self.centerline, self._centerline_tree),
        )

    # ---------------------------------------------------------------- scoring
    def score(self, poses: np.ndarray | Sequence, chunk: int = SCORE_CHUNK) -> ScoreTable:
        """PDMS and sub-scores of candidate plans [M, 8, 3] (ego rear-axle frame at t0).

        Candidates are simulated and evaluated ``chunk`` at a time, so memory stays bounded for
        any M (each candidate's sub-scores are independent of the others'; only the EP
        normalisation looks across candidates, and it runs on the [M] columns at the end)."""
        poses = check_plans(poses)
        m = len(poses)
        reason = [""] * m
        ok = finite_mask(poses)
        for i in np.flatnonzero(~ok):
            reason[i] = "non_finite_pose"
        with np.errstate(invalid="ignore"):
            wild = ok & ~plausible_mask(poses)
        for i in np.flatnonzero(wild):
            reason[i] = "implausible_pose"
        ok &= ~wild
        cols = {k: np.zeros(m) for k in ("NC", "DAC", "DDC", "TTC", "C", "raw")}
        idx_all = np.flatnonzero(ok)
        key = poses[idx_all].tobytes() if self._presimulated and len(idx_all) <= PRESIMULATED_MAX else None
        pre = key is not None and key in self._presimulated  # the score cache's vocabulary: simulated already
        blocks = [idx_all] if pre else [idx_all[s:s + chunk] for s in range(0, len(idx_all), chunk)]
        for idx in blocks:
            if not len(idx):
                continue
            with np.errstate(over="ignore", invalid="ignore"):
                states = self._presimulated[key] if pre else self.simulate(poses[idx])
            good = np.isfinite(states).all(axis=(1, 2))
            for i in idx[~good]:
                reason[i] = "simulation_diverged"
            ev = self._preevaluated.get(key) if pre and good.all() else None
            idx = idx[good]
            if len(idx):
                if ev is None:
                    ev = self._evaluate(states if good.all() else states[good])
                cols["NC"][idx], cols["DAC"][idx], cols["DDC"][idx] = ev.nc, ev.dac, ev.ddc
                cols["TTC"][idx], cols["C"][idx], cols["raw"][idx] = ev.ttc, ev.c, ev.progress
        mult = cols["NC"] * cols["DAC"]
        thr = self.cfg.progress_distance_threshold_m
        if self.cfg.ep_normalization == "reference":
            ep = ep_against_reference(cols["raw"], mult, self.reference_raw_progress_m, self.reference_multiplier, thr)
        else:
            ep = normalized_progress(np.concatenate([[self.reference_raw_progress_m], cols["raw"]]),
                                     np.concatenate([[self.reference_multiplier], mult]), thr)[1:]
        valid = np.array([r == "" for r in reason], dtype=bool)
        ep = np.where(valid, ep, 0.0)
        cfg = self.cfg
        pdms = aggregate(cols["NC"], cols["DAC"], cols["TTC"], ep, cols["C"], cols["DDC"],
                         (cfg.progress_weight, cfg.ttc_weight, cfg.comfort_weight, cfg.driving_direction_weight))
        return ScoreTable(NC=cols["NC"], DAC=cols["DAC"], DDC=cols["DDC"], TTC=cols["TTC"], EP=ep, C=cols["C"],
                          PDMS=pdms, raw_progress_m=cols["raw"], reason=reason,
                          reference_raw_progress_m=self.reference_raw_progress_m)


def score_plans(scene: Scene, poses: np.ndarray | Sequence, scorer: ScorerConfig | None = None) -> ScoreTable:
    """Score M candidate plans [M, 8, 3] of one scene."""
    return MetricCache(scene, scorer).score(poses)


def score_scenes(scenes: Iterable[Scene], poses: Iterable[np.ndarray],
                 scorer: ScorerConfig | None = None) -> list[ScoreTable]:
    """Score a batch of scenes, each with its own candidates [M_i, 8, 3]."""
    return [score_plans(s, p, scorer) for s, p in zip(scenes, poses)]
