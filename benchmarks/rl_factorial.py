"""What in the refinement objective drives the specialist: a factorial ablation of its feedback terms.

    .venv/bin/python benchmarks/rl_factorial.py runs/default-s22 runs/default-s23 ... [--test] [--json out.json]

The refinement loss (``r2se.refine.trainer``) carries the simulation's feedback in three terms: the reward
(w_reward, the standardised PDMS advantage), the cost (lam, the advantage of C = sum of 1 - sub-score over NC, DAC,
EP, TTC, C) and the sub-score BCE (w_subscore, inside the kept pretraining objective: it teaches the sub-score heads
the cached scores of every candidate, and with ``selection: hydra`` those heads choose the plan). ID2, "no
reward", keeps the other two. This script refines, for each finished run (``r2se run`` with its ablations), the
ID4 ensemble of the run's own generalist, RL set and settings with terms switched off, into
``<run>/factorial/<cell>/`` (resumable), and scores every cell's plan always on:

    cell   w_reward  lam  w_subscore  what it keeps
    ID4    1         0.5  1           everything (the run's own refine/ID4)
    ID2    0         0.5  1           cost and BCE (the run's own refine/ID2)
    R1C0   1         0    1           reward and BCE
    R0C0   0         0    1           the BCE alone
    PG     1         0.5  0           the policy gradient (reward and cost), no BCE
    IL     0         0    0           no feedback in the update: the masked imitation KL and the trust region

Every cell keeps the imitation KL (alpha_pretrain, with its masks) and the trust region (beta) as the run has them.
Printed per run on **val**: PDMS of ID1 and of each cell, failures fixed / passes broken, forget rate, the share of
plans changed, and each term's gradient norm at the last epoch's first step. With ``--test``, once on **test**:
the paired per-scene differences with bootstrap 95 % intervals over scenes, over logs and seeds, and on the
generalist's failures. Use ``--test`` only on runs whose test is pre-registered for it (docs/preregistered.md,
"What in the objective drives the specialist").
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from r2se.config import from_dict
from r2se.eval.stats import paired_bootstrap
from r2se.expansion.gate import forget_rate
from r2se.refine.trainer import load_ensemble, refine
from r2se.report import load_test_pdms
from r2se.run import Run, RunConfig

CELLS = {"ID4": None, "ID2": None,  # None: the run's own refine/<cell>
         "R1C0": {"lam": 0.0}, "R0C0": {"w_reward": 0.0, "lam": 0.0},
         "PG": {"w_subscore": 0.0}, "IL": {"w_reward": 0.0, "lam": 0.0, "w_subscore": 0.0}}
TERMS = ("reward", "cost", "imitation_kl", "subscore_bce", "reference_kl")
# the registered contrasts first (docs/preregistered.md), then the ones reported whatever they are
PAIRS = (("ID4", "IL"), ("PG", "IL"), ("R1C0", "R0C0"), ("ID4", "ID2"), ("ID4", "PG"), ("ID2", "R0C0"),
         ("R0C0", "IL"), ("ID4", "ID1"), ("IL", "ID1"))


def cell_adapters(r: Run, run_dir: Path, name: str) -> Path:
    """The cell's adapters, refined on demand (resumable: ``refine`` resumes a cut run and skips a finished one)."""
    over = CELLS[name]
    if over is None:
        return run_dir / "refine" / name / "adapters.safetensors"
    out = run_dir / "factorial" / name
    man = r.manifest()
    t0 = time.perf_counter()
    refine(replace(r.cfg.refine, **over), r.generalist_path, r.features("train"), np.asarray(man["rl_index"]),
           r.train_scores(), out, progress=False, tensorboard=False, hard_index=np.asarray(man["hard_index"]))
    print(f"{run_dir.name}: {name} refined or found in {time.perf_counter() - t0:.0f} s", flush=True)
    return out / "adapters.safetensors"


def study(run_dir: Path, test: bool) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    splits = ("val", "test") if test else ("val",)
    res: dict = {"run": str(run_dir), "cells": {}}
    for name in CELLS:
        ens, meta = load_ensemble(r.generalist_path, cell_adapters(r, run_dir, name))
        last = meta["history"][-1]
        row = {"gradnorm": {t: float(last.get(f"gradnorm_{t}", 0.0)) for t in TERMS}}
        for split in splits:
            fs = r.features(split)
            o = r.members_outputs(ens, fs)
            sc = r.split_scores(split)
            n = np.arange(len(fs))
            g = sc[n, o["generalist_choice"], 6].astype(np.float64)
            s = sc[n, o["specialist_choice"], 6].astype(np.float64)
            row[split] = s.tolist()
            row[f"{split}_changed"] = float(np.mean(o["generalist_choice"] != o["specialist_choice"]))
            res.setdefault(f"{split}_ID1", g.tolist())
            res.setdefault(f"{split}_tokens", [str(t) for t in fs.tokens])
        res["cells"][name] = row
    return res


