"""Which refined ensemble the gate should open onto: ID4 (imitation kept) or ID3 (no imitation), each gated by
the calibrate stage's own procedure, and each behind the held-out pick against FT_M.

    .venv/bin/python benchmarks/gated_variant.py runs/default-s22 runs/default-s23 ... [--test] [--json out.json]

For each finished run (``r2se run`` with the ablations, so ``refine/ID3`` and ``refine/ID4`` exist) and each
variant V in (ID4, ID3), exactly as ``Run.stage_calibrate`` does for ID4:

1. V's members plan every **val** scene (``Run.members_outputs``); the tail ``gate.tail`` is fitted on V's
   uncertainty U of the val hard cases (the mining rule on val, ``Run.difficulty``);
2. (sigma, doubt_min, margin_min) are chosen on val under ``gate.forget_budget``
   (``r2se.expansion.gate.choose_on_val``): ID0(V), the gated V;
3. on the held-out sample (``data/<preset>-heldout``, as the run's calibrate stage used it) the three plans
   ID1, V and ID0(V) are scored; ``pick_system`` picks between ID0(V) and the run's FT_M (its margin from
   ``calibrate/specialist.json``): pick(V).

For V = ID4 this recomputes the run's own gate and pick; the script checks that it gives the run's own
``calibrate/gate.json`` choice and the same pick. Printed: val (in-sample, where the settings were chosen),
held-out, and with ``--test`` once on **test**: paired per-scene differences with bootstrap 95 % intervals
over scenes and over logs and seeds (``r2se.eval.stats.paired_bootstrap``), on all test scenes and on the
generalist's failures, and forget rates. Use ``--test`` only on runs whose test is pre-registered for it
(docs/preregistered.md, "The gate on the no-imitation ensemble").
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se import pipeline
from r2se.config import from_dict
from r2se.eval.online import score_choices
from r2se.eval.stats import paired_bootstrap
from r2se.expansion.gate import choose_on_val, decide, forget_rate, pick_system, specialist_plans
from r2se.expansion.gpd import fit_tail
from r2se.report import load_test_pdms
from r2se.run import Run, RunConfig

VARIANTS = ("ID4", "ID3")


def gated(o: dict, tail, params: tuple, gc) -> np.ndarray:
    """Boolean [N]: where ID0 plays the variant's plan, by the gate ``params`` = (sigma, doubt_min, margin_min)."""
    return decide(tail.cdf(o["uncertainty"]), params[0], gc.specialist_when, o.get("doubt"), params[1],
                  o.get("margin"), params[2])


def study(run_dir: Path, test: bool) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "calibrate" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    gc = r.cfg.gate
    spec = r.specialist()
    own_gate = json.loads((run_dir / "calibrate" / "gate.json").read_text())
    val = r.features("val")
    hard_val = r.difficulty("val")["hard"]
    if len(hard_val) < 3:
        raise SystemExit(f"{run_dir}: {len(hard_val)} val hard cases; this study needs the default preset")
    d, derived, _ = r.heldout_dir()
    if d is None or spec is None or spec.get("picked_on") != "heldout":
        raise SystemExit(f"{run_dir}: no held-out pick in calibrate/specialist.json (finetune.pick_on = heldout)")
    fh_set = pipeline.features(d, "val", cfg.pretrain.sensor_seed, workers=r.workers, progress=False, derived=derived)
    ft = r.finetuned()
    mmin_ft = float("inf") if spec["closed"] else float(spec["margin_min"])
    ft_test = None
    res = {"run": str(run_dir), "variants": {}}
    n_val = np.arange(len(val))
    for v in VARIANTS:
        ens = r.ensemble(v)
        ov = r.members_outputs(ens, val)
        tail = fit_tail(ov["uncertainty"][hard_val], gc.tail, gc.u0)
        scv = r.split_scores("val")
        gv = scv[n_val, ov["generalist_choice"], 6].astype(np.float64)
        sv = scv[n_val, ov["specialist_choice"], 6].astype(np.float64)
        params = choose_on_val(tail.cdf(ov["uncertainty"]), sv, gv, gc, ov.get("doubt"), ov.get("margin"))
        use_v = gated(ov, tail, params, gc)
        id0_val = np.where(use_v, sv, gv)
        # the held-out sample: ID1, V, and FT (the run's fine-tuned planner behind its own margin)
        oh = r.members_outputs(ens, fh_set)
        fh = specialist_plans(ft, fh_set, oh["generalist_choice"])
        sc = score_choices(d, "val", fh_set.tokens, r.vocab().poses,
                           np.stack([oh["generalist_choice"], oh["specialist_choice"], fh["choice"]], 1),
                           workers=r.workers, progress=False)[..., 6].astype(np.float64)  # [N, 3]
        gh = sc[:, 0]
        use_h = gated(oh, tail, params, gc)
        a = np.where(use_h, sc[:, 1], gh)
        b = np.where(fh["margin"] > mmin_ft, sc[:, 2], gh)
        picked = "FT_M" if pick_system(a, b, gh, gc.forget_budget) else "ID0"
        row = {"params": [float(x) for x in params], "n_hard_val": int(len(hard_val)),
               "val_ID1": float(gv.mean()), "val_V": float(sv.mean()), "val_ID0": float(id0_val.mean()),
               "val_forget": forget_rate(id0_val, gv), "val_share": float(use_v.mean()),
               "heldout_ID1": float(gh.mean()), "heldout_ID0": float(a.mean()), "heldout_FT_M": float(b.mean()),
               "heldout_forget_ID0": forget_rate(a, gh), "heldout_share": float(use_h.mean()), "picked": picked}
        if v == "ID4":  # the run's own calibrate stage, recomputed
            own = (own_gate["sigma"], own_gate["doubt_min"], own_gate["margin_min"])
            if not np.allclose(params, own) or picked != spec["picked"]:
                raise SystemExit(f"{run_dir}: ID4 recomputed gives {params}, pick {picked}; the run's calibrate stage "
                                 f"chose {own}, pick {spec['picked']}: not the same procedure")
        if test:
            fs = r.features("test")
            ot = r.members_outputs(ens, fs)
            n = np.arange(len(fs))
            sct = r.split_scores("test")
            gt = sct[n, ot["generalist_choice"], 6].astype(np.float64)
            st = sct[n, ot["specialist_choice"], 6].astype(np.float64)
            id0_t = np.where(gated(ot, tail, params, gc), st, gt)
            if ft_test is None:
                fp = specialist_plans(ft, fs, ot["generalist_choice"])
                ft_test = np.where(fp["margin"] > mmin_ft, sct[n, fp["choice"], 6].astype(np.float64), gt)
            row.update(test_tokens=[str(t) for t in fs.tokens], test_ID1=gt.tolist(), test_V=st.tolist(),
                       test_ID0=id0_t.tolist(), test_pick=(ft_test if picked == "FT_M" else id0_t).tolist())
        res["variants"][v] = row
    return res


