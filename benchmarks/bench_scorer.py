"""Scorer throughput: M = 8192 candidates on one scene with >= 20 agents and >= 20 map polygons.

Simulation (interpolation + LQR + bicycle) included, one core (BLAS / OpenMP threads = 1).
Also checks the fast path against the plain loop-based scorer (r2se.sim.plain) on a subsample.

    .venv/bin/python benchmarks/bench_scorer.py [--m 8192] [--repeats 3] [--check 256] [--json out.json]
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from r2se.data.synthetic import plan_set, straight_road  # noqa: E402
from r2se.sim.plain import plain_scores  # noqa: E402
from r2se.sim.scorer import MetricCache  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--m", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--check", type=int, default=256, help="candidates compared with the plain scorer")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args()

    scene = straight_road(seed=7, n_lanes=3, n_blocks=8, n_agents=24, extra_static=4)
    n_poly = len(scene.map.drivable_areas) + len(scene.map.intersections) + len(scene.map.lanes)
    t0 = time.perf_counter()
    cache = MetricCache(scene)  # scene has no reference: PDM-Closed runs here
    t_cache = time.perf_counter() - t0
    plans = plan_set(args.m, seed=1, v0=10.0)
    times = []
    for _ in range(args.repeats):  # the first call also builds the map-layer grids
        t0 = time.perf_counter()
        table = cache.score(plans)
        times.append(time.perf_counter() - t0)
    best = min(times)
    rate = args.m / best
    sub = np.random.default_rng(0).choice(args.m, size=min(args.check, args.m), replace=False)
    t0 = time.perf_counter()
    plain = plain_scores(cache, plans[sub])
    t_plain = (time.perf_counter() - t0) / len(sub)
    keys = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")
    diff = {k: float(np.max(np.abs(np.array([p[k] for p in plain]) - getattr(table, k)[sub]))) for k in keys}
    agree = all(v <= 1e-9 for v in diff.values())
    res = {
        "m": args.m, "agents": len(scene.agents), "map_polygons": n_poly,
        "metric_cache_s": round(t_cache, 3), "first_call_s": round(times[0], 4), "score_s": round(best, 4),
        "trajectories_per_s": round(rate), "trajectories_per_s_first_call": round(args.m / times[0]),
        "plain_ms_per_trajectory": round(1000 * t_plain, 2), "checked": int(len(sub)),
        "max_abs_diff_vs_plain": diff, "fast_equals_plain": agree,
        "mean_pdms": float(table.PDMS.mean()),
    }
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    if not agree:
        raise SystemExit("fast path disagrees with the plain scorer")


if __name__ == "__main__":
    main()
