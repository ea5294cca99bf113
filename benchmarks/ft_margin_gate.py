"""The full fine-tuned specialist behind the preference-margin gate: chosen on val, judged on held-out val halves
(and, once, on test).

    .venv/bin/python benchmarks/ft_margin_gate.py runs/default-s0 ... [--test] [--json out.json]

The LoRA ensemble's oracle bound (the better of its plan and the generalist's, per scene) stays below
issue 12's +2 PDMS target, and full fine-tuning with R2SE's own RL objective (``r2se experiments``'
``ft_rl`` baseline: every weight, dense reward and cost over all candidates, masked imitation KL) has a
higher one. The gates tried over it before (docs/refinement.md) used the generalist's own doubt D_gen or
agreement with the ensemble; the gate that kept the ensemble's gain was the preference margin M. This
puts the fine-tuned model behind the same conditions, computed from its own policy and heads:

* M_ft = log pi_ft(a_ft) - log pi_ft(a_gen) [nats], how clearly it prefers its plan over the generalist's;
* D_ft = 1 - its sub-score head's predicted PDMS of the generalist's plan (the gate's D, from one model);
* D_gen = 1 - the generalist's own predicted PDMS of its plan.

For each finished run the fine-tuning is trained at each lr of ``FT_LR_GRID`` (``--lrs`` narrows it) (or read: kept in
``<run>/experiments/baseline_ft_rl/``, shared with ``r2se experiments``). Families, each chosen on val
under the run's ``gate.forget_budget`` with the calibrate stage's rule (``choose_on_val``: best val PDMS,
ties to the fewest specialist plans; the closed gate competes), with the lr chosen jointly (the best
chosen val PDMS; the smaller lr wins ties):

* ``FT D_gen``: D_gen > t over (0, ``gate.doubt_grid``) (the earlier "+ gate (D)" row, its lr now joint);
* ``FT M``: M_ft > m over (0, ``gate.margin_grid``);
* ``FT D+M``: D_ft > t and M_ft > m (R2SE's second and third conditions, from the fine-tuned model);
* ``FT D_gen+M``: D_gen > t and M_ft > m;

next to ``R2SE``: the run's ensemble gate (P_tail(U) > sigma, D > doubt_min, M > margin_min; the default),
and ``FT always``: the fine-tuned model everywhere, lr by val PDMS (``r2se experiments``' rule).
Each is judged on val in-sample and cross-fitted (chosen on one random half, scored on the other, both
ways, 5 halvings; the same halves for every family). ``--test`` scores the choice on all of val once on
test, with paired per-scene differences and bootstrap 95 % intervals over scenes and over logs and seeds.
Use ``--test`` only on runs whose test is pre-registered for it (docs/preregistered.md).
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path

import numpy as np

from r2se.expansion.gate import choose_fallback, choose_on_val, decide
from r2se.expansion.gpd import TailModel
from r2se import experiments as E
from r2se.experiments import Experiments

from margin_gate import family_table, pairs_table, test_logs  # this folder is on sys.path

LRS = E.FT_LR_GRID  # the fine-tuning lrs the families choose among (--lrs narrows it)
FT_FAMILIES = ("FT D_gen", "FT M", "FT D+M", "FT D_gen+M")
FAMILIES = ("R2SE", "FT always", *FT_FAMILIES, "R2SE, else FT D+M")
REPS = 5


def signals(name: str, o: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(doubt, margin) [N] that family ``name`` gates on (None: not used), from one split's signals ``o``."""
    return {"FT D_gen": (o["d_gen"], None), "FT M": (None, o["m_ft"]), "FT D+M": (o["d_ft"], o["m_ft"]),
            "FT D_gen+M": (o["d_gen"], o["m_ft"])}[name]


def family_choice(name: str, o: dict, idx: np.ndarray, gc) -> tuple:
    """The parameters of family ``name`` chosen on the ``idx`` scenes of val signals ``o``: R2SE -> (sigma, doubt_min,
    margin_min); FT always -> (lr,); an FT family -> (lr, (sigma, doubt_min, margin_min))."""
    g = o["g"][idx]
    if name == "R2SE":
        return choose_on_val(o["p"][idx], o["s"][idx], g, gc, o["doubt"][idx], o["margin"][idx])
    if name == "FT always":
        return (max(LRS, key=lambda lr: o["ft"][lr]["pdms"][idx].mean()),)
    if name == "R2SE, else FT D+M":
        return chain_choice(o, idx, gc)
    best = None
    fc = replace(gc, sigma_grid=(0.0,))  # no U: sigma 0 (always) or 1 (closed)
    for lr in LRS:
        f = o["ft"][lr]
        d, m = signals(name, f | {"d_gen": o["d_gen"]})
        params = choose_on_val(np.ones(len(g)), f["pdms"][idx], g, fc, None if d is None else d[idx],
                               None if m is None else m[idx])
        score = apply(name, o, idx, (lr, params), gc)[0].mean()
        if best is None or score > best[0] + 1e-12:
            best = (score, (lr, params))
    return best[1]


