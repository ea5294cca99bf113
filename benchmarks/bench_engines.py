"""Throughput of the data-parallel stages with 1 and 2 workers on each engine (local pool, Ray).

    .venv/bin/python benchmarks/bench_engines.py [--data data/default] [--engines local ray] [--json out.json]

Stages timed, each from scratch into a temporary folder: the benchmark build of the smoke preset
(highway-env simulation, windows, PDM-Closed reference); on the val split of ``--data``: the
features (sensor rasters and targets), the score cache against its vocabulary (M = 256; the PDM
scorer on every scene x candidate) and the evaluation of two baselines (constant velocity and the
expert, every scene simulated and scored). Ray starts a
local instance with one CPU per worker for each configuration; its start-up (about 3 s) is timed
separately and is not in the stage figures. Speed-up = (1-worker wall) / (2-worker wall).
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from r2se import parallel, pipeline
from r2se.bench.build import build
from r2se.bench.score_cache import build_score_cache
from r2se.data.sensors import SensorConfig
from r2se.eval.benchmark import evaluate_baselines
from r2se.planner.features import build_feature_set


def timed(engine: str, workers: int, data: Path) -> dict:
    start_s = 0.0
    if engine == "ray":
        import ray

        t0 = time.perf_counter()
        parallel.ray_init(None, workers)
        start_s = time.perf_counter() - t0
    parallel.configure(engine)
    voc = pipeline.vocabulary(data, 256, 0)
    out = {"engine": engine, "workers": workers, "ray_start_s": round(start_s, 2)}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            man = build("smoke", Path(tmp) / "smoke", seed=0, workers=workers, progress=False)
            out["build_s"] = round(time.perf_counter() - t0, 2)
            out["build_scenes_per_s"] = round(man["built_now"]["scenes"] / out["build_s"], 1)
            t0 = time.perf_counter()
            fs = build_feature_set(pipeline.shards(data, "val"), Path(tmp) / "features.npz", SensorConfig(), seed=0,
                                   workers=workers, progress=False)
            out["features_s"] = round(time.perf_counter() - t0, 2)
            out["features_scenes_per_s"] = round(len(fs) / out["features_s"], 1)
            t0 = time.perf_counter()
            res = build_score_cache(data, voc.poses, Path(tmp) / "cache", split="val", workers=workers, progress=False)
            out["score_cache_s"] = round(time.perf_counter() - t0, 2)
            out["score_cache_traj_per_s"] = round(res["scenes_now"] * 256 / out["score_cache_s"])
            t0 = time.perf_counter()
            rows = evaluate_baselines(data, ["constant_velocity", "expert"], "val", workers=workers)
            out["evaluate_s"] = round(time.perf_counter() - t0, 2)
            out["evaluate_plans_per_s"] = round(len(rows) / out["evaluate_s"], 1)
    finally:
        parallel.configure("local")
        if engine == "ray":
            ray.shutdown()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--engines", nargs="+", default=["local", "ray"], choices=parallel.ENGINES)
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    for engine in args.engines:
        for workers in (1, 2):
            rows.append(timed(engine, workers, Path(args.data)))
            print(json.dumps(rows[-1]), flush=True)
    for engine in args.engines:
        one, two = (next(r for r in rows if r["engine"] == engine and r["workers"] == w) for w in (1, 2))
        print(f"{engine}: speed-up 1 -> 2 workers: " + ", ".join(
            f"{st} {one[st + '_s'] / two[st + '_s']:.2f}x" for st in ("build", "features", "score_cache", "evaluate")))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
