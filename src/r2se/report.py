"""The run report: ``report/summary.json``, ``report/report.md`` and its PNGs; and the seed aggregate.

Definitions (test split, against the generalist ID1, per scene PDMS):
* forget rate FR = share of scenes whose PDMS drops (the paper's Eq. for FR);
* HIR / HFR (hard improve / forget rate) = share of scenes whose PDMS rises / drops by >= 0.5
  (an "extreme shift": typically a failure turned into a pass, or the reverse);
* remaining hard cases = share of the generalist's failures (PDMS < 0.5) that still fail.
Gate variants (tails, sigma sweep) mix the per-scene results of ID1 and the gated ensemble (``gate.ensemble``,
ID4 by default) by the gate's decision, so they need no new simulation.
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import numpy as np

from r2se.data.io import atomic_savefig, atomic_write_bytes
from r2se.machine import describe

log = logging.getLogger("r2se.report")

KEYS = ("NC", "DAC", "TTC", "C", "EP", "PDMS")
# the paper's roadmap, then r2se's second specialist (the finetune stage): FT always on, FT_M behind its margin, and
# pick, the one of ID0 and FT_M the calibrate stage picked on a held-out sample
IDS = ("ID0", "ID1", "ID2", "ID3", "ID4", "FT", "FT_M", "pick")
BASELINE_ROWS = ("constant_velocity", "ego_mlp", "expert", "pdm_closed")


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_gpd(u: np.ndarray, tail_path: Path, sigma: float, out: Path) -> None:
    """Hard-case uncertainties (histogram), the fitted GPD density and the gate threshold."""
    from r2se.expansion.gpd import TailModel

    plt = _mpl()
    t = TailModel.load(tail_path)
    grid = np.linspace(0, max(u.max() * 1.5, 1e-9), 400)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    ax.hist(u, bins=max(5, len(u) // 3), density=True, alpha=0.5, label=f"hard-case U (n = {len(u)})")
    ax.plot(grid, t.pdf(grid), "r-", label=f"GPD xi = {t.params['xi']:.3f}, beta = {t.params['beta']:.3g}")
    cdf = t.cdf(grid)
    thr = grid[np.searchsorted(cdf, sigma)] if cdf[-1] >= sigma else grid[-1]
    ax.axvline(thr, color="k", ls="--", label=f"P_GPD(U) = sigma = {sigma} at U = {thr:.3g}")
    ax.set_xlabel("ensemble uncertainty U (Eq. 17)")
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    ax.set_title("GPD fit on the hard cases; specialist where P_GPD(U) > sigma")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_savefig(fig, out)
    plt.close(fig)


def read_rows(path: Path) -> dict[str, dict[str, dict]]:
    """per_scene.csv -> {planner: {token: row}} with floats for the sub-scores."""
    out: dict[str, dict[str, dict]] = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            for k in ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS"):
                r[k] = float(r[k])
            r["hard"] = r["hard"] == "True"
            out.setdefault(r["planner"], {})[r["token"]] = r
    return out


def _mean(rows: list[dict]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in KEYS}


def shift_stats(new: np.ndarray, old: np.ndarray) -> dict[str, float]:
    fail = old < 0.5
    return {"forget_rate": float(np.mean(new < old - 1e-9)), "improve_rate": float(np.mean(new > old + 1e-9)),
            "HIR": float(np.mean(new >= old + 0.5)), "HFR": float(np.mean(new <= old - 0.5)),
            "remaining_hard": float(np.mean(new[fail] < 0.5)) if fail.any() else 0.0,
            "generalist_failures": int(fail.sum())}


def change_stats(pdms_gen: np.ndarray, pdms_spec: np.ndarray, changed: np.ndarray, rank: np.ndarray,
                 margin: np.ndarray) -> dict:
    """Where the specialist's plan differs from the generalist's (``changed`` [N]): how many are better,
    worse or level by PDMS [N]; the share of the better and of the worse whose plan is the generalist's own
    second choice (``rank`` [N], 1-based under the generalist's policy; 0 = not known); and the median
    generalist top-two margin ``margin`` [N] (nats) where it is better, worse, and where the plan is kept."""
    changed = np.asarray(changed, dtype=bool)
    better = changed & (pdms_spec > pdms_gen + 1e-9)
    worse = changed & (pdms_spec < pdms_gen - 1e-9)

    def share(m: np.ndarray, r: int) -> float:
        return float(np.mean(rank[m] == r)) if m.any() and (rank[m] > 0).all() else float("nan")

    def med(m: np.ndarray) -> float:
        v = margin[m]
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else float("nan")

    return {"changed": int(changed.sum()), "better": int(better.sum()), "worse": int(worse.sum()),
            "level": int((changed & ~better & ~worse).sum()),
            "second_choice_share_better": share(better, 2), "second_choice_share_worse": share(worse, 2),
            "margin_median_better": med(better), "margin_median_worse": med(worse), "margin_median_kept": med(~changed)}


SMALL_LOSS, LARGE_LOSS = 0.05, 0.5  # per-scene PDMS drops (0-1 scale): "a little" and "a new failure"


def loss_anatomy(gen: dict[str, np.ndarray], spec: dict[str, np.ndarray]) -> dict:
    """Where a plan differs in PDMS from the generalist's, by how much and through which sub-score.

    ``gen``, ``spec``: per-scene sub-scores [N] (keys NC, DAC, DDC, TTC, EP, C, PDMS) of the generalist's
    and the other plan. Returns the number of scenes ``n``, the count and PDMS sum of the better and of the
    worse scenes (sum / n is their effect on the mean PDMS); the worse
    ones by size (< SMALL_LOSS, up to LARGE_LOSS, >= LARGE_LOSS); the share of the large losses with a
    drop of NC or TTC (a collision or a time-to-collision failure); the mean EP change where better; and
    the share of the total gain that comes with no change of a multiplier (NC, DAC, DDC)."""
    d = spec["PDMS"] - gen["PDMS"]
    better, worse = d > 1e-9, d < -1e-9
    large = worse & (d <= -LARGE_LOSS)
    mult = np.zeros(len(d), dtype=bool)
    for k in ("NC", "DAC", "DDC"):
        mult |= np.abs(spec[k] - gen[k]) > 1e-9
    safety_drop = (spec["NC"] < gen["NC"] - 1e-9) | (spec["TTC"] < gen["TTC"] - 1e-9)
    gain = float(d[better].sum())
    return {"n": int(len(d)), "better": int(better.sum()), "worse": int(worse.sum()), "gain_sum": gain,
            "loss_sum": float(d[worse].sum()),
            "loss_small": int((worse & (d > -SMALL_LOSS)).sum()),
            "loss_mid": int((worse & (d <= -SMALL_LOSS) & (d > -LARGE_LOSS)).sum()), "loss_large": int(large.sum()),
            "large_with_safety_drop": float(safety_drop[large].mean()) if large.any() else float("nan"),
            "ep_change_better": float((spec["EP"] - gen["EP"])[better].mean()) if better.any() else float("nan"),
            "gain_share_no_multiplier": float(d[better & ~mult].sum() / gain) if gain > 0 else float("nan")}


def write_report(run) -> dict:
    from r2se.expansion.gate import decide
    from r2se.expansion.gpd import TAILS, TailModel

    out = run.out / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = read_rows(run.out / "evaluate" / "per_scene.csv")
    tokens = sorted(rows["ID1"])
    hard = np.array([rows["ID1"][t]["hard"] for t in tokens])
    summary: dict = {}
    for name in IDS:
        if name in rows:
            rs = [rows[name][t] for t in tokens]
            summary[name] = {"test": _mean(rs), "hard": _mean([r for r, h in zip(rs, hard) if h])}
    summary["baselines"] = {n: {"test": _mean([rows[n][t] for t in tokens]),
                                "hard": _mean([rows[n][t] for t, h in zip(tokens, hard) if h])}
                            for n in BASELINE_ROWS if n in rows}
    fams = sorted({rows["ID1"][t]["family"] for t in tokens})
    summary["families"] = {n: {f: float(np.mean([rows[n][t]["PDMS"] for t in tokens if rows[n][t]["family"] == f]))
                               for f in fams} for n in list(IDS) + list(BASELINE_ROWS) if n in rows}
    g = np.array([rows["ID1"][t]["PDMS"] for t in tokens])
    shifts = {n: shift_stats(np.array([rows[n][t]["PDMS"] for t in tokens]), g) for n in IDS if n in rows and n != "ID1"}
    summary["forget_rate"] = shifts["ID0"]["forget_rate"]
    summary["shifts"] = shifts
    gate_rows = {r["token"]: r for r in csv.DictReader(open(run.out / "evaluate" / "gate.csv", newline=""))}
    u = np.array([float(gate_rows[t]["uncertainty"]) for t in tokens])
    use = np.array([gate_rows[t]["use_specialist"] == "1" for t in tokens])
    summary["specialist_share"] = float(use.mean())
    summary["fallback_share"] = float(1 - use.mean())
    gv = run.cfg.gate.ensemble  # the ensemble behind the gate: its always-on row is "the specialist" below
    sg = {k: np.array([rows[gv][t][k] for t in tokens]) for k in KEYS}
    s1 = {k: np.array([rows["ID1"][t][k] for t in tokens]) for k in KEYS}

    def mixed(mask: np.ndarray) -> dict:
        d = {k: float(np.where(mask, sg[k], s1[k]).mean()) for k in KEYS}
        d["hard_PDMS"] = float(np.where(mask, sg["PDMS"], s1["PDMS"])[hard].mean()) if hard.any() else float("nan")
        d["specialist_share"] = float(mask.mean())
        return d

    gc = run.cfg.gate
    sigma, doubt_min, margin_min = run.gate_params()  # chosen on the val split by the calibrate stage (or the config's)
    doubt = margin = None
    if doubt_min > 0:  # the gate's second condition, D > doubt_min, held at its chosen value in the sweeps below
        doubt = np.array([float(gate_rows[t].get("doubt", "nan")) for t in tokens])
    if margin_min > 0:  # the third, M > margin_min, likewise
        margin = np.array([float(gate_rows[t].get("margin", "nan")) for t in tokens])
    summary["tails"] = {}
    for kind in TAILS:
        t = TailModel.load(run.out / "calibrate" / f"tail_{kind}.json")
        summary["tails"][kind] = mixed(decide(t.cdf(u), sigma, gc.specialist_when, doubt, doubt_min, margin, margin_min))
    gpd = TailModel.load(run.out / "calibrate" / f"tail_{gc.tail}.json")
    p = gpd.cdf(u)
    summary["sigma_sweep"] = {f"{s:g}": mixed(decide(p, s, gc.specialist_when, doubt, doubt_min, margin, margin_min))
                              for s in run.cfg.sigma_sweep}
    summary["oracle_gate"] = mixed(sg["PDMS"] > s1["PDMS"])  # upper bound: the better of the two per scene
    summary["stage_seconds"] = {k: round(v, 1) for k, v in run.seconds.items()}
    done = {st: json.loads((run.out / st / "done.json").read_text())
            for st in dict.fromkeys([*run.seconds, "mine", "pretrain", "refine"])
            if (run.out / st / "done.json").exists()}  # every finished stage's marker, read once
    summary["platforms"] = {st: done[st].get("platform") for st in ("pretrain", "refine")}  # where they were trained
    summary["speed_probes"] = {st: d.get("speed_probe") for st, d in done.items()}
    summary["mine"] = done["mine"]
    summary["gate"] = {"sigma": sigma, "doubt_min": doubt_min, "margin_min": margin_min, "tail": gc.tail, "specialist_when": gc.specialist_when, "fit_on": gc.fit_on,
                       "sigma_chosen_on": "val" if gc.choose_sigma else "config", "ensemble": gv}
    summary["seed"] = run.cfg.seed
    summary["planner"] = run.cfg.planner
    spec = run.specialist()
    if spec is not None:
        summary["specialist"] = {k: v for k, v in spec.items() if k != "format"}
    from r2se.planner.checkpoint import git_commit

    summary["git_commit"] = git_commit()
    summary["story"] = story(run, tokens, rows, u, use)
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    _plots(run, out, summary, tokens, rows, s1, sg)
    pics = "\n".join(f"![{p.stem}]({p.name})" for p in sorted(out.glob("scene_*.png")))
    atomic_write_bytes(out / "report.md", (markdown(summary) + "\nMost improved / degraded test scenes (ID0 vs ID1, or "
                       f"{gv} vs ID1 where the gate kept the generalist everywhere; plans: generalist, specialist):\n\n"
                       + pics + "\n").encode())
    return summary


def story(run, tokens: list[str], rows: dict, u_test: np.ndarray, use: np.ndarray) -> dict:
    """What refinement did, case by case: the mined hard cases and the test failures with their
    ceilings (best-of-M PDMS: what choosing among the vocabulary can reach), fixed / broken counts,
    U on the hard, normal and test scenes, and how well U ranks the scenes where the specialist helps."""
    from r2se.bench.build import iter_scenes
    from r2se.eval.stats import auroc
    from r2se.sim.scorer import MetricCache

    man = run.manifest()
    gv = run.cfg.gate.ensemble  # the gated ensemble (ID4 by default), always on
    g = np.array([rows["ID1"][t]["PDMS"] for t in tokens])
    sg = np.array([rows[gv][t]["PDMS"] for t in tokens])
    s0 = np.array([rows["ID0"][t]["PDMS"] for t in tokens])
    fail = g < 0.5
    # ceilings of the test failures: every vocabulary candidate of those scenes scored (the PDM scorer)
    want = {t for t, f in zip(tokens, fail) if f}
    voc = run.vocab().poses
    ceil = {}
    for sc in iter_scenes(run.cfg.data_dir, "test"):
        if sc.token in want:
            ceil[sc.token] = float(MetricCache(sc).score(voc).PDMS.max())
    c = np.array([ceil.get(t, np.nan) for t, f in zip(tokens, fail) if f])
    out = {"mined": {"hard": man["counts"]["hard"], "hard_generalist_pdms": man["hard_pdms"],
                     "hard_ceiling": man.get("hard_ceiling"), **man.get("failures", {})},
           "test_failures": {"n": int(fail.sum()), "ceiling_mean": float(np.nanmean(c)) if len(c) else float("nan"),
                             "ceiling_ge_0.8": int((c >= 0.8).sum()),
                             f"fixed_{gv}": int((fail & (sg >= 0.5)).sum()), "fixed_ID0": int((fail & (s0 >= 0.5)).sum()),
                             f"broken_{gv}": int((~fail & (sg < 0.5)).sum()), "broken_ID0": int((~fail & (s0 < 0.5)).sum())}}
    cal = run.out / "calibrate"
    u = {"test": u_test, "test_failures": u_test[fail]}
    if (cal / "u_hard.npy").exists():
        u["calibration_hard"] = np.load(cal / "u_hard.npy")
    gate_file = cal / "gate.json"
    if (cal / "u_val.npy").exists() and gate_file.exists():
        uv = np.load(cal / "u_val.npy")
        hv = json.loads(gate_file.read_text()).get("hard_val_index")
        if hv is not None:
            m = np.zeros(len(uv), dtype=bool)
            m[np.asarray(hv, dtype=np.int64)] = True
            u["val_hard"], u["val_normal"] = uv[m], uv[~m]
    out["uncertainty"] = {k: {"mean": float(np.mean(v)), "median": float(np.median(v)), "n": int(len(v))}
                          for k, v in u.items() if len(v)}
    from r2se.planner.checkpoint import read_checkpoint

    grads = {}
    for v in ("ID4", "ID2", "ID3"):
        f = run.out / "refine" / v / "adapters.safetensors"
        if f.exists():
            last = read_checkpoint(f)[2]["history"][-1]
            grads[v] = {k[len("gradnorm_"):]: last[k] for k in last if k.startswith("gradnorm_")}
    out["gradient_norms_last_epoch"] = grads
    gate_rows = {r["token"]: r for r in csv.DictReader(open(run.out / "evaluate" / "gate.csv", newline=""))}
    if "specialist_rank" in next(iter(gate_rows.values())):  # evaluations written before 2026-12-22 lack it
        gr = [gate_rows[t] for t in tokens]
        out["changes"] = change_stats(g, sg, np.array([r["generalist_choice"] != r["specialist_choice"] for r in gr]),
                                      np.array([int(r["specialist_rank"]) for r in gr]),
                                      np.array([float(r["generalist_margin"]) for r in gr]))
    cols = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")
    out[f"losses_{gv}"] = loss_anatomy({k: np.array([rows["ID1"][t][k] for t in tokens]) for k in cols},
                                       {k: np.array([rows[gv][t][k] for t in tokens]) for k in cols})
    out["gate"] = {"auroc_specialist_better": auroc(u_test, sg > g + 1e-9),
                   "auroc_generalist_fails": auroc(u_test, fail),
                   "specialist_share_on_failures": float(use[fail].mean()) if fail.any() else float("nan"),
                   "specialist_share_elsewhere": float(use[~fail].mean()) if (~fail).any() else float("nan")}
    return out


def _plots(run, out: Path, summary: dict, tokens, rows, s1, sg) -> None:
    import shutil

    from r2se.bench.stats import find_scene
    from r2se.bench.show import draw_scene

    shutil.copyfile(run.out / "calibrate" / "gpd_fit.png", out / "gpd_fit.png")
    plt = _mpl()
    sw = summary["sigma_sweep"]
    xs = [float(s) for s in sw]
    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=110)
    ax.plot(xs, [100 * sw[s]["PDMS"] for s in sw], "o-", label="test PDMS (ID0)")
    ax.axhline(100 * summary["ID1"]["test"]["PDMS"], color="gray", ls="--", label="generalist (ID1)")
    ax.set_xlabel("sigma")
    ax.set_ylabel("PDMS x100")
    ax2 = ax.twinx()
    ax2.plot(xs, [100 * sw[s]["specialist_share"] for s in sw], "s:", color="tab:orange", label="specialist share %")
    ax2.set_ylabel("specialist share [%]")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=3, frameon=False)
    fig.tight_layout()
    atomic_savefig(fig, out / "sigma_sweep.png")
    plt.close(fig)
    d0 = np.array([rows["ID0"][t]["PDMS"] for t in tokens]) - s1["PDMS"]
    if not np.any(np.abs(d0) > 1e-9):  # the gate kept the generalist everywhere: show what the specialist would change
        d0 = sg["PDMS"] - s1["PDMS"]
    order = np.argsort(d0, kind="stable")
    picks = [("improved", i) for i in order[::-1][:3] if d0[i] > 1e-9] + \
        [("degraded", i) for i in order[:3] if d0[i] < -1e-9]
    gen_plans = {r["token"]: r for r in csv.DictReader(open(run.out / "evaluate" / "gate.csv", newline=""))}
    plans_of = _test_plans(run, gen_plans)
    for n, (what, i) in enumerate(picks):
        t = tokens[i]
        scene = find_scene(run.cfg.data_dir, t)
        gr = gen_plans[t]
        plans = plans_of[t]
        pd = np.array([s1["PDMS"][i], sg["PDMS"][i]])
        title = (f"{what}: {t}\ngeneralist PDMS {pd[0]:.2f} vs specialist {pd[1]:.2f}; "
                 f"gate {'specialist' if gr['use_specialist'] == '1' else 'generalist'} (U = {float(gr['uncertainty']):.3g})")
        draw_scene(scene, out / f"scene_{what}_{n}.png", candidates=plans, pdms=pd, title=title,
                   labels=["generalist (ID1)", f"specialist ({run.cfg.gate.ensemble})"])


def _test_plans(run, gate_rows: dict[str, dict]) -> dict[str, np.ndarray]:
    """{token: [2, 8, 3]} the generalist's (ID1) and the gated specialist's (``gate.ensemble``) test plans: from
    ``evaluate/plans.npz`` (a planner with its own plans has no vocabulary choice), else, for an
    evaluation written before that file existed, the vocabulary entries of ``gate.csv``."""
    pf = run.out / "evaluate" / "plans.npz"
    if pf.exists():
        with np.load(pf) as z:
            sp = z[run.cfg.gate.ensemble]
            return {str(t): np.stack([g, s]) for t, g, s in zip(z["tokens"], z["ID1"], sp)}
    voc = run.vocab().poses
    return {t: np.stack([voc[int(r["generalist_choice"])], voc[int(r["specialist_choice"])]])
            for t, r in gate_rows.items()}


def _table(rows: dict[str, dict], keys=KEYS) -> list[str]:
    lines = ["| | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for name, d in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(d[k]) for k in keys) + " |")
    return lines


def _fmt(v) -> str:
    if isinstance(v, dict):
        return f"{100 * v['mean']:.1f} ± {100 * v['std']:.1f}"
    return f"{100 * v:.1f}"


def findings(s: dict) -> str:
    """A short paragraph of what this run shows, generated from its numbers (test split)."""
    def pd(k: str, sub: str = "test") -> float:
        return 100 * s[k][sub]["PDMS"]

    gv = s.get("gate", {}).get("ensemble", "ID4")  # the ensemble behind the gate
    d0, d0h = pd("ID0") - pd("ID1"), pd("ID0", "hard") - pd("ID1", "hard")
    d4 = pd(gv) - pd("ID1")
    verb = "improves on" if d0 > 0.05 else ("matches" if abs(d0) <= 0.05 else "falls short of")
    out = [f"**Findings (seed {s.get('seed')}, test split).** Gated R2SE (ID0) scores {pd('ID0'):.1f} PDMS and "
           f"{verb} the pretrained planner (ID1, {pd('ID1'):.1f}): {d0:+.1f}; on the hard subset "
           f"{pd('ID0', 'hard'):.1f} vs {pd('ID1', 'hard'):.1f} ({d0h:+.1f}). The always-on specialist ({gv}) "
           f"scores {pd(gv):.1f} ({d4:+.1f})"]
    if pd(gv) > pd("ID0") + 0.05:
        out.append(f", so on this seed the gate cost {pd(gv) - pd('ID0'):.1f} PDMS against using the specialist "
                   "everywhere")
    elif pd("ID0") > pd(gv) + 0.05:
        out.append(f"; the gate adds {pd('ID0') - pd(gv):.1f} by falling back to the generalist")
    sh = s.get("shifts", {}).get("ID0", {})
    gate = s.get("gate", {})
    out.append(f". The gate gives {100 * s['specialist_share']:.0f} % of the test scenes to the specialist (sigma "
               f"{gate.get('sigma')}, chosen on {gate.get('sigma_chosen_on', '?')}); against ID1, ID0 lowers the PDMS "
               f"of {100 * sh.get('forget_rate', float('nan')):.1f} % of the scenes (forget rate) and raises it on "
               f"{100 * sh.get('improve_rate', float('nan')):.1f} %.")
    tf = (s.get("story") or {}).get("test_failures")
    if tf:
        out.append(f" Of the {tf['n']} test scenes ID1 fails (PDMS < 0.5), ID0 fixes {tf['fixed_ID0']} and breaks "
                   f"{tf['broken_ID0']} that ID1 passed.")
    sp = s.get("specialist")
    if sp and "pick" in s:
        on = sp.get("heldout", sp.get("val", {}))
        out.append(f" The second specialist, the whole planner fine-tuned with the same objective behind its margin "
                   f"(FT_M), scores {pd('FT_M'):.1f} (FT always on {pd('FT'):.1f}, forget "
                   f"{100 * s['shifts']['FT']['forget_rate']:.1f} %). On the {sp['picked_on']} sample "
                   f"({on.get('scenes', '?')} scenes) ID0 scored {100 * on.get('PDMS_ID0', float('nan')):.1f} and FT_M "
                   f"{100 * on.get('PDMS_FT_M', float('nan')):.1f} (forget {100 * on.get('forget_FT_M', float('nan')):.1f} "
                   f"%), so the run picked {sp['picked']}: {pd('pick'):.1f} on test ({pd('pick') - pd('ID1'):+.1f} over "
                   f"ID1).")
    best = max((k for k in IDS if k in s and k != "pick"), key=lambda k: s[k]["test"]["PDMS"])
    out.append(f" Best row on test (known only after the fact): {best} ({pd(best):.1f}).")
    return "".join(out)


DEFINITIONS = ("Definitions (per test scene, against ID1): forget rate = share of scenes whose PDMS drops; "
               "improve rate = share whose PDMS rises; HIR / HFR = share that gains / loses at least 0.5; remaining "
               "hard = share of ID1's failures (PDMS < 0.5) that still fail. Hard subset: the benchmark's "
               "navsafe-like hard scenes.")


def markdown(s: dict) -> str:
    planner = s.get("planner", "generalist")
    gv = s.get("gate", {}).get("ensemble", "ID4")  # the ensemble behind the gate
    lines = [f"# R2SE run report (seed {s.get('seed')})", "", findings(s), "",
             f"Refined planner: `{planner}` (ID1: it as pretrained; 'generalist' below means this planner).", "",
             "Roadmap (x100): ID1 IL | ID2 IL + GRPO-cost | ID3 GRPO-cost + RL, no IL | ID4 IL + cost + RL | "
             f"ID0 {gv} + expansion" + (" | FT the whole planner fine-tuned with the RL objective | FT_M FT behind its "
                                       "margin | pick ID0 or FT_M, picked on the held-out sample" if "pick" in s else ""),
             "", "**test**", ""]
    lines += _table({k: s[k]["test"] for k in IDS if k in s})
    lines += ["", "**hard subset of test**", ""]
    lines += _table({k: s[k]["hard"] for k in IDS if k in s})
    lines += ["", "**baselines (test; the last column: PDMS on the hard subset)**", ""]
    bt = _table({k: v["test"] for k, v in s["baselines"].items()})
    bt[0] += " hard PDMS |"
    bt[1] += "---|"
    for i, k in enumerate(s["baselines"], start=2):
        bt[i] += f" {100 * s['baselines'][k]['hard'].get('PDMS', float('nan')):.1f} |"
    lines += bt
    fam = s.get("families") or {}
    if fam:
        fs_ = sorted(next(iter(fam.values())))
        lines += ["", "**PDMS per scenario family (test)**", "", "| | " + " | ".join(fs_) + " |",
                  "|---|" + "---|" * len(fs_)]
        lines += [f"| {n} | " + " | ".join(f"{100 * v[f]:.1f}" for f in fs_) + " |" for n, v in fam.items()]
    lines += ["", "**against the generalist (test)**", "",
              "| | forget rate | improve rate | HIR | HFR | remaining hard |", "|---|---|---|---|---|---|"]
    for k, v in s["shifts"].items():
        lines.append(f"| {k} | {100 * v['forget_rate']:.1f}% | {100 * v['improve_rate']:.1f}% | {100 * v['HIR']:.1f}% | "
                     f"{100 * v['HFR']:.1f}% | {100 * v['remaining_hard']:.1f}% of {v['generalist_failures']} |")
    g = s["gate"]
    lines += ["", DEFINITIONS, "",
              f"Gate: {g['tail']} tail fitted on the {g['fit_on']} hard cases, sigma {g['sigma']} (chosen on "
              f"{g['sigma_chosen_on']}), specialist when the tail CDF of U is {g['specialist_when'].split('_')[1]} "
              f"sigma" + (f" and its doubt of the generalist's plan D > {g['doubt_min']:g}" if g.get("doubt_min") else "")
              + (f" and it prefers its own plan by M > {g['margin_min']:g} nats" if g.get("margin_min") else "")
              + f"; specialist share {100 * s['specialist_share']:.1f}%, fallback share "
              f"{100 * s['fallback_share']:.1f}%.", "", "**tail distributions (same sigma)**", "",
              "| tail | PDMS | hard PDMS | specialist share |", "|---|---|---|---|"]
    for k, v in s["tails"].items():
        lines.append(f"| {k} | {100 * v['PDMS']:.1f} | {100 * v['hard_PDMS']:.1f} | {100 * v['specialist_share']:.1f}% |")
    lines.append(f"| oracle (better of the two per scene) | {100 * s['oracle_gate']['PDMS']:.1f} | "
                 f"{100 * s['oracle_gate']['hard_PDMS']:.1f} | {100 * s['oracle_gate']['specialist_share']:.1f}% |")
    lines += ["", "**sigma sweep (GPD)**", "", "| sigma | PDMS | hard PDMS | specialist share |", "|---|---|---|---|"]
    for k, v in s["sigma_sweep"].items():
        lines.append(f"| {k} | {100 * v['PDMS']:.1f} | {100 * v['hard_PDMS']:.1f} | {100 * v['specialist_share']:.1f}% |")
    st = s.get("story")
    if st:
        mi, tf, gt = st["mined"], st["test_failures"], st["gate"]
        lines += ["", "**What refinement did**", "",
                  f"- Mined {mi['hard']} training hard cases: generalist PDMS {100 * mi['hard_generalist_pdms']:.1f}, "
                  f"ceiling (best of the vocabulary) {100 * (mi.get('hard_ceiling') or float('nan')):.1f}; the "
                  f"generalist fails {mi.get('generalist_failures', '?')} training scenes, "
                  f"{mi.get('fixable_failures', '?')} of them fixable (ceiling >= 0.8).",
                  f"- Test failures of the generalist: {tf['n']}, ceiling {100 * tf['ceiling_mean']:.1f} "
                  f"({tf['ceiling_ge_0.8']} with a plan >= 0.8). Fixed: {gv} {tf[f'fixed_{gv}']}, ID0 {tf['fixed_ID0']}; "
                  f"broken (pass -> fail): {gv} {tf[f'broken_{gv}']}, ID0 {tf['broken_ID0']}.",
                  "- Ensemble disagreement U (mean / median x1e3): " + "; ".join(
                      f"{k} {1e3 * v['mean']:.2f} / {1e3 * v['median']:.2f} (n {v['n']})"
                      for k, v in st["uncertainty"].items()) + ".",
                  f"- Gate: AUROC of U for 'the specialist is better' {gt['auroc_specialist_better']:.2f}, for 'the "
                  f"generalist fails' {gt['auroc_generalist_fails']:.2f}; the specialist plans "
                  f"{100 * gt['specialist_share_on_failures']:.0f}% of the failures and "
                  f"{100 * gt['specialist_share_elsewhere']:.0f}% of the other scenes."]
        la = st.get(f"losses_{gv}")
        if la and la["worse"]:
            lines.append(
                f"- Where {gv} is worse than the generalist ({la['worse']} test scenes, {100 * la['loss_sum'] / la['n']:+.2f} "
                f"on the mean test PDMS): {la['loss_small']} lose less than {SMALL_LOSS:g}, {la['loss_mid']} up to "
                f"{LARGE_LOSS:g} and {la['loss_large']} {LARGE_LOSS:g} or more (new failures; "
                f"{100 * la['large_with_safety_drop']:.0f}% of these with a collision or TTC drop). Where it is better "
                f"({la['better']} scenes, {100 * la['gain_sum'] / la['n']:+.2f}), EP changes by {la['ep_change_better']:+.2f} on "
                f"average, and {100 * la['gain_share_no_multiplier']:.0f}% of the gain comes with no change of NC, DAC "
                "or DDC.")
        ch = st.get("changes")
        if ch and ch["changed"]:
            lines.append(
                f"- {gv} changes the generalist's plan on {ch['changed']} test scenes: {ch['better']} better, "
                f"{ch['worse']} worse, {ch['level']} level. Its plan is the generalist's own second choice on "
                f"{100 * ch['second_choice_share_better']:.0f}% of the better and {100 * ch['second_choice_share_worse']:.0f}% "
                f"of the worse; the generalist's top-two margin (median, nats) is {ch['margin_median_better']:.3f} where "
                f"the change helps, {ch['margin_median_worse']:.3f} where it hurts, {ch['margin_median_kept']:.3f} where "
                "the plan is kept.")
        for v, gn in st.get("gradient_norms_last_epoch", {}).items():
            if gn:
                lines.append(f"- {v} gradient norms (last epoch's first step): " +
                             ", ".join(f"{k} {val:.2f}" for k, val in gn.items()))
    plat = (s.get("platforms") or {}).get("pretrain") or {}
    probes = s.get("speed_probes") or {}
    groups: dict[str, list[str]] = {}  # stages run by one invocation share its probe
    for st, p in probes.items():
        if p:
            groups.setdefault(describe(p), []).append(st)
    probe_line = "; ".join(f"{', '.join(sts)}: {text}" for text, sts in groups.items())
    lines += ["", "Stage seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in s["stage_seconds"].items()) + ".",
              *([f"Speed probe when each stage ran (r2se.machine; larger is slower): {probe_line}."] if probe_line else []),
              f"Trained on: {plat.get('cpu', '?')} ({plat.get('cpu_capability', '?')}, torch {plat.get('torch', '?')}, "
              f"{plat.get('threads', '?')} threads); commit {s.get('git_commit', '?')}.", "", "![GPD fit](gpd_fit.png)", "",
              "![sigma sweep](sigma_sweep.png)", ""]
    return "\n".join(lines) + "\n"


def aggregate(run_dirs: list[Path], out: Path) -> dict:
    """Mean and std over seeds of every roadmap row and baseline; ``out/summary.json`` + ``out/report.md``."""
    runs = [json.loads((Path(d) / "report" / "summary.json").read_text()) for d in run_dirs]
    agg: dict = {"seeds": [r["seed"] for r in runs], "runs": [str(d) for d in run_dirs]}

    def ms(vals):
        return {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "values": [float(v) for v in vals]}

    for name in IDS:
        if all(name in r for r in runs):
            agg[name] = {sub: {k: ms([r[name][sub][k] for r in runs]) for k in KEYS} for sub in ("test", "hard")}
    agg["baselines"] = {n: {"test": {k: ms([r["baselines"][n]["test"][k] for r in runs]) for k in KEYS}}
                        for n in runs[0]["baselines"]}
    diff = [r["ID0"]["test"]["PDMS"] - r["ID1"]["test"]["PDMS"] for r in runs]
    dhard = [r["ID0"]["hard"]["PDMS"] - r["ID1"]["hard"]["PDMS"] for r in runs]
    agg["ID0_minus_ID1"] = {"test_PDMS": ms(diff), "hard_PDMS": ms(dhard)}
    for k in ("forget_rate", "specialist_share", "fallback_share"):
        agg[k] = ms([r[k] for r in runs])
    agg["forget_rates"] = {n: ms([r["shifts"][n]["forget_rate"] for r in runs]) for n in IDS
                           if n != "ID1" and all(n in r.get("shifts", {}) for r in runs)}
    if all("specialist" in r for r in runs):  # the finetune stage: which system each seed picked, and where
        agg["picked"] = [r["specialist"]["picked"] for r in runs]
        agg["picked_on"] = [r["specialist"]["picked_on"] for r in runs]
    loaded = load_test_pdms(run_dirs)  # every run's per_scene.csv, read once
    gated = {r.get("gate", {}).get("ensemble", "ID4") for r in runs}
    if len(gated) > 1:
        raise ValueError(f"the runs gate different ensembles ({', '.join(sorted(gated))}): aggregate runs of one "
                         "gate.ensemble at a time")
    gv = gated.pop()
    agg["gate_ensemble"] = gv
    agg["paired"] = paired_differences(run_dirs, loaded=loaded, gated=gv)
    agg["per_log"] = per_log_differences(run_dirs, loaded=loaded)
    agg["stage_seconds"] = [r["stage_seconds"] for r in runs]
    agg["speed_probes"] = [r.get("speed_probes") for r in runs]
    anatomy = [(r.get("story") or {}).get(f"losses_{gv}") for r in runs]
    if all(anatomy):  # reports written before 2026-12-23 lack it
        agg[f"losses_{gv}"] = anatomy
    agg["platforms"] = [r.get("platforms", {}).get("pretrain") for r in runs]
    mixed_platforms = _mixed_platforms(agg["platforms"])
    if mixed_platforms:
        log.warning("%s", mixed_platforms)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "summary.json", json.dumps(agg, indent=2).encode())
    lines = [f"# R2SE over seeds {agg['seeds']} (mean ± std, x100)", "", "**test**", ""]
    lines += _table({k: agg[k]["test"] for k in IDS if k in agg})
    lines += ["", "**hard subset**", ""] + _table({k: agg[k]["hard"] for k in IDS if k in agg})
    lines += ["", "**baselines (test)**", ""] + _table({k: v["test"] for k, v in agg["baselines"].items()})
    d = agg["ID0_minus_ID1"]
    lines += ["", f"ID0 - ID1: test PDMS {100 * d['test_PDMS']['mean']:+.2f} ± {100 * d['test_PDMS']['std']:.2f}, "
              f"hard PDMS {100 * d['hard_PDMS']['mean']:+.2f} ± {100 * d['hard_PDMS']['std']:.2f}; forget rate "
              f"{100 * agg['forget_rate']['mean']:.1f} ± {100 * agg['forget_rate']['std']:.1f}%; specialist share "
              f"{100 * agg['specialist_share']['mean']:.1f}%", ""]
    if agg["forget_rates"]:
        lines += ["Forget rate on test (mean ± std over seeds): " + ", ".join(
            f"{n} {100 * v['mean']:.1f} ± {100 * v['std']:.1f}%" for n, v in agg["forget_rates"].items()) + ".", ""]
    if "picked" in agg:
        lines += [f"Picked per seed (on {', '.join(sorted(set(agg['picked_on'])))}): " + ", ".join(
            f"seed {s} {p}" for s, p in zip(agg["seeds"], agg["picked"])) + ".", ""]
    lines += ["**Paired per-scene differences** (x100 PDMS; mean over seeds and scenes, bootstrap 95 % interval "
              "over scenes; 'failures': the scenes where that seed's generalist scores < 0.5; 'oracle gate': per "
              f"scene the better of ID1 and {gv}, the most any gate between the two can give; 'by log and seed': "
              "the test interval when whole logs and the seeds are resampled, the wider and more honest one)", ""]
    with_logs = any("test_by_log_and_seed" in v for v in agg["paired"].values())
    lines += ["| difference | test | rule hard subset | generalist failures |" + (" test, by log and seed |" if with_logs else ""),
              "|---|---|---|---|" + ("---|" if with_logs else "")]
    for pair, v in agg["paired"].items():
        cols = [v["test"], v["hard"], v["failures"]] + ([v["test_by_log_and_seed"]] if with_logs else [])
        cells = [f"{100 * c['mean']:+.2f} [{100 * c['lo']:+.2f}, {100 * c['hi']:+.2f}] (n {c['n']})" for c in cols]
        lines.append(f"| {pair} | " + " | ".join(cells) + " |")
    lines.append("")
    if agg["per_log"]:
        plot_per_log(agg["per_log"], out / "per_log.png")
        lines += ["**The logs that move the result most** (test; a log's contribution to the pooled mean, x100 "
                  "PDMS, and its mean per seed; the scenes of one log are not independent)", "",
                  "| difference | log | scenes | contribution | per seed |", "|---|---|---|---|---|"]
        for pair, rows in agg["per_log"].items():
            for r in sorted(rows, key=lambda r: -abs(r["contribution"]))[:5]:
                lines.append(f"| {pair} | {r['log']} | {r['scenes']} | {100 * r['contribution']:+.2f} | "
                             + " / ".join(f"{100 * v:+.1f}" for v in r["per_seed"]) + " |")
        lines += ["", "![per log](per_log.png)", ""]
    if f"losses_{gv}" in agg:
        lines += [f"**Where {gv} is worse than the generalist, per seed** (test; effects on the mean PDMS, x100)", "",
                  f"| seed | worse | < {SMALL_LOSS:g} / to {LARGE_LOSS:g} / >= {LARGE_LOSS:g} | large, with an NC or TTC drop "
                  "| effect | better | effect | EP change where better |", "|---|---|---|---|---|---|---|---|"]
        for seed, a in zip(agg["seeds"], agg[f"losses_{gv}"]):
            lines.append(f"| {seed} | {a['worse']} | {a['loss_small']} / {a['loss_mid']} / {a['loss_large']} | "
                         f"{100 * a['large_with_safety_drop']:.0f} % | {100 * a['loss_sum'] / a['n']:+.2f} | {a['better']} | "
                         f"{100 * a['gain_sum'] / a['n']:+.2f} | {a['ep_change_better']:+.2f} |")
        lines.append("")
    if mixed_platforms:
        lines += [f"**Warning:** {mixed_platforms}", ""]
    atomic_write_bytes(out / "report.md", "\n".join(lines).encode())
    return agg


# ID3 - ID1 and ID4 - ID3 (no imitation kept, and what keeping it adds) since 2026-12-22
PAIRS = (("ID0", "ID1"), ("ID4", "ID1"), ("ID4", "ID2"), ("ID0", "ID4"), ("ID3", "ID1"), ("ID4", "ID3"),
         ("FT_M", "ID0"), ("pick", "ID1"), ("pick", "ID0"))  # the last three where the runs have a finetune stage
# the oracle gate (per scene the better of ID1 and ID4) minus ID1: the upper bound of ID0 - ID1 (2026-12-22)
ORACLE_PAIR = "oracle gate - ID1"


def paired_differences(run_dirs: list[Path], n_boot: int = 10000, loaded: tuple | None = None,
                       gated: str = "ID4") -> dict:
    """{'A - B': {'test' | 'hard' | 'failures' [| 'test_by_log_and_seed']: paired_bootstrap result}}
    over the runs' test scenes. The first three resample scenes with the seeds fixed; the fourth, when
    per_scene.csv names each scene's log, resamples whole logs and the seeds. ``loaded``: the runs'
    ``load_test_pdms``, when the caller has read them already; ``gated``: the ensemble behind the runs' gate
    (``gate.ensemble``), whose oracle gate is reported and, when it is not ID4, ID0 - it."""
    from r2se.eval.stats import paired_bootstrap

    _, hard, logs, pdms = loaded or load_test_pdms(run_dirs)
    fail = pdms["ID1"] < 0.5  # [S, N]
    by_log = all(logs)

    def cells(d: np.ndarray) -> dict:
        out = {"test": paired_bootstrap(d, n_boot=n_boot),
               "hard": paired_bootstrap(d, np.broadcast_to(hard, d.shape), n_boot=n_boot),
               "failures": paired_bootstrap(d, fail, n_boot=n_boot)}
        if by_log:  # logs and seeds resampled: scenes of one log are not independent, seeds are draws too
            out["test_by_log_and_seed"] = paired_bootstrap(d, n_boot=n_boot, groups=np.array(logs),
                                                           resample_seeds=True)
        return out

    pairs = PAIRS + ((("ID0", gated),) if gated != "ID4" else ())
    out = {f"{a} - {b}": cells(pdms[a] - pdms[b]) for a, b in pairs if a in pdms and b in pdms}
    if "ID1" in pdms and gated in pdms:  # the most any gate between the two can give: the better plan per scene
        out[ORACLE_PAIR] = cells(np.maximum(pdms[gated], pdms["ID1"]) - pdms["ID1"])
    return out


def load_test_pdms(run_dirs: list[Path]) -> tuple[list[str], np.ndarray, list[str], dict[str, np.ndarray]]:
    """(tokens [N], hard [N], logs [N], {ID: PDMS [S, N]}) of the runs' test scenes, sorted by token.
    ``logs`` are "" for runs whose per_scene.csv predates its log column (2026-12-22)."""
    per = [read_rows(Path(d) / "evaluate" / "per_scene.csv") for d in run_dirs]
    tokens = sorted(per[0]["ID1"])
    if any(sorted(p["ID1"]) != tokens for p in per):
        raise ValueError("paired differences need the same test scenes in every run")
    hard = np.array([per[0]["ID1"][t]["hard"] for t in tokens])
    logs = [per[0]["ID1"][t].get("log") or "" for t in tokens]
    pdms = {n: np.array([[p[n][t]["PDMS"] for t in tokens] for p in per]) for n in IDS if all(n in p for p in per)}
    return tokens, hard, logs, pdms


PER_LOG_PAIRS = (("ID4", "ID1"), ("ID0", "ID1"))


def per_log_differences(run_dirs: list[Path], loaded: tuple | None = None) -> dict[str, list[dict]]:
    """{'A - B': [{'log', 'scenes', 'per_seed' [S], 'contribution'}]} for ID4 - ID1 and ID0 - ID1.

    ``per_seed`` is the mean difference over the log's test scenes in each seed; ``contribution`` is
    the log's share of the pooled mean (its cells' sum over all S x N cells), so the contributions add
    up to the pooled mean. Sorted by contribution, most negative first; {} without a log column.
    ``loaded`` as in ``paired_differences``."""
    _, _, logs, pdms = loaded or load_test_pdms(run_dirs)
    if not all(logs):
        return {}
    labels = np.array(logs)
    out = {}
    for a, b in PER_LOG_PAIRS:
        if a not in pdms or b not in pdms:
            continue
        d = pdms[a] - pdms[b]  # [S, N]
        rows = [{"log": str(g), "scenes": int((labels == g).sum()),
                 "per_seed": [float(v) for v in d[:, labels == g].mean(axis=1)],
                 "contribution": float(d[:, labels == g].sum() / d.size)} for g in np.unique(labels)]
        out[f"{a} - {b}"] = sorted(rows, key=lambda r: r["contribution"])
    return out


def plot_per_log(per_log: dict[str, list[dict]], out: Path) -> None:
    """Per log, the mean difference in each seed (dots) and over the seeds (bar), one panel per pair."""
    plt = _mpl()
    pairs = list(per_log)
    n_logs = max(len(v) for v in per_log.values())
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 0.22 * n_logs + 1.4), dpi=110,
                             sharey=True, squeeze=False)
    order = [r["log"] for r in per_log[pairs[0]]]  # the first pair's order, most negative first
    for ax, pair in zip(axes[0], pairs):
        by = {r["log"]: r for r in per_log[pair]}
        ys = np.arange(len(order))
        means = [100 * np.mean(by[g]["per_seed"]) for g in order]
        ax.barh(ys, means, color=["tab:red" if m < 0 else "tab:green" for m in means], alpha=0.35)
        for y, g in zip(ys, order):
            ax.plot([100 * v for v in by[g]["per_seed"]], [y] * len(by[g]["per_seed"]), "k.", ms=3)
        ax.axvline(0, color="gray", lw=0.8)
        ax.set_yticks(ys, order, fontsize=6)
        ax.set_xlabel(f"{pair}, mean over the log's scenes [PDMS x100]", fontsize=7)
        ax.set_title(f"{pair}: bar = mean over seeds, dots = seeds", fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out)
    plt.close(fig)


def _mixed_platforms(platforms: list[dict | None]) -> str:
    """A sentence when the runs' generalists were trained on different float kernels (or on an
    unrecorded platform), else ""."""
    from r2se.planner.checkpoint import same_kernels

    if len(platforms) < 2 or all(same_kernels(platforms[0], p) for p in platforms[1:]):
        return ""
    if not all(platforms):
        return (f"{sum(not p for p in platforms)} of {len(platforms)} runs have no recorded compute platform "
                "(made before r2se recorded it): their float kernels may differ, and then their spread mixes seeds "
                "and kernels")
    seen = sorted({f"{p['cpu_capability']} / torch {p['torch']} / {p['threads']} threads" for p in platforms})
    return ("the runs were trained on different compute platforms (" + "; ".join(seen) + "): "
            "their spread mixes seeds and float kernels")
