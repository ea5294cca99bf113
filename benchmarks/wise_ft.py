"""Weight interpolation between the generalist and its full fine-tuning (WiSE-FT), against R2SE.

    .venv/bin/python benchmarks/wise_ft.py runs/fresh/default-s5 ... [--cross-fit] [--test] [--json out.json]

Wortsman et al. (2022, "Robust fine-tuning of zero-shot models") keep most of a fine-tuning's gain
and most of the pretrained model's robustness by averaging the two models' weights:
theta(alpha) = (1 - alpha) theta_generalist + alpha theta_finetuned. Here the fine-tuned model is
``r2se experiments``' ``baseline_ft_rl`` (every weight trained with R2SE's own RL objective on the
run's RL set, its lr chosen on val), retrained once at that lr and kept as
``<run>/experiments/baseline_ft_rl/lr<lr>_lambda0.safetensors`` (its plans must equal the cached
grid point's, or the script stops: a determinism check). alpha runs over ALPHAS; each alpha's val and
test plans are cached in ``wise_ft_lr<lr>.npz``.

The rule (:func:`choose_alpha`): the alpha with the best val PDMS among those whose val forget rate
(PDMS below the generalist's) is <= ``gate.forget_budget``; alpha = 0 (the generalist) competes and
wins ties, then the smaller alpha. ``+ D`` puts the run's doubt gate (D_gen > t, t chosen on val by
:func:`r2se.expansion.gate.choose_threshold`) over the chosen alpha's plans.

Without ``--test`` only val is read: per seed, each alpha's val PDMS and forget rate, and with
``--cross-fit`` the rule chosen on one random half of val and scored on the other (5 halvings).
``--test`` scores test once and prints the paired differences against R2SE ID0 and the generalist
with 95 % intervals over test logs and seeds.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from r2se.data.io import atomic_write_bytes
from r2se.experiments import Experiments, _save_npz, log_seed_interval
from r2se.report import read_rows

FT = "full FT, RL objective"
ALPHAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
FAIL = 0.5  # a generalist failure: PDMS below this


def choose_alpha(val_pdms: dict[float, np.ndarray], generalist: np.ndarray, budget: float | None) -> float:
    """The alpha of ``val_pdms`` ({alpha: per-scene val PDMS [N]}) with the best mean among those whose
    forget rate against ``generalist`` [N] is <= ``budget``; 0 (the generalist) competes and wins ties,
    then the smaller alpha."""
    g = np.asarray(generalist, dtype=np.float64)
    cands = {0.0: float(g.mean())}
    for a, p in val_pdms.items():
        if budget is None or np.mean(p < g - 1e-9) <= budget + 1e-12:
            cands[float(a)] = float(np.mean(p))
    top = max(cands.values())
    return min(a for a, v in cands.items() if v >= top - 1e-12)


def interpolated(gen: torch.nn.Module, ft: torch.nn.Module, alpha: float) -> torch.nn.Module:
    """A copy of ``gen`` with every floating-point tensor at (1 - alpha) gen + alpha ft."""
    import copy

    out = copy.deepcopy(gen)
    sg, sf = gen.state_dict(), ft.state_dict()
    out.load_state_dict({k: (torch.lerp(v, sf[k], alpha) if v.is_floating_point() else v) for k, v in sg.items()})
    return out.eval()


def finetuned(ex: Experiments, lr: float):
    """The run's ft_rl model at ``lr``: read from its safetensors, or retrained (``r2se experiments``'
    procedure) and saved; its val and test plans must equal the cached grid point's."""
    from r2se.planner.checkpoint import save_checkpoint
    from r2se.planner.imitation import load_planner
    from r2se.refine import baselines as B

    out = ex.out / "baseline_ft_rl"
    path = out / f"lr{lr:g}_lambda0.safetensors"
    cached = ex._finetune_candidate(out, "ft_rl", lr, 0.0)
    if path.exists():
        planner, _ = load_planner(path)
    else:
        fs, scores = ex.r.features("train"), ex.r.train_scores()
        planner, _ = B.finetune("ft_rl", ex.r.cfg.refine, ex.r.generalist_path, fs, np.asarray(ex.man["rl_index"]),
                                scores, np.asarray(ex.man["hard_index"]), lr=lr, progress=True)
        _, meta = load_planner(ex.r.generalist_path)
        save_checkpoint(path, planner, meta)
    for split, key in ((ex.val, "val_choice"), (ex.test, "test_choice")):
        if not np.array_equal(ex._choices(planner, split), cached[key]):
            raise RuntimeError(f"{path}: its plans differ from {out}/lr{lr:g}_lambda0.npz; "
                               "the fine-tuning did not reproduce (delete both and rerun)")
    return planner


