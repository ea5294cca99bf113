"""Per-core and per-worker throughput of the stages that bench_engines.py does not time: pretraining,
mining, refinement (torch threads 1 and 2) and the closed loop (1 and 2 worker processes).

    .venv/bin/python benchmarks/bench_stages.py [--run runs/default-s0] [--json out.json]

On a finished run of the default preset (its generalist, RL set and score caches):

* pretrain: full pretraining steps (forward, L_pretrain with matching and sub-score BCE, backward,
  AdamW) at the run's config on train batches; samples/s, median of timed steps after warm-up;
* mine: the mining forward (log-probabilities and per-scene perception error) over the val split;
  scenes/s;
* refine: one epoch of the run's ID4 refinement (K members, dense objective) on the first 256 scenes
  of its RL set, into a temporary folder; RL scenes/s;
* closed loop: the smoke closed-loop preset (5 routes of 8 s) with constant velocity and the expert,
  every route driven again (no journal); routes/s with 1 and 2 workers.

Speed-up = (1-thread or 1-worker wall) / (2-thread or 2-worker wall).
"""

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from r2se.config import from_dict


def pretrain_rate(r, threads, steps=8):
    from bench_planner import train_rate  # the planner benchmark's training step (this folder is on sys.path)

    torch.set_num_threads(threads)
    return train_rate(r.cfg.data_dir, r.cfg.pretrain, steps)["samples_per_s"]


def mine_rate(r, threads):
    from r2se.planner.imitation import load_planner, observation, perception_error

    torch.set_num_threads(threads)
    fs = r.features("val")
    planner, _ = load_planner(r.generalist_path)
    t0 = time.perf_counter()
    with torch.no_grad():
        for s in range(0, len(fs), 256):
            idx = np.arange(s, min(s + 256, len(fs)))
            planner(observation(fs, idx)).log_probs
            perception_error(planner, fs, idx)
    return len(fs) / (time.perf_counter() - t0)


def refine_rate(r, threads, n=256):
    from r2se.refine.trainer import refine

    man = r.manifest()
    rl = np.asarray(man["rl_index"])[:n]
    cfg = dataclasses.replace(r.cfg.refine, epochs=1, threads=threads)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        refine(cfg, r.generalist_path, r.features("train"), rl, r.train_scores(), Path(tmp), progress=False,
               tensorboard=False, hard_index=np.asarray(man["hard_index"]))
        return len(rl) / (time.perf_counter() - t0)


def closedloop_rate(workers):
    from r2se.closedloop.evaluate import PRESETS, evaluate_closed_loop
    from r2se.eval.baselines import constant_velocity

    p = PRESETS["smoke"]
    planners = {"constant_velocity": constant_velocity, "expert": None}  # as `r2se closedloop` passes them
    t0 = time.perf_counter()
    rows = evaluate_closed_loop(planners, p["per_ability"], 0, workers, progress=False, duration_s=p["duration_s"])
    return len(rows) / (time.perf_counter() - t0)


def main():
    from r2se.run import Run, RunConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="runs/default-s0")
    ap.add_argument("--json")
    args = ap.parse_args()
    cfg = from_dict(RunConfig, json.loads((Path(args.run) / "report" / "config.json").read_text()))
    r = Run(cfg, args.run, progress=False)
    res = {}
    for name, fn, unit in (("pretrain", pretrain_rate, "samples/s"), ("mine", mine_rate, "scenes/s"),
                           ("refine", refine_rate, "RL scenes/s")):
        a, b = fn(r, 1), fn(r, 2)
        res[name] = {"unit": unit, "threads_1": round(a, 1), "threads_2": round(b, 1), "speedup": round(b / a, 2)}
        print(name, json.dumps(res[name]), flush=True)
    torch.set_num_threads(1)
    a, b = closedloop_rate(1), closedloop_rate(2)
    res["closedloop"] = {"unit": "routes/s", "workers_1": round(a, 3), "workers_2": round(b, 3), "speedup": round(b / a, 2)}
    print("closedloop", json.dumps(res["closedloop"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
