"""The generalist and the ego-status MLP over several seeds on the default test split (mean, std).

    .venv/bin/python benchmarks/generalist_seeds.py [--data data/default] [--seeds 0 1 2] [--out runs/seeds] [--set KEY=VALUE ...]

For each seed: ``r2se pretrain`` of both planners (resumes / skips finished runs), then one
``r2se evaluate --split test`` with the baselines and all checkpoints. Writes ``<out>/table.md``
and ``<out>/seeds.json`` (per-seed summaries, mean and std of NC, DAC, TTC, C, EP, PDMS x100 on
all / hard / per family). The baselines are deterministic and shown once.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

KEYS = ("NC", "DAC", "TTC", "C", "EP", "PDMS")


def run(*args):
    cmd = [sys.executable, "-m", "r2se.cli", *map(str, args)]
    print("+", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", default="runs/seeds")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    out = Path(args.out)
    sets = [a for s in args.set for a in ("--set", s)]
    per_seed = {}
    for seed in args.seeds:
        ckpts = []
        for kind in ("generalist", "ego_mlp"):
            run_dir = out / f"{kind}-s{seed}"
            if not (run_dir / "model.safetensors").exists():
                run("pretrain", "--data", args.data, "--planner", kind, "--seed", seed, "--out", run_dir,
                    "--no-progress", *sets)
            ckpts += ["--checkpoint", f"{kind}={run_dir / 'model.safetensors'}"]
        ev = out / f"eval-s{seed}"
        planners = ["constant_velocity", "expert", "pdm_closed"] if seed == args.seeds[0] else []
        run("evaluate", "--split", "test", "--data", args.data, "--out", ev, "--planners", *planners, *ckpts)
        per_seed[seed] = json.loads((ev / "summary.json").read_text())
    base = per_seed[args.seeds[0]]
    subsets = ["all", "hard"] + sorted(k for k in base["generalist"] if k.startswith("family:"))
    agg = {}
    for name in ("constant_velocity", "ego_mlp", "generalist", "pdm_closed", "expert"):
        agg[name] = {}
        for sub in subsets:
            vals = [per_seed[s][name][sub] for s in args.seeds if name in per_seed[s]]
            agg[name][sub] = {k: {"mean": float(np.mean([100 * v[k] for v in vals])),
                                  "std": float(np.std([100 * v[k] for v in vals])), "n": len(vals)} for k in KEYS}
    lines = []
    for sub in subsets:
        lines += [f"**{sub}** (x100; mean ± std over seeds {args.seeds} for learned planners)", "",
                  "| planner | " + " | ".join(KEYS) + " |", "|---|" + "---|" * len(KEYS)]
        for name, d in agg.items():
            cells = [f"{d[sub][k]['mean']:.1f}" + (f" ± {d[sub][k]['std']:.1f}" if d[sub][k]["n"] > 1 else "")
                     for k in KEYS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    (out / "table.md").write_text("\n".join(lines))
    (out / "seeds.json").write_text(json.dumps({"seeds": args.seeds, "per_seed": per_seed, "aggregate": agg}, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
