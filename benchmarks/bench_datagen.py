"""Benchmark generation speed: build a preset from scratch with N workers and report scenes/s.

    .venv/bin/python benchmarks/bench_datagen.py [--preset default] [--workers 2] [--repeats 3] [--json out.json]

Each repeat builds into a fresh temporary folder; the figure of record is the median over the
repeats (a shared 2-core VM varies by 10-20 % from one build to the next), with min and max.

Everything a scene needs is included: highway-env simulation, windowing, map extraction,
the PDM-Closed reference (metric cache), the expert's scores and the shard writes.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from r2se.bench.build import build
from r2se.bench.stats import benchmark_stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="builds from scratch; the median is reported")
    ap.add_argument("--json")
    args = ap.parse_args()
    walls = []
    for _ in range(max(1, args.repeats)):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            man = build(args.preset, Path(tmp) / args.preset, seed=args.seed, workers=args.workers, progress=False)
            walls.append(time.perf_counter() - t0)
            st = benchmark_stats(Path(tmp) / args.preset)
        print(f"build {len(walls)}: {walls[-1]:.1f} s", flush=True)
    n = sum(man["scenes"].values())
    wall = float(np.median(walls))
    res = {"preset": args.preset, "workers": args.workers, "scenes": n, "repeats": len(walls),
           "wall_s": round(wall, 1), "wall_s_each": [round(w, 1) for w in walls],
           "scenes_per_s": round(n / wall, 1), "scenes_per_s_min": round(n / max(walls), 1),
           "scenes_per_s_max": round(n / min(walls), 1), "expert_pdms_test": st["expert_pdms"].get("test"),
           "expert_pdms_test_per_family": st["expert_pdms_per_family"].get("test"),
           "hard_share": st["hard_share"]}
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