def fmt(d: np.ndarray, **kw) -> str:
    b = paired_bootstrap(d, **kw)
    return f"{100 * b['mean']:+.2f} [{100 * b['lo']:+.2f}, {100 * b['hi']:+.2f}]"


def scores_of(res: dict, name: str, split: str) -> np.ndarray:
    return np.asarray(res[f"{split}_ID1"] if name == "ID1" else res["cells"][name][split])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--test", action="store_true", help="also score every cell once on test")
    ap.add_argument("--json")
    args = ap.parse_args()
    results = [study(run, args.test) for run in args.runs]
    print("\nval, always on; PDMS x100 (failures fixed / passes broken, forget, plans changed); gradient norms at the "
          "last epoch: reward / cost / imitation KL / sub-score BCE / reference KL")
    print("| run | ID1 | " + " | ".join(CELLS) + " |")
    print("|---|---|" + "---|" * len(CELLS))
    for res in results:
        g = np.asarray(res["val_ID1"])
        cells = []
        for name, x in res["cells"].items():
            s = np.asarray(x["val"])
            cells.append(f"{100 * s.mean():.2f} ({int(((g < 0.5) & (s >= 0.5)).sum())} / "
                         f"{int(((g >= 0.5) & (s < 0.5)).sum())}, {100 * forget_rate(s, g):.1f} %, "
                         f"{100 * x['val_changed']:.0f} %)")
        print(f"| {Path(res['run']).name} | {100 * g.mean():.2f} | " + " | ".join(cells) + " |")
    print("\n| run | " + " | ".join(CELLS) + " |")
    print("|---|" + "---|" * len(CELLS))
    for res in results:
        print(f"| {Path(res['run']).name} | " + " | ".join(
            " / ".join(f"{x['gradnorm'][t]:.2f}" for t in TERMS) for x in res["cells"].values()) + " |")
    for split in ("val", "test") if args.test else ("val",):
        order = [np.argsort(res[f"{split}_tokens"]) for res in results]
        if any(sorted(res[f"{split}_tokens"]) != sorted(results[0][f"{split}_tokens"]) for res in results):
            raise SystemExit(f"paired differences need the same {split} scenes in every run")
        arr = {name: np.array([scores_of(res, name, split)[o] for res, o in zip(results, order)])
               for name in ("ID1", *CELLS)}
        gen = arr["ID1"]
        logs = hard = None
        if split == "test":
            tokens, hard, logs, evaluated = load_test_pdms(args.runs)  # sorted by token, from evaluate/per_scene.csv
            if sorted(results[0]["test_tokens"]) != tokens:
                raise SystemExit("the test scenes differ from evaluate/per_scene.csv")
            for name in ("ID1", "ID4", "ID2"):  # the run's own variants, recomputed
                if name in evaluated and not np.allclose(arr[name], evaluated[name], atol=1e-4):
                    raise SystemExit(f"{name}: recomputed test PDMS differ from evaluate/per_scene.csv")
            logs, hard = np.array(logs), np.broadcast_to(np.asarray(hard, dtype=bool), gen.shape)
        fails = gen < 0.5
        print(f"\n{split}, {len(results)} runs x {gen.shape[1]} scenes, always on; PDMS x100: " + ", ".join(
            f"{name} {100 * a.mean():.2f}" + ("" if name == "ID1" else
                                              f" (forget {100 * np.mean([forget_rate(x, y) for x, y in zip(a, gen)]):.1f} %)")
            for name, a in arr.items()))
        print("| pair | all scenes | " + ("over logs and seeds | rule hard subset | " if logs is not None else "") +
              "on the generalist's failures | per run |")
        print("|---|---|" + ("---|---|" if logs is not None else "") + "---|---|")
        for a, b in PAIRS:
            dd = arr[a] - arr[b]
            over = f"{fmt(dd, groups=logs, resample_seeds=True)} | {fmt(dd, mask=hard)} | " if logs is not None else ""
            print(f"| {a} - {b} | {fmt(dd)} | {over}{fmt(dd, mask=fails)} | "
                  + " / ".join(f"{100 * x:+.2f}" for x in dd.mean(1)) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