def apply(name: str, o: dict, idx: np.ndarray, params: tuple, gc) -> tuple[np.ndarray, np.ndarray]:
    """(gated PDMS, use) [n] of family ``name`` with ``params`` on the ``idx`` scenes of one split's signals ``o``."""
    g = o["g"][idx]
    if name == "R2SE":
        use = decide(o["p"][idx], params[0], gc.specialist_when, o["doubt"][idx], params[1], o["margin"][idx],
                     params[2])
        return np.where(use, o["s"][idx], g), use
    if name == "R2SE, else FT D+M":
        r2se, (lr, dmin, mmin) = params
        use_r = apply("R2SE", o, idx, r2se, gc)[1]
        f = o["ft"][lr] if lr is not None else None
        use_f = (~use_r & (f["d_ft"][idx] > dmin) & (f["m_ft"][idx] > mmin)) if f is not None else np.zeros_like(use_r)
        pd = np.where(use_r, o["s"][idx], np.where(use_f, f["pdms"][idx], g) if f is not None else g)
        return pd, use_r | use_f
    f = o["ft"][params[0]]
    if name == "FT always":
        return f["pdms"][idx], np.ones(len(g), dtype=bool)
    d, m = signals(name, f | {"d_gen": o["d_gen"]})
    sigma, dmin, mmin = params[1]
    use = decide(np.ones(len(g)), sigma, "cdf_above", None if d is None else d[idx], dmin,
                 None if m is None else m[idx], mmin)
    return np.where(use, f["pdms"][idx], g), use


def chain_choice(o: dict, idx: np.ndarray, gc) -> tuple:
    """``R2SE, else FT D+M``: R2SE's gate as chosen on these scenes; where it keeps the generalist, the fine-tuned
    plan where D_ft > doubt_min and M_ft > margin_min, (lr, doubt_min, margin_min) over the lrs x (0,
    *doubt_grid) x (0, *margin_grid) chosen by :func:`r2se.expansion.gate.choose_fallback` (the best PDMS of the
    whole chain under ``gate.forget_budget``; R2SE alone wins ties)."""
    r2se = choose_on_val(o["p"][idx], o["s"][idx], o["g"][idx], gc, o["doubt"][idx], o["margin"][idx])
    first, use_r = apply("R2SE", o, idx, r2se, gc)
    cands = {(lr, d, m): ((o["ft"][lr]["d_ft"][idx] > d) & (o["ft"][lr]["m_ft"][idx] > m), o["ft"][lr]["pdms"][idx])
             for lr in LRS for d in (0.0, *gc.doubt_grid) for m in (0.0, *gc.margin_grid)}
    key = choose_fallback(first, use_r, o["g"][idx], cands, gc.forget_budget)
    return r2se, (None, 0.0, 0.0) if key is None else key


def split_signals(ex: Experiments, tail: TailModel, split: str) -> dict:
    o4 = ex.id4_outputs(split)
    o = {"g": ex._pdms(o4["generalist_choice"], split), "s": ex._pdms(o4["specialist_choice"], split),
         "p": tail.cdf(o4["uncertainty"]), "doubt": o4["doubt"], "margin": o4["margin"], "d_gen": o4["generalist_doubt"],
         "ft": {}}
    for lr in LRS:
        rec = ex._finetune_candidate(ex.out / "baseline_ft_rl", "ft_rl", lr, 0.0)  # trained once, then read
        c = rec[f"{split}_choice"]
        o["ft"][lr] = {"pdms": ex._pdms(c, split), "m_ft": rec[f"{split}_margin"], "d_ft": rec[f"{split}_doubt"]}
    return o


def study(run: Path, test: bool) -> dict:
    ex = Experiments(run, progress=True)
    gc = ex.r.cfg.gate
    tail = TailModel.load(run / "calibrate" / f"tail_{gc.tail}.json")
    ov = split_signals(ex, tail, "val")
    n = len(ov["g"])
    every = np.ones(n, dtype=bool)
    res = {"run": str(run), "seed": ex.r.cfg.seed, "val_ID1": ov["g"].mean(), "val_ID4": ov["s"].mean(),
           "val_ft": {f"{lr:g}": (ov["ft"][lr]["pdms"].mean(), float(np.mean(ov["ft"][lr]["pdms"] < ov["g"] - 1e-9)),
                                  np.maximum(ov["ft"][lr]["pdms"], ov["g"]).mean()) for lr in LRS},
           "families": {}}
    if test:
        ot = split_signals(ex, tail, "test")
        res.update(test_tokens=[str(t) for t in ex.test.tokens], test_gen=ot["g"].tolist(), test_spec=ot["s"].tolist())
    for name in FAMILIES:
        params = family_choice(name, ov, every, gc)
        pd, use = apply(name, ov, every, params, gc)
        row = {"params": params, "val_in_sample": pd.mean(), "val_in_sample_forget": float(np.mean(pd < ov["g"] - 1e-9)),
               "val_share": float(use.mean())}
        cf = []
        for rep in range(REPS):
            fold = np.random.default_rng(rep).permutation(n) % 2
            out = np.empty(n)
            for k in (0, 1):
                out[fold != k] = apply(name, ov, fold != k, family_choice(name, ov, fold == k, gc), gc)[0]
            cf.append((out.mean(), np.mean(out < ov["g"] - 1e-9)))
        row["val_cross_fit"], row["val_cross_fit_forget"] = (float(x) for x in np.mean(cf, 0))
        if test:
            pt, ut = apply(name, ot, np.ones(len(ot["g"]), dtype=bool), params, gc)  # the val choice, once on test
            row.update(test_PDMS=pt.mean(), test_forget=float(np.mean(pt < ot["g"] - 1e-9)), test_share=float(ut.mean()),
                       test_per_scene=pt.tolist())
            if name == "FT always":
                res["test_ft_oracle"] = np.maximum(pt, ot["g"]).mean()
        res["families"][name] = row
    return res


