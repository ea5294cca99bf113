"""Refinement settings compared on the *validation* split (never the test split), from a finished run.

    .venv/bin/python benchmarks/refine_sweep.py runs/default-s0 --set refine.objective=dense --set mine.eps_percent=5 [--name NAME]
    .venv/bin/python benchmarks/refine_sweep.py --table BASE runs/default-s0 runs/default-s1 ...   # a table over runs

Re-mines the run's training split with the given ``mine.*`` overrides, re-refines the ID4
specialist of the run's generalist with the ``refine.*`` overrides (into <run>/sweep/<name>/), and
scores the generalist (ID1), the specialist always on (ID4) and the per-scene oracle gate on the
val split, from the val score cache (every vocabulary candidate scored once by the PDM scorer).
Prints and appends one JSON line to <run>/sweep/results.jsonl.

The gate (ID0) is judged on val without scoring it in-sample: the GPD is fitted on the val hard
cases' U as the calibrate stage does, and sigma is chosen on one half of val (random, seeded) and
scored on the other, both ways ("2-fold cross-fit"), for each forgetting budget (none, 5 %, 2 %).
This gate is U alone (the paper's; its tables in docs/refinement.md were made so); the doubt
condition is judged by benchmarks/gate_signals.py.

``--heldout`` also judges the calibrate stage's own gate (U, D and M, chosen on the whole of val under
``gate.forget_budget``) on the held-out sample (``data/<preset>-heldout``, disjoint from train, val and test):
the generalist's and the specialist's plans there are scored, and the result gets ``heldout_ID1``,
``heldout_ID4``, ``heldout_ID0``, ``heldout_forget`` and the per-scene ``heldout_ID0_per_scene``.
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from r2se.config import MineConfig, RefineConfig, apply_overrides, from_dict, to_dict
from r2se.expansion.gate import choose_on_val, decide
from r2se.expansion.gpd import fit_tail
from r2se.mining.hard_cases import rl_set
from r2se.refine.trainer import load_ensemble, refine
from r2se.run import Run, RunConfig


def heldout(r: Run, ens, tail, p_val: np.ndarray, s: np.ndarray, g: np.ndarray, o: dict) -> dict:
    """The calibrate stage's gate (U, D, M under the budget), chosen on all of val (``p_val``, ``s``, ``g``: the
    tail's CDF of U, the specialist's and the generalist's val PDMS [N]; ``o``: the members' val outputs) and
    applied to the held-out sample."""
    from r2se import pipeline
    from r2se.eval.online import score_choices
    from r2se.expansion.gate import forget_rate

    d, derived, why = r.heldout_dir()
    if d is None:
        raise SystemExit(f"--heldout: no held-out sample ({why})")
    gc = r.cfg.gate
    sigma, dmin, mmin = choose_on_val(p_val, s, g, gc, o.get("doubt"), o.get("margin"))
    fh = pipeline.features(d, "val", r.cfg.pretrain.sensor_seed, workers=r.workers, progress=False, derived=derived)
    oh = r.members_outputs(ens, fh)
    sc = score_choices(d, "val", fh.tokens, r.vocab().poses, np.stack([oh["generalist_choice"],
                       oh["specialist_choice"]], 1), workers=r.workers, progress=False)[..., 6].astype(np.float64)
    use = decide(tail.cdf(oh["uncertainty"]), sigma, gc.specialist_when, oh.get("doubt"), dmin, oh.get("margin"), mmin)
    id0 = np.where(use, sc[:, 1], sc[:, 0])
    return {"heldout_gate": [sigma, dmin, mmin], "heldout_ID1": float(sc[:, 0].mean()),
            "heldout_ID4": float(sc[:, 1].mean()), "heldout_ID0": float(id0.mean()),
            "heldout_forget": forget_rate(id0, sc[:, 0]), "heldout_share": float(use.mean()),
            "heldout_ID0_per_scene": [round(float(x), 6) for x in id0]}


def table(base: str, runs: list[str]) -> None:
    """Each setting's means over ``runs`` (the last line of each name in ``<run>/sweep/results.jsonl``), and with
    ``--heldout`` results its paired per-scene difference to the setting ``base`` on the held-out sample, with
    bootstrap 95 % intervals over scenes and over scenes and runs (``r2se.eval.stats.paired_bootstrap``)."""
    from margin_gate import cell  # this folder is on sys.path

    per_run = []
    for run in runs:
        rows = {}
        for line in (Path(run) / "sweep" / "results.jsonl").read_text().splitlines():
            rec = json.loads(line)
            rows[rec["name"]] = rec  # the last line of a name wins
        per_run.append(rows)
    names = [n for n in per_run[0] if all(n in r for r in per_run)]
    if base not in names:
        raise SystemExit(f"--table: no setting {base!r} in every run (have {', '.join(names)})")
    held = all("heldout_ID0_per_scene" in r[n] for r in per_run for n in names)
    print(f"{len(runs)} runs; PDMS x100, means over runs" + ("; the last column per held-out scene" if held else ""))
    print("| setting | val ID1 / ID4 / oracle | val forget ID4 | held-out ID1 / ID4 / ID0 (forget) | refine s |"
          + (f" ID0 - {base}, held-out scenes | over scenes and runs |" if held else ""))
    print("|---|---|---|---|---|" + ("---|---|" if held else ""))
    for n in names:
        rs = [r[n] for r in per_run]
        m = {k: 100 * np.mean([x[k] for x in rs]) for k in ("val_ID1", "val_ID4", "val_oracle", "forget_rate")}
        line = (f"| {n} | {m['val_ID1']:.2f} / {m['val_ID4']:.2f} / {m['val_oracle']:.2f} | "
                f"{m['forget_rate']:.2f} % | ")
        if held:
            h = {k: 100 * np.mean([x[k] for x in rs]) for k in ("heldout_ID1", "heldout_ID4", "heldout_ID0",
                                                                  "heldout_forget")}
            line += (f"{h['heldout_ID1']:.2f} / {h['heldout_ID4']:.2f} / {h['heldout_ID0']:.2f} "
                     f"({h['heldout_forget']:.2f} %) | ")
        else:
            line += "| "
        line += f"{np.mean([x['refine_seconds'] for x in rs]):.0f} |"
        if held:
            dd = np.array([r[n]["heldout_ID0_per_scene"] for r in per_run]) - np.array(
                [r[base]["heldout_ID0_per_scene"] for r in per_run])
            line += f" {cell(dd)} | {cell(dd, resample_seeds=True)} |"
        print(line)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", nargs="?")
    ap.add_argument("--table", nargs="+", metavar=("BASE", "RUN"),
                    help="print a table of the settings already swept on the given runs, against setting BASE")
    ap.add_argument("--set", action="append", default=[], help="mine.FIELD=VALUE or refine.FIELD=VALUE")
    ap.add_argument("--name")
    ap.add_argument("--heldout", action="store_true", help="also judge the default gate on the held-out sample")
    args = ap.parse_args()
    if args.table:
        if len(args.table) < 2:
            ap.error("--table BASE RUN [RUN ...]")
        return table(args.table[0], args.table[1:])
    if not args.run:
        ap.error("a run folder is needed (or --table)")
    run_dir = Path(args.run)
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    base = {"mine": to_dict(cfg.mine), "refine": to_dict(cfg.refine)}
    over = apply_overrides(base, args.set)
    cfg = replace(cfg, mine=from_dict(MineConfig, over["mine"]), refine=from_dict(RefineConfig, over["refine"]))
    r = Run(cfg, run_dir, progress=False)
    name = args.name or ("_".join(s.replace("=", "") for s in args.set) or "default")
    out = run_dir / "sweep" / name
    fs = r.features("train")
    d = r.difficulty("train")
    hard = d["hard"]
    mc = r.cfg.mine
    rl = rl_set(hard, fs.episode, fs.frame, fs.family, mc.clip_halfwidth, mc.n_normal_clips, mc.retrieval, mc.seed)
    t0 = time.perf_counter()
    refine(r.cfg.refine, r.generalist_path, fs, rl["index"], r.train_scores(), out, progress=False,
           tensorboard=False, hard_index=hard)
    seconds = time.perf_counter() - t0
    ens, meta = load_ensemble(r.generalist_path, out / "adapters.safetensors")
    val = r.features("val")
    o = r.members_outputs(ens, val)
    sv = r.split_scores("val")
    n = np.arange(len(val))
    g, s = sv[n, o["generalist_choice"], 6], sv[n, o["specialist_choice"], 6]
    fail = g < 0.5
    last = meta["history"][-1]
    gc = r.cfg.gate
    tail = fit_tail(o["uncertainty"][r.difficulty("val")["hard"]], gc.tail, gc.u0)
    p = tail.cdf(o["uncertainty"])
    fold = np.random.default_rng(0).permutation(len(val)) % 2  # two halves of val
    gate_cv = {}
    for budget in (None, 0.05, 0.02):
        gated = np.empty(len(val))
        for f in (0, 1):
            fit, ev = fold == f, fold != f
            sigma, _, _ = choose_on_val(p[fit], s[fit], g[fit], replace(gc, forget_budget=budget))  # U alone
            gated[ev] = np.where(decide(p[ev], sigma, gc.specialist_when), s[ev], g[ev])
        gate_cv["none" if budget is None else f"{budget:g}"] = {
            "val_ID0": float(gated.mean()), "forget_rate": float(np.mean(gated < g - 1e-9)),
            "fixed": int((fail & (gated >= 0.5)).sum())}
    held = heldout(r, ens, tail, p, s, g, o) if args.heldout else {}
    # in sample: the mined training hard cases the adapters were fitted on (is the specialist fitting them?)
    oh = r.members_outputs(ens, fs.subset(np.asarray(hard)))
    st, nh = r.train_scores(), np.arange(len(hard))
    gh, shh = st[hard, :, 6][nh, oh["generalist_choice"]], st[hard, :, 6][nh, oh["specialist_choice"]]
    res = {"name": name, "overrides": args.set, "hard": int(len(hard)), "rl": int(len(rl["index"])),
           "hard_train_pdms": float(d["F_plan"][hard].mean()), "hard_ceiling": float(d["ceiling"][hard].mean()),
           "hard_train_ID4": float(shh.mean()), "hard_train_fixed": int(((gh < 0.5) & (shh >= 0.5)).sum()),
           "hard_train_failures": int((gh < 0.5).sum()),
           "val_ID1": float(g.mean()), "val_ID4": float(s.mean()), "val_oracle": float(np.maximum(g, s).mean()),
           "val_fail_ID1": float(g[fail].mean()), "val_fail_ID4": float(s[fail].mean()),
           "fixed": int((fail & (s >= 0.5)).sum()), "of_failures": int(fail.sum()),
           "broken": int(((g >= 0.5) & (s < 0.5)).sum()),
           "forget_rate": float(np.mean(s < g - 1e-9)), "improve_rate": float(np.mean(s > g + 1e-9)),
           "changed_share": float(np.mean(o["generalist_choice"] != o["specialist_choice"])),
           "u_val_mean": float(o["uncertainty"].mean()), "u_val_failures": float(o["uncertainty"][fail].mean()),
           "gradnorms_last_epoch": {k: v for k, v in last.items() if k.startswith("gradnorm_")},
           "gate_cv": gate_cv, "refine_seconds": round(seconds, 1), **held}
    print(json.dumps(res))
    with open(run_dir / "sweep" / "results.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")


if __name__ == "__main__":
    main()
