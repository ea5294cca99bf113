"""The diffusion generalist against the vocabulary generalist: inference latency at the same number of
candidates, and (with checkpoints) PDMS on a split.

    .venv/bin/python benchmarks/bench_diffusion.py [--data data/default] [--candidates 20 256] [--threads 2]
        [--diffusion runs/pretrain/diffusion-s0/model.safetensors ...] [--generalist PATH ...] [--split val]
        [--json out.json]

Latency: one scene per forward (batch 1) and a batch of 64, eval mode, no grad, default model sizes
(untrained weights: the cost does not depend on them). The vocabulary generalist has M = N entries
(k-means of the benchmark's M = 256 vocabulary, the diffusion planner's anchors at N = 20); the
diffusion planner has N anchors and runs its DDIM steps. Median of repeated calls after warm-up.
With checkpoints: PDMS (x100) of each checkpoint's chosen plan on every scene of ``--split``; the
vocabulary generalist is scored with its trained selection and with the imitation head alone.
"""

import argparse
import dataclasses
import json
import statistics
import time

import numpy as np
import torch

from r2se import pipeline
from r2se.config import DiffusionConfig, ModelConfig
from r2se.planner.diffusion import anchors_from_vocabulary
from r2se.planner.imitation import build_planner, load_planner, observation, plan_all


def latency_ms(planner, fs, batch, repeats):
    idx = np.arange(batch)
    obs = observation(fs, idx)
    planner.eval()
    with torch.no_grad():
        for _ in range(3):
            planner(obs)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner(obs)
            times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def pdms_of(planner, fs, data, split):
    """Sub-scores and PDMS (x100) of the planner's chosen plans, scored as `r2se evaluate` scores them."""
    from r2se.eval.benchmark import evaluate_baselines, summarize

    plans = dict(zip((str(t) for t in fs.tokens), plan_all(planner, fs)))
    s = summarize(evaluate_baselines(data, [], split, learned={"p": plans}))["p"]["all"]
    return {k: round(100 * s[k], 2) for k in ("NC", "DAC", "TTC", "C", "EP", "PDMS")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--candidates", type=int, nargs="+", default=[20, 256])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--diffusion", nargs="*", default=[], help="diffusion checkpoints to score")
    ap.add_argument("--generalist", nargs="*", default=[], help="vocabulary-generalist checkpoints to score")
    ap.add_argument("--split", default="val")
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    voc = pipeline.vocabulary(args.data, 256, 0).poses
    fs = pipeline.features(args.data, "val", 0, progress=False)
    rows = []
    for n in args.candidates:
        sub = voc if n == len(voc) else anchors_from_vocabulary(voc, n)
        gen = build_planner("generalist", sub, ModelConfig(), 0)
        dif = build_planner("diffusion", voc, dataclasses.replace(ModelConfig(), diffusion=DiffusionConfig(n_anchors=n)), 0)
        assert dif.m == n and gen.m == n
        r = {"candidates": n}
        for b in (1, 64):
            g_ms, d_ms = latency_ms(gen, fs, b, args.repeats), latency_ms(dif, fs, b, args.repeats)
            r.update({f"generalist_ms_b{b}": round(g_ms, 2), f"diffusion_ms_b{b}": round(d_ms, 2),
                      f"ratio_b{b}": round(d_ms / g_ms, 2)})
        rows.append(r)
        print(json.dumps(r), flush=True)
    scored = []
    if args.diffusion or args.generalist:
        fs_s = pipeline.features(args.data, args.split, 0, progress=False)
        for path in args.diffusion:
            p, _ = load_planner(path)
            scored.append({"planner": "diffusion", "checkpoint": path, **pdms_of(p, fs_s, args.data, args.split)})
            print(json.dumps(scored[-1]), flush=True)
        for path in args.generalist:
            p, _ = load_planner(path)
            for sel in ("hydra", "imi"):
                p.cfg = dataclasses.replace(p.cfg, selection=sel)
                scored.append({"planner": f"generalist ({sel} selection)", "checkpoint": path,
                               **pdms_of(p, fs_s, args.data, args.split)})
                print(json.dumps(scored[-1]), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"latency": rows, "pdms": scored, "split": args.split}, f, indent=2)


if __name__ == "__main__":
    main()
