"""Choosing between two specialists on a larger held-out sample: R2SE's gated LoRA ensemble (ID0) against the
full fine-tuned specialist behind its own preference margin (``FT M``).

    .venv/bin/r2se data build --preset default-heldout          # once: about 1,800 further val scenes
    .venv/bin/python benchmarks/heldout_choice.py runs/default-s0 ... [--test] [--lrs 5e-5] [--json out.json]

On test, FT behind M_ft beat R2SE ID0 on all seven seeds 12-18, but val (613 scenes, 15 episodes) ranked
them the other way on most seeds (docs/refinement.md, "A second specialist behind the margin"). Either val
is too small to tell them apart or test's 1,183 scenes happen to favour the fine-tuned model. This asks a
sample that is neither: ``data/default-heldout``, 9 further episodes per family drawn from the val split's
own seed stream (val episodes 3..11; the benchmark's train, val and test are untouched).

Each system keeps the settings its run chose on val (R2SE: the calibrate stage's sigma, doubt_min and
margin_min; FT M: lr and margin_min by ``benchmarks/ft_margin_gate.py``'s rule), and is then scored once on
the held-out sample: PDMS, forget rate against the generalist, share of specialist plans, and the paired
per-scene difference FT M - R2SE with bootstrap 95 % intervals over scenes and over episodes (logs) and
seeds. The held-out rule that picks a system per run: FT M when its held-out PDMS is higher and its held-out
forget rate is within ``gate.forget_budget``, R2SE otherwise. ``--test`` also scores the picked system on
test (only on runs whose test is pre-registered for it: docs/preregistered.md).

Since 2026-12-24 ``r2se run`` does this itself for new runs, at one lr (5e-5): its finetune stage trains the
fine-tuned model and its calibrate stage picks on ``data/default-heldout`` (``calibrate/specialist.json``,
docs/pipeline.md). This script stays for the study: it lets FT M choose its lr on val among the grid points a
run holds, and it reports both systems with intervals.

Each run's FT M choice (lr, margin_min) and its held-out scores are kept in
``<run>/experiments/ft_margin_gate.json``; ``r2se closedloop --run <run>`` then drives it as ``ft_margin``.
The fine-tuned weights are kept in ``<run>/experiments/baseline_ft_rl/lr<lr>_lambda0.safetensors``
(trained once, about 2.5 min per run on 2 cores, when a grid point made before 2026-12-24 has none); a
retrained model is checked against its cached val plans.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se import pipeline
from r2se.expansion.gate import forget_rate, pick_system
from r2se.expansion.gpd import TailModel
from r2se import experiments as E
from r2se.experiments import Experiments

import ft_margin_gate as F  # this folder is on sys.path
from margin_gate import cell, test_logs

HELDOUT = Path("data/default-heldout")
SYSTEMS = ("R2SE", "FT M", "R2SE, else FT D+M", "FT always")


def heldout_signals(ex: Experiments, tail: TailModel, data: Path, lrs: tuple) -> dict:
    """One run's signals on the held-out sample, as ``ft_margin_gate.split_signals`` gives them on val: ID1 / ID4
    PDMS, P_tail(U), D, M, D_gen, and per fine-tuning lr its PDMS, M_ft and D_ft [N]; plus "episode" [N]."""
    fs = pipeline.features(data, "val", ex.r.cfg.pretrain.sensor_seed, workers=ex.r.workers, progress=True,
                           derived=data / "derived")
    sc = pipeline.score_cache(data, ex.r.vocab(), "val", fs.tokens, workers=ex.r.workers, progress=True,
                              derived=data / "derived")
    n = np.arange(len(fs))

    def pd(c):
        return sc[n, c, 6].astype(np.float64)

    o4 = ex.r.members_outputs(ex.r.ensemble("ID4"), fs)
    o = {"g": pd(o4["generalist_choice"]), "s": pd(o4["specialist_choice"]), "p": tail.cdf(o4["uncertainty"]),
         "doubt": o4["doubt"], "margin": o4["margin"], "d_gen": o4["generalist_doubt"], "ft": {},
         "episode": np.asarray(fs.episode), "tokens": [str(t) for t in fs.tokens]}
    for lr in lrs:
        planner = ex.finetuned_planner("ft_rl", lr)
        rec = ex._finetune_candidate(ex.out / "baseline_ft_rl", "ft_rl", lr, 0.0)  # cached val plans
        same = float(np.mean(ex._plans(planner, ex.val)["choice"] == rec["val_choice"]))
        if same < 1.0:
            print(f"  note: lr {lr:g}: the kept model reproduces {100 * same:.2f} % of its cached val plans")
        p = ex._plans(planner, fs, o4["generalist_choice"])
        o["ft"][lr] = {"pdms": pd(p["choice"]), "m_ft": p["margin"], "d_ft": p["doubt"], "val_same": same}
    return o


def cached_lrs(run: Path) -> tuple:
    """The fine-tuning lrs whose grid point ``run`` holds (``r2se experiments``' grid when it holds none)."""
    have = [lr for lr in E.FT_LR_GRID if (run / "experiments" / "baseline_ft_rl" / f"lr{lr:g}_lambda0.npz").exists()]
    return tuple(have) or E.FT_LR_GRID


def study(run: Path, data: Path, lrs: tuple | None, test: bool) -> dict:
    F.LRS = lrs or cached_lrs(run)  # the lrs FT M chooses among on val
    ex = Experiments(run, progress=True)
    gc = ex.r.cfg.gate
    tail = TailModel.load(run / "calibrate" / f"tail_{gc.tail}.json")
    ov = F.split_signals(ex, tail, "val")
    every = np.ones(len(ov["g"]), dtype=bool)
    params = {name: F.family_choice(name, ov, every, gc) for name in SYSTEMS}  # each chosen on val, as before

    def lr_of(name):
        p = params[name]
        return None if name == "R2SE" else p[1][0] if name.startswith("R2SE,") else p[0]

    need = [lr_of("FT M")]  # one fine-tuned model per run: FT M's; a system whose val lr differs is skipped
    oh = heldout_signals(ex, tail, data, tuple(need))
    ot = F.split_signals(ex, tail, "test") if test else None
    res = {"run": str(run), "seed": ex.r.cfg.seed, "lrs": list(F.LRS), "budget": gc.forget_budget,
           "heldout_ID1": oh["g"].mean(),
           "heldout_ID4": oh["s"].mean(), "heldout_tokens": oh["tokens"], "heldout_gen": oh["g"].tolist(),
           "heldout_episode": oh["episode"].tolist(), "trained_lrs": need, "systems": {},
           "val_same": {f"{lr:g}": oh["ft"][lr]["val_same"] for lr in need}}
    if test:
        res.update(test_tokens=[str(t) for t in ex.test.tokens], test_gen=ot["g"].tolist())
    for name in SYSTEMS:
        lr = lr_of(name)
        if lr is not None and lr not in oh["ft"]:
            res["systems"][name] = {"params": params[name], "skipped": f"its val lr {lr:g} is not FT M's"}
            continue
        ph, uh = F.apply(name, oh, np.ones(len(oh["g"]), dtype=bool), params[name], gc)
        pv = F.apply(name, ov, every, params[name], gc)[0]
        row = {"params": params[name], "val_PDMS": pv.mean(), "heldout_PDMS": ph.mean(),
               "heldout_forget": forget_rate(ph, oh["g"]), "heldout_share": float(uh.mean()),
               "heldout_per_scene": ph.tolist()}
        if test:
            pt = F.apply(name, ot, np.ones(len(ot["g"]), dtype=bool), params[name], gc)[0]
            row.update(test_PDMS=pt.mean(), test_forget=forget_rate(pt, ot["g"]),
                       test_per_scene=pt.tolist())
        res["systems"][name] = row
    s = res["systems"]
    pick_ft = pick_system(np.asarray(s["R2SE"]["heldout_per_scene"]), np.asarray(s["FT M"]["heldout_per_scene"]), oh["g"],
                          gc.forget_budget)  # the rule r2se run's calibrate stage applies
    res["pick"] = "FT M" if pick_ft else "R2SE"
    lr, (sigma, _, mmin) = params["FT M"]
    ex.write_ft_margin_gate(lr, mmin, closed=sigma >= 1, extra={"val_PDMS": s["FT M"]["val_PDMS"], "heldout": {
        "data": str(data), "scenes": len(oh["g"]), "PDMS": s["FT M"]["heldout_PDMS"],
        "forget": s["FT M"]["heldout_forget"], "R2SE_PDMS": s["R2SE"]["heldout_PDMS"],
        "ID1_PDMS": res["heldout_ID1"], "pick": res["pick"]}})  # closed loop's ft_margin planner reads it
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--heldout", type=Path, default=HELDOUT, help=f"the held-out benchmark (default {HELDOUT}; "
                    "build it with r2se data build --preset default-heldout)")
    ap.add_argument("--lrs", type=float, nargs="+", help="fine-tuning lrs FT M chooses among on val (default: "
                    "those each run's experiments/baseline_ft_rl holds, else r2se experiments' grid)")
    ap.add_argument("--test", action="store_true", help="also score each system and the held-out pick on test")
    ap.add_argument("--json")
    args = ap.parse_args()
    if not (args.heldout / "manifest.json").exists():
        raise SystemExit(f"{args.heldout}/manifest.json: no held-out benchmark; build it with "
                         f"`r2se data build --preset default-heldout --out {args.heldout}`")
    results = []
    for run in args.runs:
        r = study(run, args.heldout, tuple(args.lrs) if args.lrs else None, args.test)
        results.append(r)
        print(f"\n{run} (seed {r['seed']}): held-out ID1 {100 * r['heldout_ID1']:.2f}, ID4 {100 * r['heldout_ID4']:.2f}; "
              f"pick {r['pick']}", flush=True)
        for name, f in r["systems"].items():
            if "skipped" in f:
                print(f"  {name}: skipped ({f['skipped']})")
                continue
            t = f"; test {100 * f['test_PDMS']:.2f} ({100 * f['test_forget']:.1f} %)" if args.test else ""
            print(f"  {name:18s} {F._fmt_params(f['params'])}: val {100 * f['val_PDMS']:.2f}, held-out "
                  f"{100 * f['heldout_PDMS']:.2f} (forget {100 * f['heldout_forget']:.1f} %, share "
                  f"{100 * f['heldout_share']:.1f} %){t}", flush=True)
        if args.json:  # after each run, so a long study's finished runs are on disk
            Path(args.json).write_text(json.dumps(results, indent=1, default=float))

    tok = results[0]["heldout_tokens"]
    if any(r["heldout_tokens"] != tok for r in results):
        raise SystemExit("paired differences need the same held-out scenes in every run")
    gen = np.array([r["heldout_gen"] for r in results])  # [S, N]
    logs = np.array([str(e) for e in results[0]["heldout_episode"]])  # an episode is the benchmark's log
    print(f"\nheld-out, {len(results)} runs x {gen.shape[1]} scenes ({len(set(logs))} episodes); PDMS x100; "
          "intervals over scenes | over episodes and seeds")
    print("| system | held-out PDMS | forget | minus ID1 | minus R2SE ID0 | over episodes and seeds | per run |")
    print("|---|---|---|---|---|---|---|")
    ok = [n for n in SYSTEMS if all("skipped" not in r["systems"][n] for r in results)]
    ref = np.array([r["systems"]["R2SE"]["heldout_per_scene"] for r in results])
    for name in ok:
        p = np.array([r["systems"][name]["heldout_per_scene"] for r in results])
        fg = np.mean([r["systems"][name]["heldout_forget"] for r in results])
        d = p - (gen if name == "R2SE" else ref)  # R2SE itself: against the generalist
        print(f"| {name} | {100 * p.mean():.2f} | {100 * fg:.1f} % | {cell(p - gen)} | "
              f"{'' if name == 'R2SE' else cell(d)} | {cell(d, groups=logs, resample_seeds=True)} | "
              f"{' / '.join(f'{100 * x:+.2f}' for x in d.mean(1))} |")
    print("\nheld-out picks: " + ", ".join(f"seed {r['seed']}: {r['pick']}" for r in results))
    if args.test:
        order, tlogs, _ = test_logs(args.runs, [{"test_tokens": r["test_tokens"]} for r in results])
        tg = np.array([np.asarray(r["test_gen"])[order] for r in results])
        tp = {n: np.array([np.asarray(r["systems"][n]["test_per_scene"])[order] for r in results]) for n in ok}
        picked = np.array([tp[r["pick"]][i] for i, r in enumerate(results)])
        print(f"\ntest, {len(results)} runs x {tg.shape[1]} scenes; the held-out pick: {100 * picked.mean():.2f} "
              f"(forget {100 * np.mean(picked < tg - 1e-9):.1f} %); intervals over scenes | over logs and seeds")
        for label, d in (("pick - ID1", picked - tg), ("pick - R2SE ID0", picked - tp["R2SE"]),
                         ("FT M - R2SE ID0", tp["FT M"] - tp["R2SE"])):
            print(f"  {label}: {cell(d)} | {cell(d, groups=tlogs, resample_seeds=True)}; per run "
                  f"{' / '.join(f'{100 * x:+.2f}' for x in d.mean(1))}")


if __name__ == "__main__":
    main()
