"""Generalist throughput on this machine: training samples/s and inference latency per scene.

    .venv/bin/python benchmarks/bench_planner.py [--data data/default] [--m 256 1024 8192] [--threads 2] [--json out.json]

Training: full pretraining steps (forward, L_pretrain with Hungarian matching and sub-score BCE,
backward, AdamW) at the default config on real feature batches of the train split (M = 256).
Inference: one scene per forward (batch 1, eval mode, no grad) with vocabularies of M entries
(k-means++ on the train split); median of repeated calls after warm-up.

``--profile N`` also runs N more training steps under torch.profiler and prints the operators that
take most of a step's CPU time (where a faster step would have to come from).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from r2se import pipeline
from r2se.config import PretrainConfig
from r2se.planner.imitation import build_planner, lr_at, observation, pretrain_loss


def train_rate(data, cfg, steps, profile_steps=0):
    voc = pipeline.vocabulary(data, cfg.vocab_size, 0)
    fs = pipeline.features(data, "train", 0, progress=False)
    scores = pipeline.score_cache(data, voc, "train", fs.tokens, progress=False)
    planner = build_planner("generalist", voc.poses, cfg.model, 0)
    opt = torch.optim.AdamW(planner.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(0)
    times = []

    def step(s):
        idx = np.sort(rng.choice(len(fs), cfg.batch_size, replace=False))
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = lr_at(s, steps, cfg)
        loss, _ = pretrain_loss(planner, fs, idx, cfg, scores)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t0

    for s in range(steps + 2):
        times.append(step(s))
    dt = float(np.median(times[2:]))
    res = {"batch_size": cfg.batch_size, "m": cfg.vocab_size, "step_s": round(dt, 4),
           "samples_per_s": round(cfg.batch_size / dt, 1)}
    if profile_steps > 0:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for s in range(profile_steps):
                step(s)
        ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        total = sum(e.self_cpu_time_total for e in ops)
        res["profile_top_ops"] = [{"op": e.key, "share": round(e.self_cpu_time_total / total, 3), "calls": e.count}
                                  for e in ops[:12]]
    return res


def latency(data, cfg, m, reps):
    voc = pipeline.vocabulary(data, m, 0)
    fs = pipeline.features(data, "val", 0, progress=False)
    planner = build_planner("generalist", voc.poses, cfg.model, 0).eval()
    times = []
    with torch.no_grad():
        for i in range(reps + 3):
            obs = observation(fs, np.array([i % len(fs)]))
            t0 = time.perf_counter()
            planner.mode(obs)
            times.append(time.perf_counter() - t0)
    return {"m": m, "latency_ms_median": round(1000 * float(np.median(times[3:])), 2),
            "latency_ms_p90": round(1000 * float(np.percentile(times[3:], 90)), 2)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--m", type=int, nargs="+", default=[256, 1024, 8192])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="profile N more training steps and list the operators that take the most CPU time")
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = PretrainConfig(threads=args.threads)
    res = {"threads": args.threads, "train": train_rate(args.data, cfg, args.steps, args.profile)}
    print(json.dumps(res["train"]))
    res["inference"] = []
    for m in args.m:
        r = latency(args.data, cfg, m, args.reps)
        res["inference"].append(r)
        print(json.dumps(r))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
