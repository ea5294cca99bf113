"""Closed-loop simulation steps per second with the planner in the loop (2 cores).

    .venv/bin/python benchmarks/bench_closedloop.py [--checkpoint runs/default-s0/pretrain/generalist/model.safetensors] [--routes 5]

Highway routes (seeds 0..routes-1) of 20 s: highway-env traffic at 10 Hz, replanning at 2 Hz
(live scene -> sensor model -> planner), pure-pursuit tracking. Reports simulated steps per wall
second for constant velocity and, with --checkpoint, for a learned planner.
"""

import argparse
import json
import time

from r2se.closedloop.runner import ClosedLoopConfig, contract_planner, run_closed_loop
from r2se.eval.baselines import constant_velocity


def rate(planner, routes, family):
    steps, t0 = 0, time.perf_counter()
    for seed in range(routes):
        steps += run_closed_loop(family, seed, planner, ClosedLoopConfig(duration_s=20.0)).frames
    return {"steps": steps, "steps_per_s": round(steps / (time.perf_counter() - t0), 1)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint")
    ap.add_argument("--routes", type=int, default=5)
    ap.add_argument("--family", default="highway")
    args = ap.parse_args()
    print(json.dumps({"planner": "constant_velocity", **rate(constant_velocity, args.routes, args.family)}))
    if args.checkpoint:
        import torch

        from r2se.planner.imitation import load_planner

        torch.set_num_threads(2)
        planner, _ = load_planner(args.checkpoint)
        print(json.dumps({"planner": "generalist", **rate(contract_planner(planner), args.routes, args.family)}))


if __name__ == "__main__":
    main()
