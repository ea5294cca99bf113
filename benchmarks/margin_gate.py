"""The gate with the specialist's preference margin M: chosen on val, judged on held-out val halves (and, once, on test).

    .venv/bin/python benchmarks/margin_gate.py runs/default-s0 runs/default-s1 ... [--test] [--json out.json]

For each finished run, the ID4 ensemble plans every **val** scene (``Run.members_outputs``) and four
gate families are chosen on val under the run's ``gate.forget_budget`` by the calibrate stage's own
rule (``r2se.expansion.gate.choose_on_val``: the best val PDMS, ties to the fewest specialist plans),
with the run's tail (``calibrate/tail_<gate.tail>.json``, fitted on the val hard cases):

* ``U``: the paper's gate, P_tail(U) > sigma over ``gate.sigma_grid`` (+ 1.0, the gate closed);
* ``U+D``: and D > doubt_min over (0, ``gate.doubt_grid``) (the default until 2026-12-23);
* ``U+D+M``: and M > margin_min over (0, ``gate.margin_grid``), M = log pi_spec(a_spec) - log
  pi_spec(a_gen) [nats] (r2se.expansion.uncertainty.preference_margin);
* ``M``: M > margin_min alone (sigma 0), or the gate closed.

Each family is judged two ways on val: **in-sample** (chosen and scored on all of val, as the
calibrate stage does) and **cross-fitted** (chosen on one random half of val, scored on the other,
both ways, over 5 random halvings). With ``--test`` the choice on all of val is also scored once on
**test**, with paired per-scene differences against the generalist (ID1) and against ``U+D``,
bootstrap 95 % intervals over scenes and over logs and seeds. Use ``--test`` only on runs whose test
is pre-registered for it (docs/preregistered.md).
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path

import numpy as np

from r2se.config import from_dict
from r2se.eval.stats import paired_bootstrap
from r2se.expansion.gate import choose_on_val, decide
from r2se.expansion.gpd import TailModel
from r2se.report import load_test_pdms
from r2se.run import Run, RunConfig

FAMILIES = ("U", "U+D", "U+D+M", "M")
REPS = 5


def family_config(gc, name: str):
    """The run's gate config restricted to one family."""
    if name == "U":
        return replace(gc, doubt_grid=(), margin_grid=())
    if name == "U+D":
        return replace(gc, margin_grid=())
    if name == "U+D+M":
        return gc
    if name == "M":
        return replace(gc, sigma_grid=(0.0,), doubt_grid=())
    raise ValueError(name)


def choose(o: dict, fit: np.ndarray, cfg, g: np.ndarray, s: np.ndarray) -> tuple[float, float, float]:
    """(sigma, doubt_min, margin_min) of the family ``cfg``, chosen on the ``fit`` scenes of ``o`` (val)."""
    doubt, margin = o.get("doubt"), o.get("margin")
    return choose_on_val(o["p"][fit], s[fit], g[fit], cfg, None if doubt is None else doubt[fit],
                         None if margin is None else margin[fit])


