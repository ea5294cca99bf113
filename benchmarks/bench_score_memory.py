"""Scoring in bounded memory: peak resident memory while scoring N candidates on one scene.

The scorer simulates and evaluates candidates in chunks (``r2se.sim.scorer.SCORE_CHUNK``), so memory
grows only with the [N, 8, 3] input and the [N] score columns, not with the simulated states
(41 steps x 11 numbers per candidate). Each N runs in a fresh process (peak RSS is per process).

    .venv/bin/python benchmarks/bench_score_memory.py [--n 1000000] [--json out.json]
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402


def _child(n: int) -> dict:
    import numpy as np

    from r2se.data.synthetic import plan_set, straight_road
    from r2se.sim.scorer import SCORE_CHUNK, MetricCache

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # [MB] after the imports
    scene = straight_road(seed=0, n_agents=20).with_reference(None)
    cache = MetricCache(scene)
    plans = plan_set(256)  # [256, 8, 3]
    rng = np.random.default_rng(0)
    poses = plans[rng.integers(0, len(plans), n)] + rng.normal(0, 0.2, (n, 8, 3))  # [N, 8, 3]
    t0 = time.perf_counter()
    table = cache.score(poses)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"n": n, "chunk": SCORE_CHUNK, "wall_s": round(wall, 1), "trajectories_per_s": round(n / wall),
            "peak_rss_mb": round(peak), "rss_after_imports_mb": round(base),
            "input_mb": round(poses.nbytes / 2 ** 20), "pdms_mean": round(float(table.PDMS.mean()), 4),
            "pdms_in_unit_interval": bool(((table.PDMS >= 0) & (table.PDMS <= 1)).all())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--json")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.child)))
        return
    rows = []
    for n in args.n:
        out = subprocess.run([sys.executable, __file__, "--child", str(n)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