def cell(d: np.ndarray, **kw) -> str:
    b = paired_bootstrap(d, **kw)
    return f"{100 * b['mean']:+.2f} [{100 * b['lo']:+.2f}, {100 * b['hi']:+.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--test", action="store_true", help="also score each variant's val choice once on test")
    ap.add_argument("--json")
    args = ap.parse_args()
    results = [study(run, args.test) for run in args.runs]
    print("| run | variant | (sigma, doubt_min, margin_min) | val ID1 / V / ID0(V) (forget, share) | "
          "held-out ID1 / ID0(V) / FT_M (forget ID0(V)) | pick |")
    print("|---|---|---|---|---|---|")
    for res in results:
        for v, x in res["variants"].items():
            print(f"| {Path(res['run']).name} | {v} | {tuple(round(p, 4) for p in x['params'])} | "
                  f"{100 * x['val_ID1']:.2f} / {100 * x['val_V']:.2f} / {100 * x['val_ID0']:.2f} "
                  f"({100 * x['val_forget']:.1f} %, {100 * x['val_share']:.1f} %) | {100 * x['heldout_ID1']:.2f} / "
                  f"{100 * x['heldout_ID0']:.2f} / {100 * x['heldout_FT_M']:.2f} ({100 * x['heldout_forget_ID0']:.1f} %)"
                  f" | {x['picked']} |")
    if args.test:
        tokens, _, logs, evaluated = load_test_pdms(args.runs)  # sorted by token, from evaluate/per_scene.csv
        order = np.argsort(results[0]["variants"]["ID4"]["test_tokens"])
        if any(sorted(r["variants"]["ID4"]["test_tokens"]) != tokens for r in results):
            raise SystemExit("paired differences need the same test scenes in every run")
        arr = {(v, k): np.array([np.asarray(r["variants"][v][k])[order] for r in results])
               for v in VARIANTS for k in ("test_ID1", "test_V", "test_ID0", "test_pick")}
        gen = arr[("ID4", "test_ID1")]
        for name, mine in (("ID0", arr[("ID4", "test_ID0")]), ("ID4", arr[("ID4", "test_V")]),
                           ("ID3", arr[("ID3", "test_V")]), ("pick", arr[("ID4", "test_pick")])):
            if name in evaluated and not np.allclose(mine, evaluated[name], atol=1e-4):
                raise SystemExit(f"{name}: recomputed test PDMS differ from evaluate/per_scene.csv")
        logs = np.array(logs)
        fails = gen < 0.5
        print(f"\ntest, {len(results)} runs x {gen.shape[1]} scenes ({len(set(logs))} logs); PDMS x100:")
        for v in VARIANTS:
            i0, pk = arr[(v, "test_ID0")], arr[(v, "test_pick")]
            print(f"  {v}: always on {100 * arr[(v, 'test_V')].mean():.2f}, ID0({v}) {100 * i0.mean():.2f} "
                  f"(forget {100 * np.mean([forget_rate(a, g) for a, g in zip(i0, gen)]):.2f} %), pick({v}) "
                  f"{100 * pk.mean():.2f} (forget {100 * np.mean([forget_rate(a, g) for a, g in zip(pk, gen)]):.2f} %); "
                  f"ID1 {100 * gen.mean():.2f}")
        print("\n| pair | all scenes | over logs and seeds | on the generalist's failures | per run |")
        print("|---|---|---|---|---|")
        pairs = [("ID0(ID3) - ID0(ID4)", arr[("ID3", "test_ID0")] - arr[("ID4", "test_ID0")]),
                 ("ID0(ID3) - ID1", arr[("ID3", "test_ID0")] - gen), ("ID0(ID4) - ID1", arr[("ID4", "test_ID0")] - gen),
                 ("pick(ID3) - pick(ID4)", arr[("ID3", "test_pick")] - arr[("ID4", "test_pick")]),
                 ("pick(ID3) - ID1", arr[("ID3", "test_pick")] - gen), ("pick(ID4) - ID1", arr[("ID4", "test_pick")] - gen),
                 ("ID3 - ID4 (always on)", arr[("ID3", "test_V")] - arr[("ID4", "test_V")])]
        for label, dd in pairs:
            per_run = " / ".join(f"{100 * x:+.2f}" for x in dd.mean(1))
            print(f"| {label} | {cell(dd)} | {cell(dd, groups=logs, resample_seeds=True)} | {cell(dd, mask=fails)} | "
                  f"{per_run} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
