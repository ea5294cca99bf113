"""The gate's sigma chosen on val under a forgetting budget: can the gate meet "forget rate <= 2 %"?

    .venv/bin/python benchmarks/gate_forget_study.py runs/default-s0 runs/default-s1 runs/default-s2 [--json out.json]

For each finished run, with its ID4 ensemble and the GPD fitted on the val hard cases (as the
calibrate stage does), the sigma of ``gate.sigma_grid`` + {1.0} (1.0: the generalist everywhere) is
chosen on the **val** split for each budget B: the best val PDMS among the sigmas whose val forget
rate (share of val scenes whose PDMS drops against the generalist) is <= B; no budget is the
run's own rule. Then the chosen sigma is scored once on **test**: PDMS, forget rate, ID0 - ID1.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.experiments import Experiments
from r2se.expansion.gate import choose_sigma, decide, sigma_sweep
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
    val_rows = sigma_sweep(pv, sv, gv, grid, gc.specialist_when)  # the calibrate stage's sweep and choice rule
    out = []
    for budget in BUDGETS:
        sigma = choose_sigma(val_rows, budget)
        best = next(r["PDMS"] for r in val_rows if r["sigma"] == sigma)
        use = decide(pt, sigma, gc.specialist_when)
        pd = np.where(use, st, gt)
        out.append({"run": run, "budget": budget, "sigma": sigma, "val_PDMS": best,
                    "val_forget": next(r["forget"] for r in val_rows if r["sigma"] == sigma),
                    "test_PDMS": float(pd.mean()), "test_ID1": float(gt.mean()),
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
    print("\nbudget | sigma per run | test PDMS (ID1) | test forget | ID0 - ID1")
    for b in BUDGETS:
        sel = [r for r in rows if r["budget"] == b]
        d = [100 * (r["test_PDMS"] - r["test_ID1"]) for r in sel]
        print(f"{'none' if b is None else f'{100 * b:g} %'} | {[r['sigma'] for r in sel]} | "
              f"{100 * np.mean([r['test_PDMS'] for r in sel]):.2f} ({100 * np.mean([r['test_ID1'] for r in sel]):.2f}) | "
              f"{100 * np.mean([r['test_forget'] for r in sel]):.1f} % | {np.mean(d):+.2f} (per run {', '.join(f'{x:+.2f}' for x in d)})")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