def alpha_plans(run: str) -> dict:
    """Per alpha, the val and test plans [A, N] of theta(alpha), cached in ``wise_ft_lr<lr>.npz``."""
    from r2se.planner.imitation import load_planner

    ex = Experiments(run, progress=False)
    lr = {r["name"]: r for r in ex.baseline_rows("ft_rl")}[FT]["lr"]
    cache = ex.out / "baseline_ft_rl" / f"wise_ft_lr{lr:g}.npz"
    if cache.exists():
        with np.load(cache) as z:
            if tuple(z["alphas"]) == ALPHAS:
                return {"ex": ex, "lr": lr, "val": z["val"], "test": z["test"]}
    gen, _ = load_planner(ex.r.generalist_path)
    ft = finetuned(ex, lr)
    val, test = [], []
    for a in ALPHAS:
        m = interpolated(gen, ft, a)
        val.append(ex._choices(m, ex.val))
        test.append(ex._choices(m, ex.test))
    val, test = np.stack(val), np.stack(test)
    if not np.array_equal(val[0], ex.id4_outputs("val")["generalist_choice"]):
        raise RuntimeError(f"{run}: alpha = 0 does not give the generalist's val plans")
    _save_npz(cache, {"alphas": np.array(ALPHAS), "val": val, "test": test})
    return {"ex": ex, "lr": lr, "val": val, "test": test}


def rule(ex: Experiments, val: np.ndarray, fit: np.ndarray | None = None) -> tuple[float, float | None]:
    """(alpha, t of the D gate over it or None) chosen on the val scenes ``fit`` (boolean [N_val]; all if None)."""
    from r2se.expansion.gate import choose_threshold

    fit = np.ones(val.shape[1], dtype=bool) if fit is None else fit
    g = ex._pdms(val[0], "val")
    pv = {a: ex._pdms(val[i], "val") for i, a in enumerate(ALPHAS) if a > 0}
    budget = ex.r.cfg.gate.forget_budget
    alpha = choose_alpha({a: p[fit] for a, p in pv.items()}, g[fit], budget)
    if alpha == 0:
        return 0.0, None
    d = ex.id4_outputs("val")["generalist_doubt"]
    uses = {0.0: np.ones(int(fit.sum()), dtype=bool), **{float(m): d[fit] > m for m in ex.r.cfg.gate.doubt_grid}}
    return alpha, choose_threshold(uses, pv[alpha][fit], g[fit], budget)


def gated(ex: Experiments, plans: np.ndarray, split: str, alpha: float, t: float | None) -> np.ndarray:
    """Per-scene PDMS of theta(alpha) behind the D gate (t None: closed; 0: always on)."""
    i = ALPHAS.index(alpha)
    base = ex._pdms(plans[0], split)
    if t is None:
        return base
    use = np.ones(plans.shape[1], dtype=bool) if t == 0 else ex.id4_outputs(split)["generalist_doubt"] > t
    return np.where(use, ex._pdms(plans[i], split), base)


def val_table(res: list[dict], cross_fit: bool) -> None:
    print("val PDMS x100 (forget %) per alpha")
    print("| alpha | " + " | ".join(f"seed {r['ex'].r.cfg.seed}" for r in res) + " | mean |")
    print("|---" * (len(res) + 2) + "|")
    for i, a in enumerate(ALPHAS):
        cells = []
        for r in res:
            ex, g = r["ex"], r["ex"]._pdms(r["val"][0], "val")
            p = ex._pdms(r["val"][i], "val")
            cells.append((100 * p.mean(), 100 * np.mean(p < g - 1e-9)))
        print(f"| {a:g} | " + " | ".join(f"{m:.2f} ({f:.1f})" for m, f in cells) +
              f" | {np.mean([c[0] for c in cells]):.2f} ({np.mean([c[1] for c in cells]):.1f}) |")
    for r in res:
        a, t = rule(r["ex"], r["val"])
        print(f"seed {r['ex'].r.cfg.seed}: lr {r['lr']:g}, chosen alpha {a:g}, D gate over it: "
              f"{'closed' if t is None else ('always on' if t == 0 else f'D > {t:g}')}")
    if not cross_fit:
        return
    print("\ncross-fitted on val halves (chosen on one half, scored on the other; 5 halvings): PDMS x100 (forget %)")
    rows = {"generalist": [], "alpha = 1 (full FT)": [], "alpha chosen": [], "alpha chosen + D": []}
    for r in res:
        ex, val = r["ex"], r["val"]
        rng = np.random.default_rng(0)
        acc = {k: [] for k in rows}
        for _ in range(5):
            half = rng.permutation(val.shape[1]) < val.shape[1] // 2
            for fit, ev in ((half, ~half), (~half, half)):
                a, t = rule(ex, val, fit)
                g = ex._pdms(val[0], "val")[ev]
                for k, p in (("generalist", g), ("alpha = 1 (full FT)", ex._pdms(val[-1], "val")[ev]),
                             ("alpha chosen", ex._pdms(val[ALPHAS.index(a)], "val")[ev]),
                             ("alpha chosen + D", gated(ex, val, "val", a, t)[ev])):
                    acc[k].append((100 * p.mean(), 100 * np.mean(p < g - 1e-9)))
        for k in rows:
            rows[k].append(np.mean(acc[k], axis=0))
    for k, v in rows.items():
        print(f"| {k} | " + " | ".join(f"{m:.2f} ({f:.1f})" for m, f in v) +
              f" | {np.mean([x[0] for x in v]):.2f} ({np.mean([x[1] for x in v]):.1f}) |")


