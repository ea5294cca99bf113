"""A plain, loop-based PDM scorer: the oracle for the fast path.

One trajectory at a time, shapely polygons for every box, NAVSIM's loops and token sets written
out as in ``PDMScorer`` (``docs/pdms.md``). It shares only the simulation (checked separately
against a port of NAVSIM's tracker) and the comfort filters with :mod:`r2se.sim.subscores`.
Slow (tens of ms per trajectory); used by ``benchmarks/bench_scorer.py`` and the tests to show
that the vectorised scorer gives the same scores.
"""

from __future__ import annotations

import numpy as np
import shapely

from r2se.data.geometry import box_corners
from r2se.sim.observation import STOPPED_SPEED_THRESHOLD
from r2se.sim.pdms import aggregate
from r2se.sim.scorer import MetricCache
from r2se.sim.subscores import comfort


def _angle(ego_xy, heading, obj_xy) -> float:
    v = np.array([obj_xy[0] - ego_xy[0], obj_xy[1] - ego_xy[1]])
    e = np.array([np.cos(heading), np.sin(heading)])
    with np.errstate(invalid="ignore", divide="ignore"):
        return float(np.arccos(np.clip(np.dot(e, v / np.linalg.norm(v)), -1.0, 1.0)))


def plain_scores(cache: MetricCache, poses: np.ndarray) -> list[dict[str, float]]:
    """NC, DAC, DDC, TTC, EP, C, PDMS for each plan [M, 8, 3], one at a time (EP vs reference)."""
    scene, veh, obs, cfg = cache.scene, cache.vehicle, cache.observation, cache.cfg
    drivable = [shapely.Polygon(p) for p in list(scene.map.drivable_areas) + list(scene.map.intersections)]
    inters = [shapely.Polygon(p) for p in scene.map.intersections]
    lanes = [shapely.Polygon(lane.polygon) for lane in scene.map.lanes]
    route = set(scene.route.lane_ids)
    route_lanes = [shapely.Polygon(lane.polygon) for lane in scene.map.lanes if lane.id in route]
    centerline = shapely.LineString(scene.route.centerline)
    n_frames = obs.present.shape[1]
    frames = []
    for f in range(n_frames):
        idx = [i for i in range(obs.n) if obs.present[i, f]]
        polys = [shapely.Polygon(box_corners(obs.x[i, f], obs.y[i, f], obs.heading[i, f], obs.half_length[i],
                                             obs.half_width[i])) for i in idx]
        frames.append((idx, polys, shapely.STRtree(polys) if polys else None))

    def contains(poly, xy) -> bool:
        return bool(shapely.contains_xy(poly, xy[0], xy[1]))

    out = []
    for plan in poses:
        st = cache.simulate(plan[None])[0]  # [T, 9]
        n_t = len(st)
        speed = np.hypot(st[:, 3], st[:, 4])
        center = st[:, :2] + veh.rear_axle_to_center * np.stack([np.cos(st[:, 2]), np.sin(st[:, 2])], axis=1)
        corners = box_corners(center[:, 0], center[:, 1], st[:, 2], veh.half_length, veh.half_width)
        ego_polys = [shapely.Polygon(c) for c in corners]
        multi, nondriv, oncoming, in_int = (np.zeros(n_t, bool) for _ in range(4))
        for t in range(n_t):
            cs = corners[t]
            nondriv[t] = not all(any(contains(p, c) for p in drivable) for c in cs)
            counts = [sum(contains(p, c) for c in cs) for p in lanes]
            multi[t] = sum(c > 0 for c in counts) > 1 and all(c != 4 for c in counts)
            oncoming[t] = not any(contains(p, center[t]) for p in route_lanes)
            in_int[t] = any(contains(p, st[t, :2]) for p in inters)
        # NC
        nc, ignored = 1.0, set()
        for t in range(n_t):
            idx, polys, tree = frames[t]
            if tree is None:
                continue
            for j in tree.query(ego_polys[t], predicate="intersects"):
                i = idx[j]
                if i in ignored:
                    continue
                obj_c = (obs.x[i, t], obs.y[i, t])
                if speed[t] <= STOPPED_SPEED_THRESHOLD:
                    fault = False
                elif obs.stopped[i]:
                    fault = True
                elif _angle(st[t, :2], st[t, 2], obj_c) > np.deg2rad(150):
                    fault = False
                elif shapely.LineString([corners[t, 0], corners[t, 3]]).intersects(polys[j]):
                    fault = True
                else:
                    fault = bool(multi[t] or nondriv[t])
                if fault:
                    nc = min(nc, 0.0 if obs.is_agent[i] else 0.5)
                else:
                    ignored.add(i)
        # TTC
        ttc, ignored = 1.0, set()
        for t in range(n_t):
            for k in cfg.ttc_offsets_steps:
                f = t + k
                if f >= n_frames:
                    continue
                idx, polys, tree = frames[f]
                if tree is None:
                    continue
                shift = speed[t] * k * 0.1 * np.array([np.cos(st[t, 2]), np.sin(st[t, 2])])
                proj = shapely.Polygon(corners[t] + shift)
                for j in tree.query(proj, predicate="intersects"):
                    i = idx[j]
                    if i in ignored or speed[t] < cfg.ttc_stopped_speed:
                        continue
                    ang = _angle(st[t, :2], st[t, 2], (obs.x[i, f], obs.y[i, f]))
                    if ang < np.deg2rad(30) or ((multi[t] or nondriv[t] or in_int[t]) and not ang > np.deg2rad(150)):
                        ttc = 0.0
                    else:
                        ignored.add(i)
        dac = 0.0 if nondriv.any() else 1.0
        step = np.r_[0.0, np.linalg.norm(np.diff(center, axis=0), axis=1)] * oncoming
        worst = max(step[max(0, t - 10): t + 1].sum() for t in range(n_t))
        ddc = 1.0 if worst < 2.0 else (0.5 if worst < 6.0 else 0.0)
        prog = max(0.0, centerline.project(shapely.Point(center[-1])) - centerline.project(shapely.Point(center[0])))
        c = float(comfort(st[None], 0.1)[0])
        r = [cache.reference_multiplier * cache.reference_raw_progress_m, nc * dac * prog]
        if max(r) > cfg.progress_distance_threshold_m:
            ep = r[1] / max(r)
        else:
            ep = 0.0 if nc * dac == 0 else 1.0
        pdms = float(aggregate(np.array([nc]), np.array([dac]), np.array([ttc]), np.array([ep]), np.array([c]))[0])
        out.append({"NC": nc, "DAC": dac, "DDC": ddc, "TTC": ttc, "EP": ep, "C": c, "PDMS": pdms})
    return out
