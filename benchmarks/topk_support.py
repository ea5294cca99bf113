"""The specialist restricted to the generalist's own top-k plans (validation read only, unless --test).

    .venv/bin/python benchmarks/topk_support.py runs/fresh/default-s5 ... [--test] [--json out.json]

Where the specialist forgets, it mostly picks a plan that the generalist ranked low (seed 9's
junction: the generalist waits, the specialist drives off). A constraint that needs no gate: the
specialist chooses only among the k candidates that the generalist itself ranks highest,
a_spec(k) = argmax over topk(pi_gen, k) of pi_spec. k = 1 is the generalist, k = M (256) the
unconstrained specialist. Both specialists are tried: R2SE's ID4 ensemble (members' mean policy) and
the full RL fine-tuning of ``r2se experiments`` (its saved weights from ``benchmarks/wise_ft.py``).

Per run and k: always-on PDMS x100 and forget rate (PDMS below the generalist's), and the oracle
within the top k (the best candidate among them); and where ID4 restricted to k = 2 changes the plan,
the generalist's log-prob margin between its top two plans. Without ``--test`` only val is read.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from r2se.adapters.ensemble import ensemble_mean
from r2se.experiments import Experiments
from r2se.planner.imitation import load_planner, observation

KS = (1, 2, 3, 4, 6, 8, 16, 32, 256)


def policies(ex: Experiments, fs, ft) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(generalist, ID4 ensemble mean, fine-tuned) log-policies [N, M]."""
    ens = ex.r.ensemble("ID4")
    g, s, f = [], [], []
    with torch.no_grad():
        for a in range(0, len(fs), 128):
            obs = observation(fs, np.arange(a, min(a + 128, len(fs))))
            lp = ens.members(obs)[0]  # [K + 1, B, M]
            g.append(lp[0].numpy())
            s.append(ensemble_mean(lp[1:]).numpy())
            f.append(ft(obs).log_probs.numpy())
    return np.concatenate(g), np.concatenate(s), np.concatenate(f)


def restricted(lp_gen: np.ndarray, lp_spec: np.ndarray, k: int) -> np.ndarray:
    """argmax of lp_spec [N, M] over the k largest entries of lp_gen [N, M] per row (k >= M: unrestricted)."""
    if k >= lp_gen.shape[1]:
        return lp_spec.argmax(1)
    top = np.argsort(-lp_gen, axis=1, kind="stable")[:, :k]  # [N, k]
    return top[np.arange(len(top)), np.take_along_axis(lp_spec, top, 1).argmax(1)]


def one(run: str, split: str) -> dict:
    ex = Experiments(run, progress=False)
    lr = {r["name"]: r for r in ex.baseline_rows("ft_rl")}["full FT, RL objective"]["lr"]
    path = ex.out / "baseline_ft_rl" / f"lr{lr:g}_lambda0.safetensors"
    if not path.exists():
        raise FileNotFoundError(f"{path}: run benchmarks/wise_ft.py {run} first (it saves the fine-tuned weights)")
    ft, _ = load_planner(path)
    fs = ex.val if split == "val" else ex.test
    sc = (ex.sv if split == "val" else ex.st)[..., 6].astype(np.float64)  # [N, M] PDMS of every candidate
    lg, ls, lf = policies(ex, fs, ft)
    n = np.arange(len(fs))
    base = sc[n, lg.argmax(1)]
    if split == "test" and np.abs(base - ex.base).max() > 1e-9:
        raise ValueError(f"{run}: the generalist's test plans differ from the experiments'")
    out = {"run": run, "seed": ex.r.cfg.seed, "lr": lr, "generalist": 100 * base.mean(), "rows": {}}
    top_sorted = np.argsort(-lg, axis=1, kind="stable")
    for k in KS:
        row = {"oracle_topk": 100 * np.take_along_axis(sc, top_sorted[:, :k], 1).max(1).mean()}
        for name, lp in (("ID4", ls), ("FT", lf)):
            p = sc[n, restricted(lg, lp, k)]
            row[name] = (100 * p.mean(), 100 * np.mean(p < base - 1e-9), 100 * np.mean(p > base + 1e-9))
        out["rows"][k] = row
    # where ID4 restricted to the top 2 swaps: the generalist's log-prob margin between its top two plans
    top2 = np.sort(lg, 1)[:, ::-1]
    margin = top2[:, 0] - top2[:, 1]
    c2 = restricted(lg, ls, 2)
    p = sc[n, c2]
    out["margin_top2"] = {w: float(np.median(margin[m])) for w, m in
                          (("worse", p < base - 1e-9), ("better", p > base + 1e-9), ("kept", c2 == lg.argmax(1)))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--test", action="store_true", help="read test instead of val (once, after the choice is made)")
    ap.add_argument("--json")
    a = ap.parse_args()
    split = "test" if a.test else "val"
    res = [one(r, split) for r in a.runs]
    print(f"{split}: generalist " + " / ".join(f"{r['generalist']:.2f}" for r in res) +
          f" (mean {np.mean([r['generalist'] for r in res]):.2f}); FT lr " + " / ".join(f"{r['lr']:g}" for r in res))
    print("| k | oracle in top k | ID4 restricted: PDMS (forget %, better %) | FT restricted | per seed, ID4 - ID1 | per seed, FT - ID1 |")
    print("|---|---|---|---|---|---|")
    for k in KS:
        rows = [r["rows"][k] for r in res]
        m = {nm: np.mean([x[nm] for x in rows], 0) for nm in ("ID4", "FT")}
        print(f"| {k} | {np.mean([x['oracle_topk'] for x in rows]):.2f} | "
              + " | ".join(f"{m[nm][0]:.2f} ({m[nm][1]:.1f}, {m[nm][2]:.1f})" for nm in ("ID4", "FT")) + " | "
              + " | ".join(" / ".join(f"{x[nm][0] - r['generalist']:+.2f}" for x, r in zip(rows, res)) for nm in ("ID4", "FT"))
              + " |")
    print("median log-prob margin (nats) of the generalist's top plan over its second, where ID4 restricted to k = 2 "
          "is worse / better / keeps the plan: " + "; ".join(
              " / ".join(f"{r['margin_top2'][w]:.2f}" for w in ("worse", "better", "kept")) for r in res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()
