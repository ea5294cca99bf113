"""The gate's sigma (and doubt_min) chosen on val under a forgetting budget: can the gate meet "forget rate <= 2 %"?

    .venv/bin/python benchmarks/gate_forget_study.py runs/default-s0 runs/default-s1 runs/default-s2 [--json out.json]

For each finished run, with its ID4 ensemble and the GPD fitted on the val hard cases (as the
calibrate stage does), the sigma of ``gate.sigma_grid`` + {1.0} (1.0: the generalist everywhere) is
chosen on the **val** split for each budget B: the best val PDMS among the sigmas whose val forget
rate (share of val scenes whose PDMS drops against the generalist) is <= B; no budget is the
run's own rule. Then the chosen sigma is scored once on **test**: PDMS, forget rate, ID0 - ID1.
Each budget is done twice: with U alone (the paper's gate) and with the doubt condition, sigma and
doubt_min chosen together over ``gate.sigma_grid`` x (0, ``gate.doubt_grid``) (``U+D``).
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.experiments import Experiments
from r2se.expansion.gate import choose_gate, decide, sigma_sweep
from r2se.expansion.gpd import fit_tail

BUDGETS = (None, 0.05, 0.02, 0.01)


def study(run: str) -> list[dict]:
    ex = Experiments(run, progress=False)
    gc = ex.r.cfg.gate
    ens = ex.r.ensemble("ID4")
    ov, ot = ex.r.members_outputs(ens, ex.val), ex.r.members_outputs(ens, ex.test)
    hv = np.asarray(ex.gate.get("hard_val_index") or [], dtype=np.int64)
    tail = fit_tail(ov["uncertainty"][hv], gc.tail, gc.u0)
    gv, sv = ex._pdms(ov["generalist_choice"], "val"), ex._pdms(ov["specialist_choice"], "val")
    gt, st = ex._pdms(ot["generalist_choice"]), ex._pdms(ot["specialist_choice"])
    pv, pt = tail.cdf(ov["uncertainty"]), tail.cdf(ot["uncertainty"])
    grid = tuple(sorted(set(gc.sigma_grid) | {1.0}))  # 1.0: the gate closed, for every budget row alike
    out = []
    for gate in ("U", "U+D"):  # the paper's gate; with the doubt condition over gate.doubt_grid (if the run has D)
        dg = (0.0, *gc.doubt_grid) if gate == "U+D" and "doubt" in ov else (0.0,)
        val_rows = sigma_sweep(pv, sv, gv, grid, gc.specialist_when, ov.get("doubt"), dg)  # the calibrate stage's
        for budget in BUDGETS:
            row = choose_gate(val_rows, budget)  # ... sweep and choice rule
            sigma, dmin = row["sigma"], row["doubt_min"]
            use = decide(pt, sigma, gc.specialist_when, ot.get("doubt"), dmin)
            pd = np.where(use, st, gt)
            out.append({"run": run, "gate": gate, "budget": budget, "sigma": sigma, "doubt_min": dmin,
                        "val_PDMS": row["PDMS"], "val_forget": row["forget"],
                        "test_PDMS": float(pd.mean()), "test_ID1": float(gt.mean()), "test_ID4": float(st.mean()),
                        "test_forget": float(np.mean(pd < gt - 1e-9)), "test_improve": float(np.mean(pd > gt + 1e-9)),
                        "specialist_share": float(use.mean())})
            print(json.dumps(out[-1]), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = [r for run in args.runs for r in study(run)]
    print("\ngate | budget | sigma (doubt_min) per run | test PDMS (ID1; ID4) | test forget | ID0 - ID1 | ID0 - ID4")
    for gate in ("U", "U+D"):
        for b in BUDGETS:
            sel = [r for r in rows if r["budget"] == b and r["gate"] == gate]
            d = [100 * (r["test_PDMS"] - r["test_ID1"]) for r in sel]
            d4 = [100 * (r["test_PDMS"] - r["test_ID4"]) for r in sel]
            chosen = " / ".join(f"{r['sigma']:g} ({r['doubt_min']:g})" for r in sel)
            per_run = ", ".join(f"{x:+.2f}" for x in d)
            pdms = 100 * np.mean([r["test_PDMS"] for r in sel])
            id1, id4 = 100 * np.mean([r["test_ID1"] for r in sel]), 100 * np.mean([r["test_ID4"] for r in sel])
            forget = 100 * np.mean([r["test_forget"] for r in sel])
            budget = "none" if b is None else f"{100 * b:g} %"
            print(f"{gate} | {budget} | {chosen} | {pdms:.2f} ({id1:.2f}; {id4:.2f}) | {forget:.1f} % | "
                  f"{np.mean(d):+.2f} (per run {per_run}) | {np.mean(d4):+.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