def test_table(res: list[dict]) -> dict:
    names = ("ID1", "ID0", "ID4", "full FT", "WiSE-FT", "WiSE-FT + D")
    stack = {n: [] for n in names}
    logs = None
    print("| seed | lr | alpha | D gate | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 4) + "|")
    for r in res:
        ex = r["ex"]
        per = read_rows(Path(ex.run_dir) / "evaluate" / "per_scene.csv")
        tokens = [str(t) for t in ex.test.tokens]
        lg = np.array([per["ID1"][t].get("log") or "" for t in tokens])
        if logs is not None and not np.array_equal(lg, logs):
            raise ValueError(f"{ex.run_dir}: its test logs differ from the first run's")
        logs = lg
        a, t = rule(ex, r["val"])
        p = {k: np.array([per[k][tok]["PDMS"] for tok in tokens]) for k in ("ID0", "ID1", "ID4")}
        p["full FT"] = ex._pdms(r["test"][-1])
        p["WiSE-FT"] = ex._pdms(r["test"][ALPHAS.index(a)])
        p["WiSE-FT + D"] = gated(ex, r["test"], "test", a, t)
        if np.abs(p["ID1"] - ex._pdms(r["test"][0])).max() > 1e-6:
            raise ValueError(f"{ex.run_dir}: alpha = 0 is not the evaluation's ID1")
        for n in names:
            stack[n].append(100 * p[n])
        cells = [f"{100 * p[n].mean():.2f} ({100 * np.mean(p[n] < p['ID1'] - 1e-6):.1f} %)" for n in names]
        print(f"| {ex.r.cfg.seed} | {r['lr']:g} | {a:g} | {'closed' if t is None else ('on' if t == 0 else f'D > {t:g}')} | "
              + " | ".join(cells) + " |")
    stack = {n: np.stack(v) for n, v in stack.items()}  # [S, N] x100
    out = {"seeds": [r["ex"].r.cfg.seed for r in res]}
    for a_, b_ in (("WiSE-FT", "ID0"), ("WiSE-FT", "ID1"), ("WiSE-FT + D", "ID0"), ("WiSE-FT + D", "ID1"),
                   ("ID0", "ID1"), ("full FT", "ID1"), ("WiSE-FT", "full FT")):
        d = stack[a_] - stack[b_]
        lo, hi = log_seed_interval(d, logs)
        out[f"{a_} - {b_}"] = {"mean": float(d.mean()), "lo": lo, "hi": hi,
                               "per_seed": [float(x) for x in d.mean(1)]}
        print(f"{a_} - {b_}: {d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}] (logs and seeds); per seed "
              + " / ".join(f"{x:+.2f}" for x in d.mean(1)))
    fail = stack["ID1"] < 100 * FAIL
    for n in ("WiSE-FT", "WiSE-FT + D", "ID0"):
        d = (stack[n] - stack["ID1"])[fail]
        out[f"{n} - ID1 on failures"] = float(d.mean())
        print(f"{n} - ID1 on the generalist's {int(fail.sum())} failures: {d.mean():+.1f}")
    fg = {n: 100 * np.mean(stack[n] < stack["ID1"] - 1e-4, axis=1) for n in names}
    out["forget_rate_percent"] = {n: fg[n].tolist() for n in names}
    print("forget rate per seed: " + "; ".join(f"{n} " + " / ".join(f"{x:.1f}" for x in fg[n]) for n in names))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--cross-fit", action="store_true", help="val only: the rule chosen on half of val, scored on the other")
    ap.add_argument("--test", action="store_true", help="score test (once, after the rule is fixed)")
    ap.add_argument("--json", help="write the test figures here")
    a = ap.parse_args()
    res = [alpha_plans(r) for r in a.runs]
    val_table(res, a.cross_fit)
    if a.test:
        print()
        out = test_table(res)
        if a.json:
            atomic_write_bytes(a.json, json.dumps(out, indent=2).encode())


if __name__ == "__main__":
    main()
