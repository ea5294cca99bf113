"""Pooling the two policies instead of gating between them: log-linear pooling of the generalist and the specialist.

    .venv/bin/python benchmarks/policy_pool.py runs/nobce27/default-s27 ... [--halvings 5] [--json out.json]

A categorical planner offers a softer alternative to R2SE's gate. Instead of playing either the generalist's plan or
the specialist's, score every vocabulary plan a by the pooled log-policy

    (1 - w) log pi_gen(a) + w log pi_spec(a),     pi_spec the members' mean policy (the gated ensemble, ID4)

and play its argmax (:func:`pooled_choice`). w = 0 is the generalist (ID1), w = 1 the specialist always on (ID4). Where
the generalist is sure of its plan and the specialist only mildly prefers another, the pool keeps the generalist's;
where the generalist's top plans are near-ties, the specialist decides. That is the case the gate's preference margin
M was added for (docs/refinement.md), here without a threshold. It is the output-space twin of WiSE-FT's weight
averaging (benchmarks/wise_ft.py), and it may play a plan neither model plays.

Read on the **val** split only (the score cache holds every vocabulary plan's PDMS, so each w costs nothing to score):

1. in sample, per run: each w's val PDMS and forget rate, the w chosen under ``gate.forget_budget`` (as the calibrate
   stage chooses its gate: :func:`wise_ft.choose_alpha`), against the run's own gate (``calibrate/gate.json``);
2. cross-fitted: over ``--halvings`` random halvings of val, w and the calibrate stage's gate (U, D, M, its tail fitted
   on the choosing half's hard cases) are both chosen on one half and scored on the other; the paired per-scene
   difference pool - gate on the scoring halves, with a bootstrap 95 % interval over scenes and runs.

No test scene is read.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from r2se.config import from_dict
from r2se.data.io import atomic_write_bytes
from r2se.eval.stats import paired_bootstrap
from r2se.expansion.gate import choose_on_val, decide, forget_rate
from r2se.expansion.gpd import fit_tail
from r2se.run import Run, RunConfig

from wise_ft import choose_alpha  # this folder is on sys.path

WEIGHTS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def pooled_choice(log_pi_gen: np.ndarray, log_pi_spec: np.ndarray, w: float) -> np.ndarray:
    """Vocabulary index [N] of the best plan under (1 - w) log pi_gen + w log pi_spec, from log-policies [N, M]."""
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"pool weight {w}: give a weight in [0, 1] (0: the generalist, 1: the specialist)")
    return np.argmax((1.0 - w) * np.asarray(log_pi_gen) + w * np.asarray(log_pi_spec), axis=1)


def policies(ens, fs) -> tuple[np.ndarray, np.ndarray]:
    """(log pi_gen, log pi_spec) [N, M] of the generalist and the members' mean policy on feature set ``fs``."""
    from r2se.adapters.ensemble import ensemble_mean
    from r2se.planner.imitation import observation

    gen, spec = [], []
    with torch.no_grad():
        for s in range(0, len(fs), 128):
            lp = ens.members(observation(fs, np.arange(s, min(s + 128, len(fs)))))[0]  # [K + 1, B, M]
            gen.append(lp[0].double().numpy())
            spec.append(ensemble_mean(lp[1:]).double().numpy())
    return np.concatenate(gen), np.concatenate(spec)


