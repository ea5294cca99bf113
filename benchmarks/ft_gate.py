"""A gate over full fine-tuning: the RL-objective baseline behind the generalist's own doubt, against R2SE.

    .venv/bin/python benchmarks/ft_gate.py runs/fresh/default-s5 ... runs/fresh/default-s9 [--json out.json]

For each finished run this makes (or reads, if ``r2se experiments`` made it already) the
``baseline_ft_rl`` rows of ``r2se experiments``: full fine-tuning with R2SE's RL objective, its lr
chosen on val, and the same model behind a gate on D_gen (1 - the generalist's own predicted PDMS of
its own plan), doubt_min chosen on val under ``gate.forget_budget``. Test is scored once. It prints,
per run and over the runs, test PDMS x100 and the forget rate of the generalist (ID1), R2SE ID0 and
ID4 (the run's own evaluation), the fine-tuned model and the gated one, and the paired per-scene
differences "gated FT - ID0" and "gated FT - ID1" with 95 % intervals that resample test logs and
the seeds (:func:`r2se.experiments.log_seed_interval`), plus the most a gate between the fine-tuned
model and the generalist could give (the better of the two per scene).
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.experiments import Experiments, log_seed_interval
from r2se.report import read_rows

FT, GATED = "full FT, RL objective", "full FT, RL objective + gate (D)"


def one(run: str) -> dict:
    ex = Experiments(run, progress=False)
    rows = {r["name"]: r for r in ex.baseline_rows("ft_rl")}
    per = read_rows(Path(run) / "evaluate" / "per_scene.csv")
    tokens = [str(t) for t in ex.test.tokens]
    pdms = {k: np.array([per[k][t]["PDMS"] for t in tokens]) for k in ("ID0", "ID1", "ID4")}
    pdms.update({FT: ex._pdms(ex.choices[FT]), GATED: ex._pdms(ex.choices[GATED])})
    if np.abs(pdms["ID1"] - ex.base).max() > 1e-6:  # the score cache is float32
        raise ValueError(f"{run}: the evaluation's ID1 and the experiments' generalist differ")
    return {"run": run, "seed": ex.r.cfg.seed, "logs": [per["ID1"][t].get("log") or "" for t in tokens],
            "pdms": pdms, "gate": rows[GATED]["gate"], "share": rows[GATED]["specialist_share"], "lr": rows[FT]["lr"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args()
    res = [one(r) for r in a.runs]
    names = ("ID1", "ID0", "ID4", FT, GATED)
    print("| seed | " + " | ".join(names) + " | gate (share of test) | gated FT - ID0 | FT - ID1 | oracle FT gate - ID1 |")
    print("|---" * (len(names) + 5) + "|")
    for r in res:
        base = r["pdms"]["ID1"]
        cells = [f"{100 * r['pdms'][n].mean():.2f} ({100 * np.mean(r['pdms'][n] < base - 1e-6):.1f} %)" for n in names]
        print(f"| {r['seed']} | " + " | ".join(cells) +
              f" | {r['gate']} ({100 * r['share']:.1f} %) | {100 * (r['pdms'][GATED] - r['pdms']['ID0']).mean():+.2f} | "
              f"{100 * (r['pdms'][FT] - base).mean():+.2f} | {100 * (np.maximum(r['pdms'][FT], base) - base).mean():+.2f} |")
    logs = np.array(res[0]["logs"])
    out = {"seeds": [r["seed"] for r in res]}
    stack = {n: 100 * np.stack([r["pdms"][n] for r in res]) for n in names}  # [S, N] x100
    stack["oracle FT gate"] = np.maximum(stack[FT], stack["ID1"])
    stack["oracle ID4 gate"] = np.maximum(stack["ID4"], stack["ID1"])
    for a_, b_ in ((GATED, "ID0"), (GATED, "ID1"), ("ID0", "ID1"), (GATED, "ID4"), (FT, "ID1"), (FT, "ID4"),
                   ("oracle FT gate", "ID1"), ("oracle ID4 gate", "ID1")):
        d = stack[a_] - stack[b_]
        lo, hi = log_seed_interval(d, logs)
        out[f"{a_} - {b_}"] = {"mean": float(d.mean()), "lo": lo, "hi": hi}
        print(f"{a_} - {b_}: {d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}] (logs and seeds)")
    # forget: PDMS below the generalist's; 1e-4 (x100) is above the float32 score cache's rounding (3e-6)
    fg = {n: 100 * np.mean(stack[n] < stack["ID1"] - 1e-4, axis=1) for n in names}
    out["forget_rate_percent"] = {n: fg[n].tolist() for n in names}
    print("forget rate per seed: " + "; ".join(f"{n} " + " / ".join(f"{x:.1f}" for x in fg[n]) for n in names))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
