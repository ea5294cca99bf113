"""For a user with a GPU: does r2se train and plan on it, as fast as expected, with the same contract?

    .venv/bin/python benchmarks/check_device.py [--data data/smoke] [--device cuda] [--amp] [--epochs 1] [--json out.json]

On the CPU and on ``--device`` (default: auto, the first GPU if there is one), from the same seed:

1. one pretraining run of ``--epochs`` epochs of the generalist (default model) on the train split:
   seconds per epoch and the first epoch's mean loss on each device;
2. the planner contract (``check_planner``) on a val batch, on the device;
3. the CPU-trained generalist moved to the device: its log-probabilities on val against the CPU's
   (max |difference|; float32 kernels differ, bfloat16 with ``--amp`` more so) and the share of
   scenes whose chosen plan is the same.

Exit code 0 when the contract passes and at least 99 % of the chosen plans agree (float32), 1 otherwise.
Build the data first (`r2se data build --preset smoke`).
"""

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from r2se import pipeline
from r2se.config import PretrainConfig
from r2se.planner.base import check_planner
from r2se.planner.checkpoint import read_checkpoint
from r2se.planner.device import autocast, resolve_device
from r2se.planner.imitation import observation, pretrain


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/smoke")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA")
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args()
    dev = resolve_device(args.device)
    base = PretrainConfig(epochs=args.epochs)
    voc = pipeline.vocabulary(args.data, base.vocab_size, 0)
    train = pipeline.features(args.data, "train", 0, progress=False)
    val = pipeline.features(args.data, "val", 0, progress=False)
    scores = pipeline.score_cache(args.data, voc, "train", train.tokens, progress=False)
    res = {"device": str(dev), "amp": args.amp, "torch": torch.__version__,
           "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None}
    planners = {}
    for name, d in (("cpu", "cpu"), ("device", str(dev))):
        cfg = replace(base, device=d, amp=args.amp and d != "cpu")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            planners[name] = pretrain(cfg, train, voc.poses, tmp, scores=scores, progress=False, tensorboard=False)
            res[f"{name}_s_per_epoch"] = round((time.perf_counter() - t0) / args.epochs, 2)
            res[f"{name}_loss_first_epoch"] = read_checkpoint(Path(tmp) / "model.safetensors")[2]["history"][0]["loss"]
    gen = planners["cpu"].eval()
    idx = np.arange(min(64, len(val)))
    rep = check_planner(gen.to(dev), observation(val, idx, privileged=True).to(dev))
    res["contract_ok_on_device"] = rep.ok
    res["contract_failed"] = rep.failed
    with torch.no_grad():
        lp_dev = []
        for s in range(0, len(val), 256):
            obs = observation(val, np.arange(s, min(s + 256, len(val)))).to(dev)
            with autocast(dev, args.amp):
                lp_dev.append(gen(obs).log_probs.float().cpu())
        gen.cpu()
        lp_cpu = torch.cat([gen(observation(val, np.arange(s, min(s + 256, len(val))))).log_probs
                            for s in range(0, len(val), 256)])
    lp_dev = torch.cat(lp_dev)
    res["max_abs_logprob_diff"] = float((lp_dev - lp_cpu).abs().max())
    res["same_choice_share"] = float((lp_dev.argmax(1) == lp_cpu.argmax(1)).float().mean())
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0 if rep.ok and (args.amp or res["same_choice_share"] >= 0.99) else 1


if __name__ == "__main__":
    sys.exit(main())
