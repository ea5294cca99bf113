"""Check the sound-benchmark invariants on every scene of a built benchmark (the suite checks
them on the smoke preset; this runs them on any preset, e.g. the default's 4,911 scenes).

    .venv/bin/python benchmarks/check_benchmark.py [data/default]

Per scene: the route's heading never turns by 90 deg or more between samples; the expert's
progress along the route over the scored 4 s is monotone (no step back of more than 0.5 m); the
expert stays within 3 m of the route; every ego box centre and every centre of an agent on a lane
lies on the drivable area (within 100 m of the ego at t0: the map is cut at 120 m). Prints the count of scenes that break each, by family; exit 1 if any.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import shapely

from r2se.bench.build import iter_scenes
from r2se.bench.scenes import progress_along


def check(scene) -> list[str]:
    bad = []
    line = scene.route.centerline
    d = np.diff(line, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    if np.abs(np.angle(np.exp(1j * np.diff(h)))).max(initial=0.0) >= np.pi / 2:
        bad.append("route_turns_back")
    e, v = scene.ego, scene.vehicle
    fut = (e.t > -1e-6) & (e.t < 4.0 + 1e-6)
    prog, off = progress_along(line, np.stack([e.x[fut], e.y[fut]], 1))
    if np.any(np.diff(prog) < -0.5):
        bad.append("progress_not_monotone")
    if off.max() >= 3.0:
        bad.append("expert_off_route_3m")
    area = shapely.union_all([shapely.Polygon(p) for p in scene.map.drivable_areas + scene.map.intersections])
    shapely.prepare(area)
    cx = e.x + v.rear_axle_to_center * np.cos(e.heading)
    cy = e.y + v.rear_axle_to_center * np.sin(e.heading)
    near_ego = np.hypot(cx - e.x[e.index_t0], cy - e.y[e.index_t0]) < 100.0  # the map is cut at 120 m
    if not shapely.contains_xy(area, cx[near_ego], cy[near_ego]).all():
        bad.append("ego_off_map")
    lanes = shapely.union_all([shapely.Polygon(l.polygon).buffer(0) for l in scene.map.lanes]).buffer(0.5)
    shapely.prepare(lanes)
    for a in scene.agents:
        if a.is_static_type:
            continue
        near = np.hypot(a.x - e.x[e.index_t0], a.y - e.y[e.index_t0]) < 100.0
        sel = near & shapely.contains_xy(lanes, a.x, a.y)
        if sel.any() and not shapely.contains_xy(area, a.x[sel], a.y[sel]).all():
            bad.append("agent_off_map")
            break
    return bad


def main(argv=None) -> int:
    data = (argv or sys.argv[1:] or ["data/default"])[0]
    n = Counter()
    broken = Counter()
    for scene in iter_scenes(data):
        fam = scene.meta["family"]
        n[fam] += 1
        for b in check(scene):
            broken[(fam, b)] += 1
    print(f"{sum(n.values())} scenes: {dict(n)}")
    if not broken:
        print("every invariant holds on every scene")
        return 0
    for (fam, b), k in sorted(broken.items()):
        print(f"{fam:14s} {b:24s} {k}")
    return 1


if __name__ == "__main__":
    sys.exit(main())