def _fmt_params(p) -> str:
    if len(p) == 3:
        return "(sigma, doubt_min, margin_min) = " + ", ".join(f"{x:g}" for x in p)
    if len(p) == 1:
        return f"lr {p[0]:g}"
    if isinstance(p[0], tuple):  # R2SE, else FT
        lr, dm, mm = p[1]
        return (f"R2SE ({', '.join(f'{x:g}' for x in p[0])}), else " +
                ("nothing" if lr is None else f"FT lr {lr:g}, doubt_min {dm:g}, margin_min {mm:g}"))
    return f"lr {p[0]:g}, " + ("closed" if p[1][0] >= 1 else f"doubt_min {p[1][1]:g}, margin_min {p[1][2]:g}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--test", action="store_true", help="also score each family's val choice once on test")
    ap.add_argument("--json")
    ap.add_argument("--lrs", type=float, nargs="+", help=f"fine-tuning lrs to train and choose among (default "
                    f"{' '.join(f'{x:g}' for x in E.FT_LR_GRID)}, r2se experiments' grid)")
    args = ap.parse_args()
    if args.lrs:
        global LRS
        LRS = tuple(args.lrs)
    results = []
    for run in args.runs:
        res = study(run, args.test)
        results.append(res)
        fts = ", ".join(f"lr {k}: {100 * v[0]:.2f} ({100 * v[1]:.1f} %, oracle {100 * v[2]:.2f})"
                        for k, v in res["val_ft"].items())
        print(f"\n{run}: val ID1 {100 * res['val_ID1']:.2f}, ID4 {100 * res['val_ID4']:.2f}; FT always on {fts}",
              flush=True)
        for name, f in res["families"].items():
            t = (f"; test {100 * f['test_PDMS']:.2f} (forget {100 * f['test_forget']:.1f} %, share "
                 f"{100 * f['test_share']:.1f} %)" if args.test else "")
            print(f"  {name:10s} {_fmt_params(f['params'])}: val in-sample {100 * f['val_in_sample']:.2f} "
                  f"({100 * f['val_in_sample_forget']:.1f} %, share {100 * f['val_share']:.1f} %), cross-fitted "
                  f"{100 * f['val_cross_fit']:.2f} ({100 * f['val_cross_fit_forget']:.1f} %){t}", flush=True)
    print(f"\nmeans over {len(results)} runs, val PDMS x100 (forget): ID1 "
          f"{100 * np.mean([r['val_ID1'] for r in results]):.2f}, ID4 {100 * np.mean([r['val_ID4'] for r in results]):.2f}")
    family_table(results, FAMILIES, "R2SE", args.test)
    if args.test:
        order, logs, evaluated = test_logs(args.runs, results)  # the runs' own ID0 too
        gen = np.array([np.asarray(r["test_gen"])[order] for r in results])  # [S, N]
        spec = np.array([np.asarray(r["test_spec"])[order] for r in results])
        fam = {name: np.array([np.asarray(r["families"][name]["test_per_scene"])[order] for r in results])
               for name in FAMILIES}
        fails = gen < 0.5
        same = np.abs(fam["R2SE"] - evaluated["ID0"]).max(1) < 1e-6  # the float32 score cache
        if not same.all():
            print(f"note: the R2SE family differs from evaluate/per_scene.csv's ID0 on "
                  f"{[str(r) for r, ok in zip(args.runs, same) if not ok]} (a gate chosen by older code)")

        print(f"\ntest, paired per scene over {len(results)} runs x {gen.shape[1]} scenes ({len(set(logs))} logs); "
              f"FT oracle - ID1 {100 * np.mean([r['test_ft_oracle'] for r in results]) - 100 * gen.mean():+.2f}; "
              "intervals over scenes | over logs and seeds")
        pairs = [("ID4 - ID1", spec - gen)] + [(f"{n} - ID1", fam[n] - gen) for n in FAMILIES]
        pairs += [(f"{n} - R2SE", fam[n] - fam["R2SE"]) for n in FAMILIES[1:]]
        pairs += [(f"{n} - ID4", fam[n] - spec) for n in FAMILIES if n != "FT always"]
        pairs_table(pairs, logs, fails)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
