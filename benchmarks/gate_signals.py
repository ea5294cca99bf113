"""Is there a sharper per-scene gate signal than the ensemble disagreement U? (validation split only)

    .venv/bin/python benchmarks/gate_signals.py runs/default-s0 runs/default-s1 ... [--json out.json]

For each finished run, the ID4 ensemble plans every **val** scene and these per-scene signals are
computed (larger = "let the specialist plan"):

* ``U``: the ensemble disagreement (Eq. 17), what the gate uses;
* ``margin_spec``: log pi_spec(a_spec) - log pi_spec(a_gen), the specialist's preference for its plan
  over the generalist's (pi_spec the members' mean policy; a_spec, a_gen the two choices);
* ``margin_gen``: log pi_gen(a_spec) - log pi_gen(a_gen), the generalist's view of the same swap;
* ``pred_spec`` / ``pred_gen``: the predicted PDMS of a_spec minus that of a_gen, from the specialist's
  (members' mean) or the generalist's sub-score head, NC DAC (5 TTC + 2 C + 5 EP) / 12;
* ``doubt_spec`` / ``doubt_gen``: 1 - the predicted PDMS of the generalist's own plan a_gen, by the
  specialist's or the generalist's sub-score head (a failure detector: large where the plan looks bad);
* ``agree``: the share of the K members whose own choice is a_spec;
* ``entropy_gen``: the generalist's policy entropy; ``disp_end``: the distance (m) between the two
  plans' final poses;
* ``logistic``: a logistic regression on all of the above (log U), fitted on one half;
* ``U&doubt_spec``, ``U&doubt_gen``: the AND gate of U and a doubt signal, both thresholds chosen
  together on one half;
* ``gate U`` and ``gate U + doubt``: the calibrate stage's own rule (GPD on the val hard cases' U,
  sigma over ``gate.sigma_grid`` plus the closed gate), without and with ``gate.doubt_grid`` = DOUBT_GRID.
* ``gate U + doubt, margin m``: the same, but a doubt_min > 0 is kept only if its gated PDMS on the fit
  half beats U alone's choice by more than m (x100 PDMS); otherwise U alone's choice is used.
  ``--gates-only`` computes only these rules.

Each signal is judged by its AUROC for "the specialist's plan scores higher" among the scenes where
the two plans differ, by its AUROC for "the generalist fails" (PDMS < 0.5) over all scenes, and as a gate: the threshold is chosen on one random half of val (best PDMS,
optionally under a 2 % forgetting budget), scored on the other half, both ways, over 5 random
splits ("cross-fitted"). Test is never read.
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

from r2se.adapters.ensemble import ensemble_mean
from r2se.config import GateConfig, from_dict
from r2se.eval.stats import auroc
from r2se.expansion.gate import choose_on_val, decide
from r2se.expansion.gpd import fit_tail
from r2se.expansion.uncertainty import ensemble_uncertainty, plan_doubt, predicted_pdms
from r2se.planner.imitation import observation
from r2se.refine.trainer import load_ensemble
from r2se.run import Run, RunConfig

SIGNALS = ("U", "margin_spec", "margin_gen", "pred_spec", "pred_gen", "doubt_spec", "doubt_gen", "agree", "entropy_gen",
           "disp_end")
BUDGETS = (None, 0.02)
DOUBT_GRID = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)  # the grid gate.doubt_grid is judged with


def val_signals(run_dir: Path, split: str = "val", index: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The signals above and both plans' PDMS on ``split``'s scenes ``index`` (all if None)."""
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    ens, _ = load_ensemble(r.generalist_path, run_dir / "refine" / "ID4" / "adapters.safetensors")
    fs, voc = r.features(split), r.vocab().poses
    index = np.arange(len(fs)) if index is None else np.asarray(index, dtype=np.int64)
    fs = fs.subset(index)
    rows: dict[str, list] = {k: [] for k in ("gen", "spec", *SIGNALS[:-1])}
    with torch.no_grad():
        for s0 in range(0, len(fs), 128):
            idx = np.arange(s0, min(s0 + 128, len(fs)))
            lp, heads, _ = ens.members(observation(fs, idx))  # [K + 1, B, M]
            b = torch.arange(len(idx))
            mean = ensemble_mean(lp[1:])
            g, s = lp[0].argmax(1), mean.argmax(1)
            pp = predicted_pdms(heads["subscore_logits"])  # [K + 1, B, M]
            pps = pp[1:].mean(0)
            rows["gen"].append(g.numpy())
            rows["spec"].append(s.numpy())
            rows["U"].append(ensemble_uncertainty(lp[1:].exp()).double().numpy())
            rows["margin_spec"].append((mean[b, s] - mean[b, g]).numpy())
            rows["margin_gen"].append((lp[0][b, s] - lp[0][b, g]).numpy())
            rows["pred_spec"].append((pps[b, s] - pps[b, g]).numpy())
            rows["pred_gen"].append((pp[0][b, s] - pp[0][b, g]).numpy())
            rows["doubt_spec"].append(plan_doubt(heads["subscore_logits"][1:], g).numpy())
            rows["doubt_gen"].append((1 - pp[0][b, g]).numpy())
            rows["agree"].append((lp[1:].argmax(2) == s[None]).float().mean(0).numpy())
            rows["entropy_gen"].append(-(lp[0].exp() * lp[0]).sum(1).numpy())
    o = {k: np.concatenate(v) for k, v in rows.items()}
    o["disp_end"] = np.linalg.norm(voc[o["gen"], -1, :2] - voc[o["spec"], -1, :2], axis=-1)
    gc = r.cfg.gate  # the calibrate stage's own rule: GPD on the val hard cases' U, P_tail(U) over sigma_grid
    u_val_hard = o["U"][r.difficulty("val")["hard"]] if split == "val" and len(index) == len(r.features("val")) else \
        val_signals(run_dir)["U"][r.difficulty("val")["hard"]]
    o["p_tail"] = fit_tail(u_val_hard, gc.tail, gc.u0).cdf(o["U"])
    sv, n = r.split_scores(split)[index], np.arange(len(fs))
    o["pdms_gen"], o["pdms_spec"] = sv[n, o["gen"], 6].astype(np.float64), sv[n, o["spec"], 6].astype(np.float64)
    return o


