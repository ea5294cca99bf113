"""Refinement settings compared on the *validation* split (never the test split), from a finished run.

    python benchmarks/refine_sweep.py runs/default-s0 --set lr=0.005 --set epochs=24 [--set ...] [--name NAME]

Re-refines the ID4 specialist of the run's generalist on the run's RL set with the given
RefineConfig overrides (into <run>/sweep/<name>/), then scores the generalist (ID1), the
specialist always on (ID4) and the oracle gate on the val split. Prints and appends one JSON line
to <run>/sweep/results.jsonl.
"""

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from r2se.config import RefineConfig, apply_overrides, from_dict, to_dict
from r2se.eval.benchmark import evaluate_baselines
from r2se.run import Run, RunConfig
from r2se.refine.trainer import refine


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--name")
    args = ap.parse_args()
    run_dir = Path(args.run)
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    rcfg = from_dict(RefineConfig, apply_overrides(to_dict(r.cfg.refine), args.set))
    name = args.name or ("_".join(s.replace("=", "") for s in args.set) or "default")
    out = run_dir / "sweep" / name
    man = r.manifest()
    refine(rcfg, r.generalist_path, r.features("train"), np.asarray(man["rl_index"]), r.train_scores(), out,
           progress=False, tensorboard=False)
    from r2se.refine.trainer import load_ensemble

    ens, _ = load_ensemble(r.generalist_path, out / "adapters.safetensors")
    fs = r.features("val")
    o = r.members_outputs(ens, fs)
    voc = r.vocab().poses
    toks = [str(t) for t in fs.tokens]
    learned = {"ID1": dict(zip(toks, voc[o["generalist_choice"]])), "ID4": dict(zip(toks, voc[o["specialist_choice"]]))}
    rows = evaluate_baselines(cfg.data_dir, [], "val", None, learned=learned)
    by = {(x["planner"], x["token"]): x["PDMS"] for x in rows}
    g = np.array([by[("ID1", t)] for t in toks])
    s = np.array([by[("ID4", t)] for t in toks])
    res = {"name": name, "overrides": args.set, "val_ID1": float(g.mean()), "val_ID4": float(s.mean()),
           "val_oracle": float(np.maximum(g, s).mean()), "changed_share": float(np.mean(o["generalist_choice"] != o["specialist_choice"])),
           "forget_rate": float(np.mean(s < g - 1e-9)), "improve_rate": float(np.mean(s > g + 1e-9)),
           "u_mean": float(o["uncertainty"].mean())}
    print(json.dumps(res))
    with open(run_dir / "sweep" / "results.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")


if __name__ == "__main__":
    main()
