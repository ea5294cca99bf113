"""A gate learned on the training scenes the specialist never saw (validation read only).

    .venv/bin/python benchmarks/train_gate.py runs/fresh/default-s5 ... [--json out.json]

Every gate rule so far chose its thresholds on val, which has 613 scenes from at most 15 episodes:
too few to fit more than two thresholds (docs/refinement.md, "A sharper gate?"). The training split
has five times as many scenes and episodes, and most of them are out of the specialist's sample: it was
refined on the RL set alone (hard cases and retrieved clips). On those scenes both plans' PDMS is in
the score cache, so "is the specialist's plan better here?" has a label. (The generalist was
pretrained on them, so it is more often right there than on val: the learned gate is biased toward
the generalist, which the forgetting budget wants anyway.)

Per run: the ten per-scene signals of ``gate_signals.py`` on the train scenes outside the RL set and
on val; a logistic regression for "the specialist's plan scores higher" fitted on the train scenes
where the two plans differ (standardised signals, L2 1.0; never the specialist where they agree).
Two thresholds for it:

* **train**: chosen on those train scenes under the 2 % budget, so val is a clean held-out score;
* **val half**: chosen on one random half of val and scored on the other (5 halvings), as the other
  rules are.

Against, in the same protocol: the calibrate stage's rule (GPD on U, and D, ``gate U + doubt``) and
the logistic regression fitted on val halves (``logistic``). Also the AUROC on val of each score for
"the specialist's plan is better", over the val scenes where the plans differ. Test is never read.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from gate_signals import SIGNALS, choose_threshold, cross_fit, logistic_fit, val_signals
from r2se.eval.stats import auroc
from r2se.config import from_dict
from r2se.run import Run, RunConfig

BUDGET = 0.02


def features(o: dict) -> np.ndarray:
    return np.stack([np.log(o["U"] + 1e-8)] + [o[k].astype(np.float64) for k in SIGNALS[1:]], 1)


def one(run: str) -> dict:
    cfg = from_dict(RunConfig, json.loads((Path(run) / "refine" / "config.json").read_text()))
    r = Run(cfg, Path(run), progress=False)
    rl = np.asarray(r.manifest()["rl_index"], dtype=np.int64)
    n_train = len(r.features("train"))
    ov = val_signals(Path(run))
    keep = np.setdiff1d(np.arange(n_train), rl)
    ot = val_signals(Path(run), "train", keep)
    ft, fv = features(ot), features(ov)
    gt, st_ = ot["pdms_gen"], ot["pdms_spec"]
    gv, sv = ov["pdms_gen"], ov["pdms_spec"]
    ct, cv = ot["gen"] != ot["spec"], ov["gen"] != ov["spec"]
    mu, sd = ft[ct].mean(0), ft[ct].std(0) + 1e-9
    w = logistic_fit((ft[ct] - mu) / sd, (st_ > gt + 1e-9)[ct])

    def score(f: np.ndarray, changed: np.ndarray) -> np.ndarray:
        x = np.c_[(f - mu) / sd, np.ones(len(f))] @ w
        return np.where(changed, x, -1e9)

    xt, xv = score(ft, ct), score(fv, cv)
    t = choose_threshold(xt, gt, st_, BUDGET)
    use = xv > t
    pv = np.where(use, sv, gv)
    res = {"run": run, "train_scenes": int(len(keep)), "train_changed": float(ct.mean()),
           "train_better": float(np.mean(st_ > gt + 1e-9)), "train_worse": float(np.mean(st_ < gt - 1e-9)),
           "val_changed": float(cv.mean()), "val_better": float(np.mean(sv > gv + 1e-9)),
           "val_worse": float(np.mean(sv < gv - 1e-9)),
           "weights": dict(zip(("logU", *SIGNALS[1:], "bias"), map(float, w))),
           "auroc_val": {"learned on train": auroc(xv[cv], (sv > gv + 1e-9)[cv]),
                         "U": auroc(ov["U"][cv], (sv > gv + 1e-9)[cv]),
                         "doubt_spec": auroc(ov["doubt_spec"][cv], (sv > gv + 1e-9)[cv])},
           "auroc_train": auroc(xt[ct], (st_ > gt + 1e-9)[ct]),
           "val": {"generalist": (gv.mean(), 0.0), "always on (ID4)": (sv.mean(), np.mean(sv < gv - 1e-9)),
                   "oracle": (np.maximum(gv, sv).mean(), 0.0),
                   "learned on train, t on train (whole val)": (pv.mean(), np.mean(pv < gv - 1e-9))}}
    res["val"]["share (t on train)"] = (float(use.mean()), 0.0)
    # the threshold on val halves, as the other rules are judged
    o2 = dict(ov)
    o2["learned"] = xv
    rows = []
    for rep in range(5):
        fold = np.random.default_rng(rep).permutation(len(gv)) % 2
        gated = np.empty(len(gv))
        for f in (0, 1):
            fit, ev = fold == f, fold != f
            tt = choose_threshold(xv[fit], gv[fit], sv[fit], BUDGET)
            gated[ev] = np.where(xv[ev] > tt, sv[ev], gv[ev])
        rows.append((gated.mean(), np.mean(gated < gv - 1e-9)))
    res["val"]["learned on train, t on val half"] = tuple(np.mean(rows, 0))
    # the same halves for t on train (a fair comparison with the cross-fitted rules)
    res["val"]["gate U + doubt (calibrate's rule)"] = cross_fit(ov, "gate U + doubt", BUDGET)
    res["val"]["logistic fitted on val half"] = cross_fit(ov, "logistic", BUDGET)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json")
    a = ap.parse_args()
    res = []
    for run in a.runs:
        res.append(one(run))
        r = res[-1]
        print(f"{run}: train {r['train_scenes']} scenes outside the RL set, plans differ on {100 * r['train_changed']:.1f} % "
              f"(better {100 * r['train_better']:.1f} %, worse {100 * r['train_worse']:.1f} %); val differ "
              f"{100 * r['val_changed']:.1f} % (better {100 * r['val_better']:.1f} %, worse {100 * r['val_worse']:.1f} %)",
              flush=True)
        print("  AUROC on val (specialist better, changed scenes): " +
              ", ".join(f"{k} {v:.3f}" for k, v in r["auroc_val"].items()) + f"; on train {r['auroc_train']:.3f}")
    print("\nval PDMS x100 (forget %), 2 % budget")
    print("| rule | " + " | ".join(f"seed {Path(r['run']).name}" for r in res) + " | mean |")
    print("|---" * (len(res) + 2) + "|")
    for k in res[0]["val"]:
        v = [r["val"][k] for r in res]
        print(f"| {k} | " + " | ".join(f"{100 * m:.2f} ({100 * f:.1f})" for m, f in v) +
              f" | {100 * np.mean([x[0] for x in v]):.2f} ({100 * np.mean([x[1] for x in v]):.1f}) |")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()
