"""What a NAVSIM-scale score cache costs: trajectories scored per second on one core at M = 8192.

    .venv/bin/python benchmarks/bench_navtrain_cost.py [--data data/default] [--split val] [--scenes 12] [--m 8192]
                                             [--json out.json]

For each of --scenes scenes (spread over the split's families) and the NAVSIM-format fixture scene
(converted from tests/fixtures/navsim by r2se navsim convert's reader), one process, one thread:

* the scene's metric cache (r2se.sim.scorer.MetricCache: observation, map layers, PDM-Closed), timed;
* M candidate plans scored (simulation included): the default 256-entry vocabulary repeated
  M / 256 times with seeded jitter (0.3 m, 0.02 rad per pose), so every plan is simulated.

After an untimed warm-up (numba compilation), it prints per-scene seconds and the throughput, and the cost of navtrain's cache: 103,288 scenes
(navsim's navtrain split) x M plans, in core-hours = scenes x (cache_s + M / traj_per_s) / 3600.
"""

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

NAVTRAIN_SCENES = 103_288  # navsim docs/splits.md: navtrain


def candidates(vocab: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    reps = int(np.ceil(m / len(vocab)))
    plans = np.tile(vocab, (reps, 1, 1))[:m].copy()
    plans[len(vocab):, :, :2] += rng.normal(0.0, 0.3, plans[len(vocab):, :, :2].shape)
    plans[len(vocab):, :, 2] += rng.normal(0.0, 0.02, plans[len(vocab):, :, 2].shape)
    return plans


def time_scene(scene, plans: np.ndarray) -> dict:
    from r2se.sim.scorer import MetricCache

    t0 = time.perf_counter()
    cache = MetricCache(scene)
    t1 = time.perf_counter()
    table = cache.score(plans)
    t2 = time.perf_counter()
    return {"token": scene.token, "cache_s": round(t1 - t0, 3), "score_s": round(t2 - t1, 3),
            "traj_per_s": round(len(plans) / (t2 - t1), 1), "mean_pdms": round(float(table.PDMS.mean()), 4)}


def main() -> None:
    import torch

    from r2se import pipeline
    from r2se.bench.build import iter_scenes
    from r2se.navsim.logs import iter_log_scenes
    from r2se.planner.checkpoint import compute_platform

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--split", default="val")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--m", type=int, default=8192)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    vocab = pipeline.vocabulary(args.data, 256, 0).poses
    plans = candidates(vocab, args.m)
    by_family: dict[str, list] = {}
    for sc in iter_scenes(args.data, args.split):
        by_family.setdefault(str((sc.meta or {}).get("family", "")), []).append(sc)
    fams = sorted(by_family)
    picked = [by_family[f][(i // len(fams)) * 7 % len(by_family[f])] for i, f in
              zip(range(args.scenes), [fams[i % len(fams)] for i in range(args.scenes)])]
    fix = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "navsim"
    picked.append(next(iter_log_scenes(fix / "navsim_logs" / "mini", fix / "maps")))
    time_scene(picked[0], plans[:64])  # warm-up: numba compilation and first-call costs are not timed
    rows = []
    for sc in picked:
        r = time_scene(sc, plans)
        rows.append(r)
        print(json.dumps(r))
    cache_s = float(np.mean([r["cache_s"] for r in rows]))
    score_s = float(np.mean([r["score_s"] for r in rows]))
    tps = args.m / score_s
    core_h = NAVTRAIN_SCENES * (cache_s + score_s) / 3600
    out = {"m": args.m, "scenes": len(rows), "platform": compute_platform(), "mean_cache_s": round(cache_s, 3),
           "mean_score_s": round(score_s, 3), "traj_per_s_per_core": round(tps, 1),
           "navtrain_scenes": NAVTRAIN_SCENES, "navtrain_core_hours": round(core_h, 1),
           "navtrain_hours_on_16_cores": round(core_h / 16, 1)}
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": out, "scenes": rows}, indent=2))


if __name__ == "__main__":
    main()