def apply(o: dict, idx: np.ndarray, params: tuple, cfg, g: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gated PDMS, use) [n] on the ``idx`` scenes of ``o`` with the chosen ``params``."""
    sigma, dmin, mmin = params
    doubt, margin = o.get("doubt"), o.get("margin")
    use = decide(o["p"][idx], sigma, cfg.specialist_when, None if doubt is None else doubt[idx], dmin,
                 None if margin is None else margin[idx], mmin)
    return np.where(use, s[idx], g[idx]), use


def study(run_dir: Path, test: bool) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    gc = r.cfg.gate
    tail = TailModel.load(run_dir / "calibrate" / f"tail_{gc.tail}.json")
    ens = r.ensemble("ID4")

    def outputs(split: str):
        o = r.members_outputs(ens, r.features(split))
        o["p"] = tail.cdf(o["uncertainty"])
        sc = r.split_scores(split)
        n = np.arange(len(o["p"]))
        g = sc[n, o["generalist_choice"], 6].astype(np.float64)
        s = sc[n, o["specialist_choice"], 6].astype(np.float64)
        return o, g, s

    ov, gv, sv = outputs("val")
    every = np.ones(len(gv), dtype=bool)
    res = {"run": str(run_dir), "val_ID1": gv.mean(), "val_ID4": sv.mean(), "val_oracle": np.maximum(gv, sv).mean(),
           "val_ID4_forget": float(np.mean(sv < gv - 1e-9)), "families": {}}
    if test:
        ot, gt, st = outputs("test")
        res.update(test_ID1=gt.mean(), test_ID4=st.mean(), test_tokens=[str(t) for t in r.features("test").tokens],
                   test_gen=gt.tolist(), test_spec=st.tolist())
    for name in FAMILIES:
        fc = family_config(gc, name)
        params = choose(ov, every, fc, gv, sv)
        pd, use = apply(ov, every, params, fc, gv, sv)
        row = {"params": params, "val_in_sample": pd.mean(), "val_in_sample_forget": float(np.mean(pd < gv - 1e-9)),
               "val_share": float(use.mean())}
        cf = []
        for rep in range(REPS):
            fold = np.random.default_rng(rep).permutation(len(gv)) % 2
            out = np.empty(len(gv))
            for f in (0, 1):
                out[fold != f] = apply(ov, fold != f, choose(ov, fold == f, fc, gv, sv), fc, gv, sv)[0]
            cf.append((out.mean(), np.mean(out < gv - 1e-9)))
        row["val_cross_fit"], row["val_cross_fit_forget"] = (float(x) for x in np.mean(cf, 0))
        if test:
            pt, ut = apply(ot, np.ones(len(gt), dtype=bool), params, fc, gt, st)  # the val choice, once on test
            row.update(test_PDMS=pt.mean(), test_forget=float(np.mean(pt < gt - 1e-9)), test_share=float(ut.mean()),
                       test_per_scene=pt.tolist())
        res["families"][name] = row
    return res


def family_table(results: list[dict], families: tuple, ref: str, test: bool) -> None:
    """Print the families' val means (in-sample, cross-fitted, cross-fitted minus ``ref`` per run) and, with
    ``test``, their test PDMS and forget rates, one markdown row per family."""
    print(f"| family | in-sample | cross-fitted | cross-fitted - {ref}, per run |" + (" test | test forget |" if test else ""))
    print("|---|---|---|---|" + ("---|---|" if test else ""))
    for name in families:
        fs = [r["families"][name] for r in results]
        diff = [100 * (f["val_cross_fit"] - r["families"][ref]["val_cross_fit"]) for f, r in zip(fs, results)]
        line = (f"| {name} | {100 * np.mean([f['val_in_sample'] for f in fs]):.2f} "
                f"({100 * np.mean([f['val_in_sample_forget'] for f in fs]):.1f} %) | "
                f"{100 * np.mean([f['val_cross_fit'] for f in fs]):.2f} "
                f"({100 * np.mean([f['val_cross_fit_forget'] for f in fs]):.1f} %) | "
                f"{np.mean(diff):+.2f} ({' / '.join(f'{d:+.2f}' for d in diff)}) |")
        if test:
            per_run = " / ".join(f"{100 * f['test_forget']:.1f}" for f in fs)
            line += (f" {100 * np.mean([f['test_PDMS'] for f in fs]):.2f} | "
                     f"{100 * np.mean([f['test_forget'] for f in fs]):.1f} % (per run {per_run}) |")
        print(line)


def test_logs(runs: list[Path], results: list[dict]) -> tuple[np.ndarray, np.ndarray, dict]:
    """(the order that sorts the runs' test scenes by token [N], each sorted scene's log [N], the runs' own
    evaluated PDMS {ID: [S, N]}), checked against evaluate/per_scene.csv."""
    order = np.argsort(results[0]["test_tokens"])
    if any(r["test_tokens"] != results[0]["test_tokens"] for r in results):
        raise SystemExit("paired differences need the same test scenes in every run")
    tokens, _, logs, evaluated = load_test_pdms(runs)  # sorted tokens and their logs, from evaluate/per_scene.csv
    if tokens != [results[0]["test_tokens"][i] for i in order] or not all(logs):
        raise SystemExit(f"{runs[0]}/evaluate/per_scene.csv: its test scenes or log column do not match the "
                         "run's test features; rerun its evaluate stage (r2se run ... --force evaluate)")
    return order, np.array(logs), evaluated


def cell(d: np.ndarray, **kw) -> str:
    """The "mean [lo, hi]" x100 of :func:`r2se.eval.stats.paired_bootstrap` on the differences ``d``."""
    b = paired_bootstrap(d, **kw)
    return f"{100 * b['mean']:+.2f} [{100 * b['lo']:+.2f}, {100 * b['hi']:+.2f}]"


def pairs_table(pairs: list[tuple[str, np.ndarray]], logs: np.ndarray, fails: np.ndarray) -> None:
    """Print one markdown row per (label, per-scene differences [S, N]): intervals over scenes, over logs and
    seeds, on the generalist's failures ``fails`` [S, N], and the per-run means."""
    print("| pair | all scenes | over logs and seeds | on the generalist's failures | per run |")
    print("|---|---|---|---|---|")
    for label, d in pairs:
        per_run = " / ".join(f"{100 * x:+.2f}" for x in d.mean(1))
        print(f"| {label} | {cell(d)} | {cell(d, groups=logs, resample_seeds=True)} | {cell(d, mask=fails)} | "
              f"{per_run} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--test", action="store_true", help="also score each family's val choice once on test")
    ap.add_argument("--json")
    args = ap.parse_args()
    results = []
    for run in args.runs:
        res = study(run, args.test)
        results.append(res)
        print(f"\n{run}: val ID1 {100 * res['val_ID1']:.2f}, ID4 {100 * res['val_ID4']:.2f} "
              f"(forget {100 * res['val_ID4_forget']:.1f} %), oracle {100 * res['val_oracle']:.2f}", flush=True)
        for name, f in res["families"].items():
            t = (f"; test {100 * f['test_PDMS']:.2f} (forget {100 * f['test_forget']:.1f} %)" if args.test else "")
            print(f"  {name:6s} (sigma, doubt_min, margin_min) = {tuple(round(x, 4) for x in f['params'])}: val "
                  f"in-sample {100 * f['val_in_sample']:.2f} ({100 * f['val_in_sample_forget']:.1f} %), cross-fitted "
                  f"{100 * f['val_cross_fit']:.2f} ({100 * f['val_cross_fit_forget']:.1f} %){t}", flush=True)
    print(f"\nmeans over {len(results)} runs, val PDMS x100 (forget): ID1 "
          f"{100 * np.mean([r['val_ID1'] for r in results]):.2f}, ID4 {100 * np.mean([r['val_ID4'] for r in results]):.2f}"
          f", oracle {100 * np.mean([r['val_oracle'] for r in results]):.2f}")
    family_table(results, FAMILIES, "U+D", args.test)
    if args.test:
        order, logs, _ = test_logs(args.runs, results)
        gen = np.array([np.asarray(r["test_gen"])[order] for r in results])  # [S, N]
        spec = np.array([np.asarray(r["test_spec"])[order] for r in results])
        fails = gen < 0.5

        print(f"\ntest, paired per scene over {len(results)} runs x {gen.shape[1]} scenes ({len(set(logs))} logs); "
              "intervals over scenes | over logs and seeds")
        ud = np.array([np.asarray(r["families"]["U+D"]["test_per_scene"])[order] for r in results])
        pairs = [("ID4 - ID1", spec - gen)]
        for name in FAMILIES:
            x = np.array([np.asarray(r["families"][name]["test_per_scene"])[order] for r in results])
            pairs.append((f"{name} - ID1", x - gen))
            pairs.append((f"{name} - ID4", x - spec))
            if name != "U+D":
                pairs.append((f"{name} - U+D", x - ud))
        pairs_table(pairs, logs, fails)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
