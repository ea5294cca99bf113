"""Benchmark generation speed: build a preset from scratch with N workers and report scenes/s.

    .venv/bin/python benchmarks/bench_datagen.py [--preset default] [--workers 2] [--json out.json]

Everything a scene needs is included: highway-env simulation, windowing, map extraction,
the PDM-Closed reference (metric cache), the expert's scores and the shard writes.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from r2se.bench.build import build
from r2se.bench.stats import benchmark_stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        man = build(args.preset, Path(tmp) / args.preset, seed=args.seed, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        st = benchmark_stats(Path(tmp) / args.preset)
    n = sum(man["scenes"].values())
    res = {"preset": args.preset, "workers": args.workers, "scenes": n, "wall_s": round(wall, 1),
           "scenes_per_s": round(n / wall, 1), "expert_pdms_test": st["expert_pdms"].get("test"),
           "expert_pdms_test_per_family": st["expert_pdms_per_family"].get("test"),
           "hard_share": st["hard_share"]}
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
