"""Run planners over a split: a per-scene CSV of all sub-scores, a summary, a table like the paper's.

Every planner's plan of a scene is scored in one call against the scene's reference (NAVSIM
``pdm_score`` semantics), so adding planners costs little. Means are over scenes (the benchmark
number is the mean of per-scene PDMS, not the formula applied to mean sub-scores).
"""

from __future__ import annotations

import csv
import io
import json
import logging
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from r2se.data.io import atomic_write_bytes
from r2se.data.scene import Scene
from r2se.sim.pdms import SUBSCORES
from r2se.sim.scorer import MetricCache

TABLE_KEYS = ("NC", "DAC", "TTC", "C", "EP", "PDMS")
EPDMS_KEYS = ("TLC", "LK", "HC", "EPDMS")  # added by metric="epdms" (NAVSIM v2, r2se.sim.epdms)
log = logging.getLogger("r2se.eval")


def _plan_or_reason(planner: Callable[[Scene], np.ndarray], scene: Scene) -> tuple[np.ndarray, str]:
    """The planner's plan [8, 3] of ``scene``, or a NaN plan (scored 0) and the reason it failed."""
    from r2se.sim.rollout import PLAN_POSES, call_planner

    try:
        plan, why = call_planner(planner, scene, passthrough=(NoPlan,))
    except NoPlan:
        return np.full((PLAN_POSES, 3), np.nan), "no_plan"
    return (plan, "") if plan is not None else (np.full((PLAN_POSES, 3), np.nan), why)


def score_planners(scenes: Iterable[Scene], planners: dict[str, Callable[[Scene], np.ndarray]],
                   metric: str = "pdms") -> list[dict]:
    """One row per (scene, planner): token, family, hard, planner and every sub-score. A planner that
    raises or returns a plan of the wrong shape scores 0 on that scene with the reason in ``reason``."""
    rows = []
    names = list(planners)
    for scene in scenes:
        got = [_plan_or_reason(planners[n], scene) for n in names]
        plans = np.stack([p for p, _ in got])
        cache = MetricCache(scene)
        table = cache.score(plans)
        v2 = None
        if metric == "epdms":
            from r2se.sim.epdms import EPDMSScorer

            v2 = EPDMSScorer(cache).score(plans)
        meta = scene.meta or {}
        for i, n in enumerate(names):
            row = {"token": scene.token, "family": meta.get("family", ""), "hard": bool(meta.get("hard", False)),
                   "planner": n, "log": scene.log or ""}
            row.update({k: float(getattr(table, k)[i]) for k in SUBSCORES})
            if v2 is not None:
                row.update({k: float(v2[k][i]) for k in EPDMS_KEYS})
            row["reason"] = got[i][1] or table.reason[i]
            rows.append(row)
    return rows


def summarize(rows: list[dict]) -> dict:
    """{planner: {subset: {NC, DAC, DDC, TTC, EP, C, PDMS, scenes}}}, subsets: all, hard, each family."""
    groups: dict = defaultdict(lambda: defaultdict(list))
    for r in rows:
        for subset in ("all", f"family:{r['family']}") + (("hard",) if r["hard"] else ()):
            groups[r["planner"]][subset].append(r)
    out: dict = {}
    for planner, subsets in groups.items():
        out[planner] = {}
        for subset, rs in sorted(subsets.items()):
            d = {k: float(np.mean([r[k] for r in rs])) for k in (*SUBSCORES, *EPDMS_KEYS) if k in rs[0]}
            d["scenes"] = len(rs)
            out[planner][subset] = d
    return out


def format_table(summary: dict, subset: str = "all") -> str:
    keys = list(TABLE_KEYS)
    if any("EPDMS" in subsets.get(subset, {}) for subsets in summary.values()):
        keys += ["DDC", *EPDMS_KEYS]
    head = f"{'planner':<20}" + "".join(f"{k:>7}" for k in keys) + f"{'scenes':>8}"
    lines = [f"[{subset}]", head, "-" * len(head)]
    for planner, subsets in summary.items():
        if subset in subsets:
            d = subsets[subset]
            lines.append(f"{planner:<20}" + "".join(f"{100 * d.get(k, float('nan')):7.1f}" for k in keys)
                         + f"{d['scenes']:>8}")
    return "\n".join(lines)


def write_results(rows: list[dict], summary: dict, out: str | Path) -> None:
    """``per_scene.csv`` and ``summary.json`` in ``out`` (both written atomically)."""
    out = Path(out)
    buf = io.StringIO()
    extra = [k for k in EPDMS_KEYS if rows and k in rows[0]]
    fields = ["token", "family", "hard", "planner", "log", *SUBSCORES, *extra, "reason"]
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(out / "per_scene.csv", buf.getvalue().encode())
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())


def _score_shard(args) -> list[dict]:
    path, names, metric = args
    from r2se.data.io import load_bulk
    from r2se.eval.baselines import BASELINES
    from r2se.parallel import shared

    planners: dict[str, Callable[[Scene], np.ndarray]] = {n: BASELINES[n] for n in names if n in BASELINES}
    for n, plans in shared().get("learned", {}).items():  # planner -> token -> plan [8, 3]
        planners[n] = lambda scene, plans=plans, n=n: _lookup(plans, scene.token, n)
    return score_planners(load_bulk(path), planners, metric)




class NoPlan(KeyError):
    pass


def _lookup(plans: dict[str, np.ndarray], token: str, name: str) -> np.ndarray:
    if token not in plans:
        raise NoPlan(f"planner {name}: no plan for scene {token} (features of another benchmark build?)")
    return plans[token]


def evaluate_baselines(benchmark: str | Path, names: list[str], split: str = "test",
                       workers: int | None = None, learned: dict[str, dict[str, np.ndarray]] | None = None,
                       missing_ok: bool = False, metric: str = "pdms", progress: bool = False) -> list[dict]:
    """Score the named baselines and the precomputed plans of ``learned`` planners
    ({name: {token: plan [8, 3]}}) on every scene of a built benchmark split, in parallel."""
    from r2se.bench.build import load_manifest
    from r2se.parallel import run_tasks

    man = load_manifest(benchmark)
    if metric not in ("pdms", "epdms"):
        raise ValueError(f"metric {metric!r}: 'pdms' or 'epdms'")
    jobs = [(str(Path(benchmark) / sh["path"]), names, metric) for sh in man["shards"] if sh["split"] == split]
    learned = dict(learned or {})
    parts = run_tasks(_score_shard, jobs, workers, desc=f"evaluate {split}", progress=progress,
                      shared={"learned": learned})
    rows = [r for p in parts for r in p]
    failed: dict = defaultdict(int)
    for r in rows:
        if r["reason"].startswith(("planner_error", "bad_plan_shape")) or (r["reason"] == "no_plan" and not missing_ok):
            failed[(r["planner"], r["reason"].split(":")[0].split(" [")[0])] += 1
    for (planner, why), n in sorted(failed.items()):
        log.warning("planner %s: %d of %d %s scenes scored 0 because of %s (see the reason column of per_scene.csv)",
                    planner, n, sum(r["planner"] == planner for r in rows), split, why)
    rank = {n: k for k, n in enumerate(list(names) + list(learned))}
    rows.sort(key=lambda r: (r["token"], rank.get(r["planner"], 99)))
    return rows