def study(run_dir: Path, halvings: int) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "calibrate" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=False)
    gc = cfg.gate
    ens = r.ensemble(gc.ensemble)
    val = r.features("val")
    lg, ls = policies(ens, val)
    sc = r.split_scores("val")[..., 6].astype(np.float64)  # [N, M]
    n = np.arange(len(lg))
    pd = {w: sc[n, pooled_choice(lg, ls, w)] for w in WEIGHTS}
    g = pd[0.0]
    o = r.members_outputs(ens, val)
    if not np.array_equal(o["generalist_choice"], lg.argmax(1)) or not np.array_equal(o["specialist_choice"], ls.argmax(1)):
        raise SystemExit(f"{run_dir}: the pooled policies' end points are not the run's ID1 / ID4 plans")
    s = sc[n, o["specialist_choice"]]
    own = json.loads((run_dir / "calibrate" / "gate.json").read_text())
    hard = np.zeros(len(n), bool)
    hard[r.difficulty("val")["hard"]] = True
    doubt = o.get("doubt")

    def gate_pdms(fit: np.ndarray, score: np.ndarray) -> np.ndarray:
        tail = fit_tail(o["uncertainty"][fit & hard], gc.tail, gc.u0)
        p = tail.cdf(o["uncertainty"])
        params = choose_on_val(p[fit], s[fit], g[fit], gc, None if doubt is None else doubt[fit], o["margin"][fit])
        use = decide(p[score], params[0], gc.specialist_when, None if doubt is None else doubt[score], params[1],
                     o["margin"][score], params[2])
        return np.where(use, s[score], g[score])

    w_in = choose_alpha({w: p for w, p in pd.items() if w > 0}, g, gc.forget_budget)
    id0_in = gate_pdms(np.ones(len(n), bool), np.ones(len(n), bool))
    rng = np.random.default_rng(cfg.seed)
    cross = []
    for _ in range(halvings):
        a = np.zeros(len(n), bool)
        a[rng.permutation(len(n))[: len(n) // 2]] = True
        for fit, score in ((a, ~a), (~a, a)):
            w = choose_alpha({w: p[fit] for w, p in pd.items() if w > 0}, g[fit], gc.forget_budget)
            cross.append({"w": w, "index": np.flatnonzero(score).tolist(), "pool": pd[w][score].tolist(),
                          "gate": gate_pdms(fit, score).tolist()})
    return {"run": str(run_dir), "n": int(len(n)), "ID1": float(g.mean()), "ID4": float(s.mean()),
            "weights": {str(w): [float(p.mean()), forget_rate(p, g)] for w, p in pd.items()},
            "w_in_sample": w_in, "pool_in_sample": [float(pd[w_in].mean()), forget_rate(pd[w_in], g)],
            "gate_in_sample": [float(id0_in.mean()), forget_rate(id0_in, g)],
            "own_gate": [own["sigma"], own["doubt_min"], own["margin_min"]], "cross": cross}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--halvings", type=int, default=5, help="random halvings of val for the cross-fitted comparison")
    ap.add_argument("--json", type=Path, help="write every run's numbers here")
    args = ap.parse_args()
    res = [study(run, args.halvings) for run in args.runs]
    print(f"val, {len(res)} runs; PDMS x100 (forget rate %)\n")
    print("| run | ID1 | ID4 | " + " | ".join(f"w {w}" for w in WEIGHTS[1:-1]) + " | pool, w chosen (w) | gate (ID0) |")
    print("|---" * (len(WEIGHTS) + 3) + "|")
    for x in res:
        ws = " | ".join(f"{100 * x['weights'][str(w)][0]:.2f} ({100 * x['weights'][str(w)][1]:.1f})" for w in WEIGHTS[1:-1])
        print(f"| {Path(x['run']).name} | {100 * x['ID1']:.2f} | {100 * x['ID4']:.2f} | {ws} | "
              f"{100 * x['pool_in_sample'][0]:.2f} ({100 * x['pool_in_sample'][1]:.1f}; w {x['w_in_sample']}) | "
              f"{100 * x['gate_in_sample'][0]:.2f} ({100 * x['gate_in_sample'][1]:.1f}) |")
    # cross-fitted: per run and val scene the mean over halvings of pool - gate (each halving scores every scene
    # once, in one of its two halves): [R, N]
    if len({x["n"] for x in res}) > 1:
        raise SystemExit("paired differences need the same val scenes in every run")
    d = []
    for x in res:
        acc = np.zeros(x["n"])
        for c in x["cross"]:
            acc[np.asarray(c["index"])] += np.asarray(c["pool"]) - np.asarray(c["gate"])
        d.append(acc / args.halvings)
    dd = np.stack(d)
    b, bs = paired_bootstrap(dd), paired_bootstrap(dd, resample_seeds=True)
    ws = [c["w"] for x in res for c in x["cross"]]
    print(f"\ncross-fitted ({args.halvings} halvings, both halves scored): pool - gate {100 * b['mean']:+.2f} "
          f"[{100 * b['lo']:+.2f}, {100 * b['hi']:+.2f}] over scenes, [{100 * bs['lo']:+.2f}, {100 * bs['hi']:+.2f}] "
          f"over scenes and runs; per run " + " / ".join(f"{100 * v.mean():+.2f}" for v in d)
          + f"; w chosen {min(ws)}-{max(ws)} (median {np.median(ws)})")
    if args.json:
        atomic_write_bytes(args.json, json.dumps(res, indent=1).encode())


if __name__ == "__main__":
    main()
