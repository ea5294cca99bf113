"""Where the specialist changes a plan, which sub-scores move? And would a safety veto keep the gain?
(validation split only, unless --test)

    .venv/bin/python benchmarks/safety_veto.py runs/default-s0 runs/default-s1 ... [--test] [--json out.json]

Read on seed 0's test split (2026-12-23), the always-on specialist (ID4) was better than the generalist
on 170 scenes, mostly by a little ego progress (EP +0.17 on average), and worse on 35: 17 of those
by less than 0.05 and 17 by 0.5 or more, the large ones nearly all new collisions or TTC failures.
If that holds on val, a gate does not have to tell a fix from a small loss everywhere: it would be
enough to veto the few swaps whose plan the sub-score heads judge unsafe.

Per run, on val (ID4 = the members' mean policy, as in the calibrate stage):

* **Decomposition** of the scenes where ID4's plan differs from the generalist's: better / worse /
  level; the losses by size (< 0.05, 0.05-0.5, >= 0.5); among the large losses, the share where the
  no-collision (NC) or TTC sub-score drops; the total gain and loss, the mean EP change where better
  and the share of the gain with no change of a multiplier (NC, DAC, DDC): the report's
  ``r2se.report.loss_anatomy``.
* **Veto signals**, from the generalist's sub-score head ("gen") or the members' mean ("spec"): the
  predicted change of safety S = NC DAC TTC (sigmoid probabilities) from the generalist's plan to the
  specialist's, and of NC and of TTC alone. Judged by AUROC for "the swap loses >= 0.5" among the
  changed scenes (a veto signal should rank those first).
* **Gates**, cross-fitted as in ``gate_signals.py`` (threshold on one random half of val, scored on the
  other, both ways, 5 splits, under the 2 % forgetting budget): ID4 with a veto alone (specialist where
  dS > t; also without a budget), the calibrate stage's own rule (``gate.json``: GPD tail of U, sigma,
  doubt_min, chosen on the whole of val, so in-sample here) and that rule with the veto on top (the
  veto's threshold cross-fitted; -inf, no veto, is one of the choices); with the oracle gate for
  reference. Also fixed vetoes, set without fitting (FIXED: a predicted drop of 0.5 or 0.25), on ID4
  and on the rule.

``--fit-on-train`` chooses the veto's threshold on the train scenes outside the RL set instead (more
scenes than val, never seen by refinement, but seen by the generalist's pretraining) and scores it on
val. ``--test`` reads the test split instead (for a confirmation registered in docs/preregistered.md
before it is run).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from r2se.adapters.ensemble import ensemble_mean
from r2se.config import from_dict
from r2se.eval.stats import auroc
from r2se.expansion.gate import decide
from r2se.expansion.gpd import TailModel
from r2se.expansion.uncertainty import ensemble_uncertainty, plan_doubt
from r2se.planner.imitation import observation
from r2se.refine.trainer import load_ensemble
from r2se.report import LARGE_LOSS, loss_anatomy
from r2se.run import Run, RunConfig

HEADS = {"NC": 0, "DAC": 1, "TTC": 2, "C": 3, "EP": 4}  # the sub-score head's order
CACHE = {"NC": 0, "DAC": 1, "DDC": 2, "TTC": 3, "EP": 4, "C": 5, "PDMS": 6}  # the score cache's columns
VETOS = ("dS_gen", "dS_spec", "dNC_gen", "dNC_spec", "dTTC_gen", "dTTC_spec")
FIXED = (-0.5, -0.25)  # veto thresholds set without fitting: a predicted drop of a half / a quarter


def signals(run_dir: Path, split: str, outside_rl: bool = False) -> dict[str, np.ndarray]:
    """Per scene of ``split``: both plans, their cached sub-scores, the veto signals and the run's gate inputs.
    ``outside_rl`` (train only): just the train scenes outside the RL set, which refinement never saw."""
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    ens, _ = load_ensemble(r.generalist_path, run_dir / "refine" / "ID4" / "adapters.safetensors")
    fs = r.features(split)
    index = np.arange(len(fs))
    if outside_rl:
        index = np.setdiff1d(index, np.asarray(r.manifest()["rl_index"], dtype=np.int64))
        fs = fs.subset(index)
    rows: dict[str, list] = {k: [] for k in ("gen", "spec", "U", "doubt", *VETOS)}
    with torch.no_grad():
        for a in range(0, len(fs), 128):
            idx = np.arange(a, min(a + 128, len(fs)))
            lp, heads, _ = ens.members(observation(fs, idx))  # [K + 1, B, M]
            b = torch.arange(len(idx))
            g, s = lp[0].argmax(1), ensemble_mean(lp[1:]).argmax(1)
            prob = heads["subscore_logits"].sigmoid()  # [K + 1, B, M, 5]
            by = {"gen": prob[0], "spec": prob[1:].mean(0)}
            for who, p in by.items():
                safe = p[..., HEADS["NC"]] * p[..., HEADS["DAC"]] * p[..., HEADS["TTC"]]  # [B, M]
                rows[f"dS_{who}"].append((safe[b, s] - safe[b, g]).numpy())
                for k in ("NC", "TTC"):
                    rows[f"d{k}_{who}"].append((p[b, s, HEADS[k]] - p[b, g, HEADS[k]]).numpy())
            rows["gen"].append(g.numpy())
            rows["spec"].append(s.numpy())
            rows["U"].append(ensemble_uncertainty(lp[1:].exp()).double().numpy())
            rows["doubt"].append(plan_doubt(heads["subscore_logits"][1:], g).numpy())
    o = {k: np.concatenate(v) for k, v in rows.items()}
    sc, n = r.split_scores(split)[index], np.arange(len(fs))
    o["sub_gen"], o["sub_spec"] = sc[n, o["gen"]].astype(np.float64), sc[n, o["spec"]].astype(np.float64)  # [N, 7]
    gate = json.loads((run_dir / "calibrate" / "gate.json").read_text())
    gc = r.cfg.gate
    o["p_tail"] = TailModel.load(run_dir / "calibrate" / f"tail_{gc.tail}.json").cdf(o["U"])  # the calibrate stage's fit
    o["rule"] = decide(o["p_tail"], gate["sigma"], gc.specialist_when, o["doubt"], gate["doubt_min"])
    return o


def decomposition(o: dict) -> dict:
    """How many plans ID4 changes and how many of those are level, with the report's loss anatomy
    (r2se.report.loss_anatomy: better / worse, losses by size, their safety share, the EP change)."""
    g, s = ({k: o[key][:, c] for k, c in CACHE.items()} for key in ("sub_gen", "sub_spec"))
    a = loss_anatomy(g, s)
    changed = int((o["gen"] != o["spec"]).sum())
    return {"scenes": int(len(o["gen"])), "changed": changed, "level": changed - a["better"] - a["worse"], **a}


def choose_t(x: np.ndarray, base: np.ndarray, g: np.ndarray, s: np.ndarray, budget: float | None) -> float:
    """Veto threshold t (specialist where base and x > t) of best PDMS forgetting <= budget (None: any);
    -inf vetoes nothing, +inf closes the gate."""
    best = (g.mean(), np.inf)
    for t in [-np.inf, *np.unique(np.quantile(x, np.linspace(0, 1, 41)))]:
        pd = np.where(base & (x > t), s, g)
        if budget is None or np.mean(pd < g - 1e-9) <= budget:
            best = max(best, (pd.mean(), t))
    return best[1]


def cross_fit(x: np.ndarray, base: np.ndarray, g: np.ndarray, s: np.ndarray, budget: float | None = 0.02,
              reps: int = 5) -> tuple[float, float]:
    res = []
    for rep in range(reps):
        half = np.random.default_rng(rep).permutation(len(g)) < len(g) // 2
        pd = np.empty(len(g))
        for fit in (half, ~half):
            t = choose_t(x[fit], base[fit], g[fit], s[fit], budget)
            use = base[~fit] & (x[~fit] > t)
            pd[~fit] = np.where(use, s[~fit], g[~fit])
        res.append((pd.mean(), np.mean(pd < g - 1e-9)))
    return float(np.mean([a for a, _ in res])), float(np.mean([b for _, b in res]))


def one(run: str, split: str) -> dict:
    o = signals(Path(run), split)
    g, s = o["sub_gen"][:, CACHE["PDMS"]], o["sub_spec"][:, CACHE["PDMS"]]
    d, changed = s - g, o["gen"] != o["spec"]
    out = {"run": run, "split": split, "decomposition": decomposition(o),
           "auroc_big_loss": {k: auroc(-o[k][changed], (d <= -LARGE_LOSS)[changed]) for k in VETOS},
           "auroc_better": {k: auroc(o[k][changed], (d > 1e-9)[changed]) for k in VETOS}}
    rule = o["rule"]
    always = np.ones(len(g), bool)
    gates = {"generalist": (g.mean(), 0.0), "ID4": (s.mean(), float(np.mean(s < g - 1e-9))),
             "oracle": (np.maximum(g, s).mean(), 0.0),
             "rule (as calibrated)": (np.where(rule, s, g).mean(), float(np.mean(np.where(rule, s, g) < g - 1e-9)))}
    for k in VETOS:
        gates[f"ID4 + veto {k}"] = cross_fit(o[k], always, g, s)
        gates[f"rule + veto {k}"] = cross_fit(o[k], rule, g, s)
        gates[f"ID4 + veto {k}, no budget"] = cross_fit(o[k], always, g, s, None)
    for k in ("dS_gen", "dNC_gen", "dTTC_gen"):
        for t in FIXED:
            for name, base in (("ID4", always), ("rule", rule)):
                pd = np.where(base & (o[k] > t), s, g)
                gates[f"{name} + veto {k} < {t:g} (fixed)"] = (pd.mean(), float(np.mean(pd < g - 1e-9)))
    out["gates"] = {k: {"PDMS": round(100 * v[0], 2), "forget": round(100 * v[1], 2)} for k, v in gates.items()}
    return out


def fit_on_train(run: str) -> dict:
    """The veto's threshold chosen on the train scenes outside the RL set (2 % budget, and none), scored on val."""
    ot, ov = signals(Path(run), "train", outside_rl=True), signals(Path(run), "val")
    out = {"run": run, "train_scenes": int(len(ot["gen"])),
           "train_large_losses": decomposition(ot)["loss_large"], "val_large_losses": decomposition(ov)["loss_large"]}
    gt, st_ = ot["sub_gen"][:, CACHE["PDMS"]], ot["sub_spec"][:, CACHE["PDMS"]]
    gv, sv = ov["sub_gen"][:, CACHE["PDMS"]], ov["sub_spec"][:, CACHE["PDMS"]]
    rows = {"rule": (np.where(ov["rule"], sv, gv).mean(), float(np.mean(np.where(ov["rule"], sv, gv) < gv - 1e-9)))}
    for k in VETOS:
        for budget in (0.02, None):
            for name in ("ID4", "rule"):
                bt = np.ones(len(gt), bool) if name == "ID4" else ot["rule"]
                bv = np.ones(len(gv), bool) if name == "ID4" else ov["rule"]
                t = choose_t(ot[k], bt, gt, st_, budget)
                pd = np.where(bv & (ov[k] > t), sv, gv)
                rows[f"{name} + veto {k} ({'2 %' if budget else 'no budget'})"] = (pd.mean(), float(np.mean(pd < gv - 1e-9)))
    out["val_gates"] = {k: {"PDMS": round(100 * v[0], 2), "forget": round(100 * v[1], 2)} for k, v in rows.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--test", action="store_true", help="read the test split instead of val")
    ap.add_argument("--fit-on-train", action="store_true",
                    help="choose the veto's threshold on the train scenes outside the RL set and score it on val")
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    if args.fit_on_train:
        res = [fit_on_train(r) for r in args.runs]
        for r in res:
            print(json.dumps({k: v for k, v in r.items() if k != "val_gates"}))
        print("\nval, threshold from train (PDMS x100, forget %), mean over runs:")
        for k in res[0]["val_gates"]:
            print(f"  {k:40s} {np.mean([r['val_gates'][k]['PDMS'] for r in res]):6.2f}  "
                  f"{np.mean([r['val_gates'][k]['forget'] for r in res]):4.1f} %   per run "
                  + " / ".join(f"{r['val_gates'][k]['PDMS']:.2f}" for r in res))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2))
        return
    res = [one(r, "test" if args.test else "val") for r in args.runs]
    for r in res:
        print(json.dumps(r))
    keys = list(res[0]["gates"])
    print("\nmean over runs (PDMS x100, forget %):")
    for k in keys:
        print(f"  {k:38s} {np.mean([r['gates'][k]['PDMS'] for r in res]):6.2f}  "
              f"{np.mean([r['gates'][k]['forget'] for r in res]):4.1f} %")
    for k in VETOS:
        print(f"  AUROC {k:10s} big loss {np.nanmean([r['auroc_big_loss'][k] for r in res]):.3f}  "
              f"better {np.nanmean([r['auroc_better'][k] for r in res]):.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