def choose_threshold(x: np.ndarray, g: np.ndarray, s: np.ndarray, budget: float | None) -> float:
    """The threshold t (specialist where x > t) of best PDMS among those forgetting <= budget; +inf closes."""
    best = (g.mean(), np.inf)
    for t in np.unique(np.quantile(x, np.linspace(0, 1, 41))):
        pd = np.where(x > t, s, g)
        if budget is None or np.mean(pd < g - 1e-9) <= budget:
            best = max(best, (pd.mean(), t))
    return best[1]


def logistic_fit(x: np.ndarray, y: np.ndarray, l2: float = 1.0) -> np.ndarray:
    """Weights [F + 1] of an L2-regularised logistic regression (scipy L-BFGS)."""
    xa, y = np.c_[x, np.ones(len(x))], y.astype(np.float64)

    def f(w):
        z = xa @ w
        p = 1 / (1 + np.exp(-z))
        return (np.logaddexp(0, z) - y * z).sum() + 0.5 * l2 * (w[:-1] ** 2).sum(), xa.T @ (p - y) + np.r_[l2 * w[:-1], 0]

    return minimize(f, np.zeros(xa.shape[1]), jac=True, method="L-BFGS-B").x


def choose_pair(x1: np.ndarray, x2: np.ndarray, g: np.ndarray, s: np.ndarray, budget: float | None,
                n: int = 21) -> tuple[float, float]:
    """Thresholds (t1, t2) of the AND gate "x1 > t1 and x2 > t2": best PDMS under the budget, on a quantile grid."""
    best = (g.mean(), np.inf, np.inf)
    q = np.linspace(0, 1, n)
    for t1 in np.unique(np.quantile(x1, q)):
        for t2 in np.unique(np.quantile(x2, q)):
            pd = np.where((x1 > t1) & (x2 > t2), s, g)
            if budget is None or np.mean(pd < g - 1e-9) <= budget:
                best = max(best, (pd.mean(), t1, t2))
    return best[1], best[2]


