"""A gate over full fine-tuning: the RL-objective baseline behind the generalist's own doubt, against R2SE.

    .venv/bin/python benchmarks/ft_gate.py runs/fresh/default-s5 ... runs/fresh/default-s9 [--json out.json]

For each finished run this makes (or reads, if ``r2se experiments`` made it already) the
``baseline_ft_rl`` rows of ``r2se experiments``: full fine-tuning with R2SE's RL objective, its lr
chosen on val, and the same model behind a gate on D_gen (1 - the generalist's own predicted PDMS of
its own plan), doubt_min chosen on val under ``gate.forget_budget``. Test is scored once. It prints,
per run and over the runs, test PDMS x100 and the forget rate of the generalist (ID1), R2SE ID0 and
ID4 (the run's own evaluation), the fine-tuned model and the gated one, and the paired per-scene
differences "gated FT - ID0" and "gated FT - ID1" with 95 % intervals that resample test logs and
the seeds (:func:`r2se.experiments.log_seed_interval`), plus the most a gate between the fine-tuned
model and the generalist could give (the better of the two per scene).

``--agree`` adds the agreement gate's row (the fine-tuned plan where it equals the ID4 ensemble's plan,
differs from the generalist's and D_gen > t, t chosen on val; pre-registered in docs/preregistered.md).
``--val-signals`` is the val-only study that chose it: each candidate gate's threshold chosen on one
random half of val under the budget and scored on the other half.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.experiments import Experiments, log_seed_interval
from r2se.report import read_rows

FT, GATED = "full FT, RL objective", "full FT, RL objective + gate (D)"
AGREED = "full FT, RL objective, agreeing with ID4, + gate (D)"


def one(run: str) -> dict:
    ex = Experiments(run, progress=False)
    rows = {r["name"]: r for r in ex.baseline_rows("ft_rl")}
    per = read_rows(Path(run) / "evaluate" / "per_scene.csv")
    tokens = [str(t) for t in ex.test.tokens]
    pdms = {k: np.array([per[k][t]["PDMS"] for t in tokens]) for k in ("ID0", "ID1", "ID4")}
    pdms.update({n: ex._pdms(ex.choices[n]) for n in (FT, GATED, AGREED)})
    if np.abs(pdms["ID1"] - ex.base).max() > 1e-6:  # the score cache is float32
        raise ValueError(f"{run}: the evaluation's ID1 and the experiments' generalist differ")
    return {"run": run, "seed": ex.r.cfg.seed, "logs": [per["ID1"][t].get("log") or "" for t in tokens],
            "pdms": pdms, "gate": rows[GATED]["gate"], "share": rows[GATED]["specialist_share"], "lr": rows[FT]["lr"],
            "agree_gate": rows[AGREED]["gate"], "agree_share": rows[AGREED]["specialist_share"]}


def val_signals(run: str, n_splits: int = 5) -> dict:
    """Val only: gates between the generalist and the fine-tuned model (the chosen lr's val plans) on
    signals a deployed system has, each threshold chosen on one random half of val under
    ``gate.forget_budget`` and scored on the other half (``n_splits`` halvings). Signals: D_gen (the
    generalist's doubt), agreement of the fine-tuned plan with R2SE's ID4 ensemble plan, U (the ensemble's
    disagreement, as a quantile of val), and the combinations. Returns {gate: (held-out PDMS x100, forget %)}."""
    from r2se.expansion.gate import agreement, choose_threshold

    ex = Experiments(run, progress=False)
    rows = {r["name"]: r for r in ex.baseline_rows("ft_rl")}
    ft = ex._finetune_candidate(ex.out / "baseline_ft_rl", "ft_rl", rows[FT]["lr"], 0.0)["val_choice"]  # cached
    o = ex.id4_outputs("val")
    g, sp = ex._pdms(o["generalist_choice"], "val"), ex._pdms(ft, "val")
    d, u = o["generalist_doubt"], o["uncertainty"]
    agree = agreement(ft, o["specialist_choice"], o["generalist_choice"], d, -np.inf)
    uq = (np.argsort(np.argsort(u)) + 0.5) / len(u)  # U as its val quantile
    grid = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8)
    gates = {"always": {0.0: np.ones_like(agree)}, "D_gen > t": {t: d > t for t in grid},
             "agree": {0.0: agree}, "agree and D_gen > t": {t: agree & (d > t) for t in grid},
             "agree or D_gen > t": {t: agree | (d > t) for t in grid}, "U quantile > t": {t: uq > t for t in grid},
             "D_gen > t and U quantile > 0.5": {t: (d > t) & (uq > 0.5) for t in grid}}
    budget = ex.r.cfg.gate.forget_budget
    out = {}
    rng = np.random.default_rng(0)
    for name, uses in gates.items():
        score, forget = [], []
        for _ in range(n_splits):
            half = rng.permutation(len(g)) < len(g) // 2
            for fit, ev in ((half, ~half), (~half, half)):
                t = choose_threshold({k: use[fit] for k, use in uses.items()}, sp[fit], g[fit], budget)
                use = np.zeros(int(ev.sum()), dtype=bool) if t is None else uses[t][ev]
                p = np.where(use, sp[ev], g[ev])
                score.append(100 * p.mean())
                forget.append(100 * np.mean(p < g[ev] - 1e-9))
        out[name] = (float(np.mean(score)), float(np.mean(forget)))
    out["generalist"] = (100 * float(g.mean()), 0.0)
    out["oracle"] = (100 * float(np.maximum(g, sp).mean()), 0.0)
    out["agreement share"] = (100 * float(agree.mean()), 100 * float(np.mean(sp[agree] > g[agree] + 1e-9)) if agree.any() else 0.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--val-signals", action="store_true",
                    help="val only: which signal gates the fine-tuned model best (cross-fitted halves)")
    ap.add_argument("--agree", action="store_true",
                    help="also show the pre-registered agreement gate's row (t chosen on val)")
    a = ap.parse_args()
    if a.val_signals:
        per = [val_signals(r) for r in a.runs]
        for k in per[0]:
            print(f"| {k} | " + " | ".join(f"{p[k][0]:.2f} ({p[k][1]:.1f})" for p in per) +
                  f" | {np.mean([p[k][0] for p in per]):.2f} ({np.mean([p[k][1] for p in per]):.1f}) |")
        if a.json:
            Path(a.json).write_text(json.dumps(per, indent=2))
        return
    res = [one(r) for r in a.runs]
    names = ("ID1", "ID0", "ID4", FT, GATED)
    if a.agree:
        for r in res:
            print(f"seed {r['seed']}: agreement gate {r['agree_gate']}, {100 * r['agree_share']:.1f} % of test; "
                  f"test {100 * r['pdms'][AGREED].mean():.2f}")
        names = names + (AGREED,)
    print("| seed | " + " | ".join(names) + " | gate (share of test) | gated FT - ID0 | FT - ID1 | oracle FT gate - ID1 |")
    print("|---" * (len(names) + 5) + "|")
    for r in res:
        base = r["pdms"]["ID1"]
        cells = [f"{100 * r['pdms'][n].mean():.2f} ({100 * np.mean(r['pdms'][n] < base - 1e-6):.1f} %)" for n in names]
        print(f"| {r['seed']} | " + " | ".join(cells) +
              f" | {r['gate']} ({100 * r['share']:.1f} %) | {100 * (r['pdms'][GATED] - r['pdms']['ID0']).mean():+.2f} | "
              f"{100 * (r['pdms'][FT] - base).mean():+.2f} | {100 * (np.maximum(r['pdms'][FT], base) - base).mean():+.2f} |")
    logs = np.array(res[0]["logs"])
    out = {"seeds": [r["seed"] for r in res]}
    stack = {n: 100 * np.stack([r["pdms"][n] for r in res]) for n in names}  # [S, N] x100
    stack["oracle FT gate"] = np.maximum(stack[FT], stack["ID1"])
    stack["oracle ID4 gate"] = np.maximum(stack["ID4"], stack["ID1"])
    pairs = [(GATED, "ID0"), (GATED, "ID1"), ("ID0", "ID1"), (GATED, "ID4"), (FT, "ID1"), (FT, "ID4"),
             ("oracle FT gate", "ID1"), ("oracle ID4 gate", "ID1")]
    if a.agree:
        pairs += [(AGREED, "ID0"), (AGREED, "ID1"), (AGREED, GATED), (AGREED, "ID4")]
    for a_, b_ in pairs:
        d = stack[a_] - stack[b_]
        lo, hi = log_seed_interval(d, logs)
        out[f"{a_} - {b_}"] = {"mean": float(d.mean()), "lo": lo, "hi": hi}
        print(f"{a_} - {b_}: {d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}] (logs and seeds)")
    # forget: PDMS below the generalist's; 1e-4 (x100) is above the float32 score cache's rounding (3e-6)
    from r2se.eval.stats import paired_bootstrap

    fail = stack["ID1"] < 50  # the generalist's failures (PDMS < 0.5), per seed and scene
    for n in (GATED, AGREED, "ID0", "ID4") if a.agree else (GATED, "ID0", "ID4"):
        b = paired_bootstrap(stack[n] - stack["ID1"], fail)
        out[f"{n} - ID1 on the generalist's failures"] = b
        print(f"{n} - ID1 on the generalist's {int(fail.sum())} failures: {b['mean']:+.1f} "
              f"[{b['lo']:+.1f}, {b['hi']:+.1f}] (scenes)")
    fg = {n: 100 * np.mean(stack[n] < stack["ID1"] - 1e-4, axis=1) for n in names}
    out["forget_rate_percent"] = {n: fg[n].tolist() for n in names}
    print("forget rate per seed: " + "; ".join(f"{n} " + " / ".join(f"{x:.1f}" for x in fg[n]) for n in names))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
