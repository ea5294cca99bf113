"""Latency of the batched generalist + K-member forward against the generalist alone and a loop.

    .venv/bin/python benchmarks/bench_ensemble.py [--data data/default] [--m 256 1024 8192] [--k 6] [--targets ...] [--json out.json]

One scene per call (batch 1, eval mode, no grad), median over --reps calls after warm-up:
* generalist: ``Generalist.forward`` (the policy over M candidates);
* batched: ``AdapterEnsemble.members`` (generalist + K members, one encoder pass, the head from the
  first adapted module on a member-stacked batch);
* loop: K + 1 separate forwards of merged member copies (what a naive ensemble costs).
Weights are random (latency does not depend on them); the adapters' B is randomised too.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from r2se import pipeline
from r2se.adapters.ensemble import AdapterEnsemble, merged_member
from r2se.adapters.lora import lora_layers
from r2se.config import AdapterConfig, ModelConfig
from r2se.planner.imitation import build_planner, observation


def median_ms(fn, obs_list, reps):
    times = []
    with torch.no_grad():
        for i in range(reps + 3):
            t0 = time.perf_counter()
            fn(obs_list[i % len(obs_list)])
            times.append(time.perf_counter() - t0)
    return round(1000 * float(np.median(times[3:])), 2)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--m", type=int, nargs="+", default=[256, 1024, 8192])
    ap.add_argument("--k", type=int, default=6)
    ap.add_argument("--targets", nargs="+", default=list(AdapterConfig().targets))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fs = pipeline.features(args.data, "val", 0, progress=False)
    obs = [observation(fs, np.array([i])) for i in range(16)]
    res = []
    for m in args.m:
        voc = pipeline.vocabulary(args.data, m, 0)
        gen = build_planner("generalist", voc.poses, ModelConfig(), 0).eval()
        t_gen = median_ms(gen, obs, args.reps)
        ens = AdapterEnsemble(build_planner("generalist", voc.poses, ModelConfig(), 0),
                              AdapterConfig(k=args.k, targets=tuple(args.targets))).eval()
        with torch.no_grad():
            for layer in lora_layers(ens.generalist):
                layer.B.normal_(0, 0.1)
        t_batch = median_ms(ens.members, obs, args.reps)
        copies = [merged_member(ens, k) for k in range(args.k + 1)]
        t_loop = median_ms(lambda o: [c(o) for c in copies], obs, max(5, args.reps // 3))
        r = {"m": m, "k": args.k, "targets": args.targets, "generalist_ms": t_gen, "batched_ms": t_batch,
             "loop_ms": t_loop, "batched_over_generalist": round(t_batch / t_gen, 2),
             "loop_over_generalist": round(t_loop / t_gen, 2)}
        res.append(r)
        print(json.dumps(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