def cross_fit(o: dict, signal: str, budget: float | None, reps: int = 5) -> tuple[float, float]:
    """Mean over ``reps`` random 2-fold splits of (gated val PDMS, forget rate), threshold chosen on the other half.
    ``signal`` is one of SIGNALS, "logistic", or "A&B" (the AND gate of two signals)."""
    g, s = o["pdms_gen"], o["pdms_spec"]
    changed = o["gen"] != o["spec"]
    feats = np.stack([np.log(o["U"] + 1e-8)] + [o[k] for k in SIGNALS[1:]], 1)
    res = []
    for rep in range(reps):
        fold = np.random.default_rng(rep).permutation(len(g)) % 2
        gated = np.empty(len(g))
        for f in (0, 1):
            fit, ev = fold == f, fold != f
            if signal.startswith("gate"):  # the calibrate stage's choice (r2se.expansion.gate.choose_on_val)
                gc = GateConfig(forget_budget=budget, doubt_grid=DOUBT_GRID if signal.startswith("gate U + doubt") else ())
                dv = o["doubt_spec"] if gc.doubt_grid else None
                sigma, dmin, _ = choose_on_val(o["p_tail"][fit], s[fit], g[fit], gc, None if dv is None else dv[fit])
                if "margin" in signal and dmin > 0:  # keep the doubt only if it beats U alone on the fit half by > m
                    m = float(signal.split("margin ")[1]) / 100  # x100 PDMS -> PDMS
                    gu = replace(gc, doubt_grid=())
                    sig_u, _, _ = choose_on_val(o["p_tail"][fit], s[fit], g[fit], gu)

                    def fit_pdms(sg, dm):
                        use_f = decide(o["p_tail"][fit], sg, gc.specialist_when, dv[fit], dm)
                        return np.where(use_f, s[fit], g[fit]).mean()
                    if fit_pdms(sigma, dmin) - fit_pdms(sig_u, 0.0) <= m:
                        sigma, dmin = sig_u, 0.0
                use = decide(o["p_tail"][ev], sigma, gc.specialist_when, None if dv is None else dv[ev], dmin)
                gated[ev] = np.where(use, s[ev], g[ev])
                continue
            if "&" in signal:
                a, b = (o[k].astype(np.float64) for k in signal.split("&"))
                t1, t2 = choose_pair(a[fit], b[fit], g[fit], s[fit], budget)
                gated[ev] = np.where((a[ev] > t1) & (b[ev] > t2), s[ev], g[ev])
                continue
            if signal == "logistic":
                mu, sd = feats[fit].mean(0), feats[fit].std(0) + 1e-9
                w = logistic_fit((feats[fit & changed] - mu) / sd, (s > g + 1e-9)[fit & changed])
                x = np.c_[(feats - mu) / sd, np.ones(len(g))] @ w
                x[~changed] = -1e9  # never the specialist where the two plans agree
            else:
                x = o[signal].astype(np.float64)
            t = choose_threshold(x[fit], g[fit], s[fit], budget)
            gated[ev] = np.where(x[ev] > t, s[ev], g[ev])
        res.append((gated.mean(), np.mean(gated < g - 1e-9)))
    return tuple(np.mean(res, 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json")
    ap.add_argument("--gates-only", action="store_true", help="only the calibrate stage's rules (faster)")
    args = ap.parse_args()
    gates = ("gate U", "gate U + doubt", "gate U + doubt, margin 0.1", "gate U + doubt, margin 0.3")
    table = {k: [] for k in ((*SIGNALS, "logistic", "U&doubt_spec", "U&doubt_gen") if not args.gates_only else ()) + gates}
    head = []
    for run in args.runs:
        o = val_signals(Path(run))
        g, s = o["pdms_gen"], o["pdms_spec"]
        changed = o["gen"] != o["spec"]
        head.append({"run": run, "val_ID1": g.mean(), "val_ID4": s.mean(), "val_oracle": np.maximum(g, s).mean(),
                     "changed": changed.mean(), "better": np.mean(s > g + 1e-9), "worse": np.mean(s < g - 1e-9)})
        print(json.dumps(head[-1]), flush=True)
        for k in table:
            a = auroc(o[k][changed], (s > g + 1e-9)[changed]) if k in SIGNALS else float("nan")
            af = auroc(o[k], g < 0.5) if k in SIGNALS else float("nan")
            row = {"run": run, "signal": k, "auroc": a, "auroc_fail": af}
            for b in BUDGETS:
                pd, fr = cross_fit(o, k, b)
                row[f"gated_{b}"], row[f"forget_{b}"] = pd, fr
            table[k].append(row)
    m = {k: np.mean([[h[c] for c in ("val_ID1", "val_ID4", "val_oracle")] for h in head], 0) for k in ("x",)}["x"]
    print(f"\nval means over {len(head)} runs: ID1 {100 * m[0]:.2f}, ID4 {100 * m[1]:.2f}, oracle gate {100 * m[2]:.2f}")
    print("signal | AUROC: specialist better (changed scenes) | AUROC: generalist fails | gated, no budget (forget) | "
          "gated, 2 % budget (forget)")
    for k, rows in table.items():
        v = {c: float(np.mean([r[c] for r in rows])) for c in rows[0] if c not in ("run", "signal")}  # nan: n/a
        print(f"{k} | {v['auroc']:.3f} | {v['auroc_fail']:.3f} | {100 * v['gated_None']:.2f} ({100 * v['forget_None']:.1f} %) | "
              f"{100 * v['gated_0.02']:.2f} ({100 * v['forget_0.02']:.1f} %)")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": head, "signals": table}, indent=2, default=float))


if __name__ == "__main__":
    main()
