"""Which of the gate's conditions earn their place? Each rule chosen on val, judged on the held-out sample.

    .venv/bin/python benchmarks/gate_rules.py runs/nobce27/default-s27 ... [--test RULE] [--json out.json]
    .venv/bin/python benchmarks/gate_rules.py --load runs/gate_rules_s27-36.json runs/gate_rules_s37-41.json   # pooled

The calibrate stage chooses (sigma, doubt_min, margin_min) together on val under ``gate.forget_budget``: with the
default grids that is 14 x 9 x 19 = 2,394 gates for about 1,000 val scenes, so the chosen gate may fit val's own
noise, keep less of the specialist on new scenes than on val and forget more there. This script asks, per finished
run (the gated ensemble ``gate.ensemble``, the tail fitted on the val hard cases as ``Run.stage_calibrate`` does):

1. for each rule of ``RULES`` (a subset of the three conditions U, D, M, D from the members' or the generalist's
   sub-score head, or another val budget) the gate is chosen on **val** (``r2se.expansion.gate.choose_on_val``);
2. the generalist's and the specialist's plans on the **held-out sample** (``data/<preset>-heldout``, the one the
   calibrate stage's pick uses; disjoint from train, val and test) are scored, and each rule's gate is applied
   there: ID0(rule) per held-out scene.

The rule "U, D, M" is the calibrate stage's own; the script checks that it recomputes the run's ``gate.json``.
Printed: per rule, the mean over runs of val ID0 (in-sample), held-out ID0 - ID1 and ID0 - ID4, the held-out forget
rate, and the paired per-scene difference to the default rule with a bootstrap 95 % interval over held-out scenes
(and over scenes and runs). ``--test RULE`` also scores RULE and the default once on **test**; use it only on runs
whose test is pre-registered for it (docs/preregistered.md).
"""

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from r2se import pipeline
from r2se.config import from_dict
from r2se.eval.online import score_choices
from r2se.expansion.gate import choose_on_val, decide, forget_rate
from r2se.expansion.gpd import fit_tail
from r2se.report import load_test_pdms
from r2se.run import Run, RunConfig

from margin_gate import cell, pairs_table  # this folder is on sys.path

DEFAULT = "U, D, M"
# rule -> (GateConfig overrides, which doubt: "members" (the calibrate stage's) or "generalist")
RULES = {
    DEFAULT: ({}, "members"),
    "U, D_gen, M": ({}, "generalist"),
    "U, M": ({"doubt_grid": ()}, "members"),
    "U, D": ({"margin_grid": ()}, "members"),
    "D, M": ({"sigma_grid": (0.0,)}, "members"),
    "M": ({"sigma_grid": (0.0,), "doubt_grid": ()}, "members"),
    "U (the paper's)": ({"doubt_grid": (), "margin_grid": ()}, "members"),
    "U, D, M, val budget 1.5 %": ({"forget_budget": 0.015}, "members"),
    "U, D, M, val budget 1 %": ({"forget_budget": 0.01}, "members"),
}


def use_of(o: dict, tail, params: tuple, gc, doubt_from: str) -> np.ndarray:
    """Boolean [N]: where ID0 plays the specialist's plan under ``params`` = (sigma, doubt_min, margin_min)."""
    doubt = o["doubt"] if doubt_from == "members" else o["generalist_doubt"]
    return decide(tail.cdf(o["uncertainty"]), params[0], gc.specialist_when, doubt, params[1], o["margin"], params[2])


def study(run_dir: Path, test: str | None) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "calibrate" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    gc = r.cfg.gate
    own = json.loads((run_dir / "calibrate" / "gate.json").read_text())
    val = r.features("val")
    hard_val = r.difficulty("val")["hard"]
    if len(hard_val) < 3:
        raise SystemExit(f"{run_dir}: {len(hard_val)} val hard cases; this study needs the default preset")
    d, derived, why = r.heldout_dir()
    if d is None:
        raise SystemExit(f"{run_dir}: no held-out sample ({why})")
    ens = r.ensemble(gc.ensemble)
    ov = r.members_outputs(ens, val)
    if "doubt" not in ov:
        raise SystemExit(f"{run_dir}: the planner has no sub-score head, so no doubt D; this study needs one")
    tail = fit_tail(ov["uncertainty"][hard_val], gc.tail, gc.u0)
    gv, sv = (np.asarray(x, dtype=np.float64) for x in r.pair_pdms("val", ov))  # as the calibrate stage reads them
    fh = pipeline.features(d, "val", cfg.pretrain.sensor_seed, workers=r.workers, progress=False, derived=derived)
    oh = r.members_outputs(ens, fh)
    sc = score_choices(d, "val", fh.tokens, r.vocab().poses, np.stack([oh["generalist_choice"],
                       oh["specialist_choice"]], 1), workers=r.workers, progress=False)[..., 6].astype(np.float64)
    gh, sh = sc[:, 0], sc[:, 1]
    ot = None
    if test:
        ft = r.features("test")
        ot = r.members_outputs(ens, ft)
        gt, st = (np.asarray(x, dtype=np.float64) for x in r.pair_pdms("test", ot))
    res = {"run": str(run_dir), "heldout_tokens": [str(t) for t in fh.tokens], "heldout_ID1": gh.tolist(),
           "heldout_ID4": sh.tolist(), "rules": {}}
    for name, (over, doubt_from) in RULES.items():
        rc = dataclasses.replace(gc, **over)
        dv = ov["doubt"] if doubt_from == "members" else ov["generalist_doubt"]
        params = choose_on_val(tail.cdf(ov["uncertainty"]), sv, gv, rc, dv, ov["margin"])
        id0_val = np.where(use_of(ov, tail, params, rc, doubt_from), sv, gv)
        use_h = use_of(oh, tail, params, rc, doubt_from)
        id0_h = np.where(use_h, sh, gh)
        row = {"params": [float(x) for x in params], "val_ID0": float(id0_val.mean()),
               "val_forget": forget_rate(id0_val, gv), "heldout_ID0": id0_h.tolist(),
               "heldout_share": float(use_h.mean()), "heldout_forget": forget_rate(id0_h, gh)}
        if name == DEFAULT and not np.allclose(params, (own["sigma"], own["doubt_min"], own["margin_min"])):
            raise SystemExit(f"{run_dir}: the default rule recomputed gives {params}; the run's calibrate stage chose "
                             f"{(own['sigma'], own['doubt_min'], own['margin_min'])}: not the same procedure")
        if ot is not None and name in (DEFAULT, test):
            id0_t = np.where(use_of(ot, tail, params, rc, doubt_from), st, gt)
            row.update(test_tokens=[str(t) for t in ft.tokens], test_ID1=gt.tolist(), test_ID4=st.tolist(),
                       test_ID0=id0_t.tolist())
        res["rules"][name] = row
    res["val_ID1"], res["val_ID4"] = float(gv.mean()), float(sv.mean())
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="*", type=Path)
    ap.add_argument("--test", choices=[r for r in RULES if r != DEFAULT],
                    help="also score this rule and the default once on test (pre-registered runs only)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--load", nargs="+", type=Path, default=[], metavar="JSON",
                    help="the runs of earlier --json files too (pooled with the runs named, in order); with no "
                         "runs named, the table over the loaded runs alone, nothing recomputed")
    args = ap.parse_args()
    if not args.runs and not args.load:
        ap.error("name finished runs, or --load earlier --json files")
    if args.test and args.load:
        ap.error("--test scores the runs named; it does not take --load")
    results = [r for f in args.load for r in json.loads(f.read_text())]
    results += [study(run, args.test) for run in args.runs]
    tokens = results[0]["heldout_tokens"]
    if any(r["heldout_tokens"] != tokens for r in results):
        raise SystemExit("paired differences need the same held-out scenes in every run")
    gh = np.array([r["heldout_ID1"] for r in results])  # [R, N]
    sh = np.array([r["heldout_ID4"] for r in results])
    base = np.array([r["rules"][DEFAULT]["heldout_ID0"] for r in results])
    print(f"held-out sample: {len(results)} runs x {gh.shape[1]} scenes; ID1 {100 * gh.mean():.2f}, ID4 always on "
          f"{100 * sh.mean():.2f} (forget {100 * np.mean([forget_rate(a, g) for a, g in zip(sh, gh)]):.2f} %), "
          f"oracle {100 * np.maximum(gh, sh).mean():.2f}; val ID1 {100 * np.mean([r['val_ID1'] for r in results]):.2f},"
          f" ID4 {100 * np.mean([r['val_ID4'] for r in results]):.2f}. PDMS x100, means over runs:\n")
    print("| rule | val ID0 (forget) | held-out ID0 - ID1 | ID0 - ID4 | forget | share | rule - default, held-out "
          "scenes | over scenes and runs |")
    print("|---|---|---|---|---|---|---|---|")
    for name in RULES:
        rows = [r["rules"][name] for r in results]
        i0 = np.array([x["heldout_ID0"] for x in rows])
        dd = i0 - base
        print(f"| {name} | {100 * np.mean([x['val_ID0'] for x in rows]):.2f} "
              f"({100 * np.mean([x['val_forget'] for x in rows]):.2f} %) | {100 * (i0 - gh).mean():+.2f} | "
              f"{100 * (i0 - sh).mean():+.2f} | {100 * np.mean([x['heldout_forget'] for x in rows]):.2f} % | "
              f"{100 * np.mean([x['heldout_share'] for x in rows]):.1f} % | "
              + (f"{cell(dd)} | {cell(dd, resample_seeds=True)} |" if name != DEFAULT else "0 | 0 |"))
    if args.test:
        ttok, _, logs, evaluated = load_test_pdms(args.runs)  # sorted by token, from evaluate/per_scene.csv
        order = np.argsort(results[0]["rules"][DEFAULT]["test_tokens"])
        if any(sorted(r["rules"][DEFAULT]["test_tokens"]) != ttok for r in results):
            raise SystemExit("paired differences need the same test scenes in every run")
        arr = {k: np.array([np.asarray(r["rules"][rule][k])[order] for r in results])
               for rule, k in ((DEFAULT, "test_ID1"), (DEFAULT, "test_ID4"), (DEFAULT, "test_ID0"))}
        new = np.array([np.asarray(r["rules"][args.test]["test_ID0"])[order] for r in results])
        gt, st, i0 = arr["test_ID1"], arr["test_ID4"], arr["test_ID0"]
        for name, mine in (("ID1", gt), ("ID4", st), ("ID0", i0)):
            if name in evaluated and not np.allclose(mine, evaluated[name], atol=1e-4):
                raise SystemExit(f"{name}: recomputed test PDMS differ from evaluate/per_scene.csv")
        logs = np.array(logs)
        fails = gt < 0.5
        print(f"\ntest, {len(results)} runs x {gt.shape[1]} scenes ({len(set(logs))} logs); PDMS x100: ID1 "
              f"{100 * gt.mean():.2f}, ID4 {100 * st.mean():.2f}, ID0 {100 * i0.mean():.2f} (forget "
              f"{100 * np.mean([forget_rate(a, g) for a, g in zip(i0, gt)]):.2f} %), ID0({args.test}) "
              f"{100 * new.mean():.2f} (forget {100 * np.mean([forget_rate(a, g) for a, g in zip(new, gt)]):.2f} %)")
        print()
        pairs_table([(f"ID0({args.test}) - ID0", new - i0), (f"ID0({args.test}) - ID1", new - gt),
                     ("ID0 - ID1", i0 - gt), (f"ID0({args.test}) - ID4", new - st), ("ID0 - ID4", i0 - st)],
                    logs, fails)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
