"""Does the online refinement fix the failures it was refined on? In sample, open and closed loop.

    .venv/bin/python benchmarks/online_fixes.py runs/nobce32/default-s32 ... [--json out.json]

``r2se refine --online`` drives the run's generalist on 20 training routes (4 per ability), buffers the windows
before each failure and refines the gated ensemble on them (``<run>/refine_online``). Over 13 seeds the result,
r2se_online, is level with r2se on the test routes (docs/closedloop.md). This script asks where the chain breaks,
on the very cases and routes the refinement saw (in sample: an upper bound on what it learned):

1. **open loop, on the online windows** (collected again: the closed loop is deterministic, and the script stops if
   the count differs from ``online_cases.json``): the PDMS of the plan the generalist, the offline ensemble (ID4,
   always on) and the online-refined ensemble play there, and the best vocabulary plan's (the ceiling);
2. **closed loop, on the same 20 training routes**: generalist, r2se and r2se_online driven as ``r2se closedloop``
   drives the test routes (the same time budget and metrics), per ability.

If the online ensemble does not fix its own windows, the refinement does not learn them; if it fixes the windows
but not the routes, the windows are not where the routes are lost. Reads no test or val route.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.closedloop.evaluate import run_route
from r2se.closedloop.online import collect, training_routes
from r2se.closedloop.planners import run_planners
from r2se.closedloop.routes import ABILITIES
from r2se.closedloop.runner import contract_planner
from r2se.config import from_dict
from r2se.data.io import atomic_write_bytes
from r2se.parallel import run_tasks
from r2se.planner.features import features_of_scenes
from r2se.refine.trainer import load_ensemble
from r2se.run import Run, RunConfig
from r2se.sim.scorer import MetricCache

PLANNERS = ("generalist", "r2se", "r2se_online")


def study(run_dir: Path, workers: int | None) -> dict:
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    online = json.loads((run_dir / "refine_online" / "online_cases.json").read_text())
    per_ability = online["routes"] // len(ABILITIES)
    r = Run(cfg, run_dir, progress=False)
    found = run_planners(run_dir)
    if "r2se_online" not in found:
        raise SystemExit(f"{run_dir}: no online-refined ensemble; run `r2se refine --online --run {run_dir}` first")
    planners = {n: contract_planner(found[n]) for n in PLANNERS}
    scenes, _ = collect(planners["generalist"], per_ability, cfg.seed)
    if len(scenes) != online["online_scenes"]:
        raise SystemExit(f"{run_dir}: {len(scenes)} online windows collected again, {online['online_scenes']} in "
                         "online_cases.json: not the collection this ensemble was refined on")
    fs = features_of_scenes(scenes, seed=cfg.pretrain.sensor_seed)
    voc = r.vocab().poses
    pdms = np.stack([MetricCache(s).score(voc).PDMS for s in scenes]).astype(np.float64)  # [n, M]
    n = np.arange(len(scenes))
    gv = cfg.gate.ensemble
    o_off = r.members_outputs(r.ensemble(gv), fs)
    o_on = r.members_outputs(load_ensemble(r.generalist_path, run_dir / "refine_online" / gv / "adapters.safetensors")[0], fs)
    ability = [s.meta["ability"] for s in scenes]
    open_loop = {"generalist": pdms[n, o_off["generalist_choice"]].tolist(),
                 "ID4": pdms[n, o_off["specialist_choice"]].tolist(),
                 "ID4_online": pdms[n, o_on["specialist_choice"]].tolist(),
                 "ceiling": pdms.max(1).tolist(), "ability": ability}
    tasks = [(route, name) for route in training_routes(per_ability, cfg.seed) for name in PLANNERS]
    rows = run_tasks(run_route, tasks, workers, desc="training routes", progress=False, unit="route",
                     shared={"planners": planners})
    return {"run": str(run_dir), "open_loop": open_loop,
            "closed_loop": [{k: row[k] for k in ("route", "ability", "planner", "DS", "RC", "IS", "success")}
                            for row in rows]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--workers", type=int, help="closed-loop worker processes (default: one per core)")
    ap.add_argument("--json", type=Path, help="write every run's numbers here")
    args = ap.parse_args()
    res = [study(run, args.workers) for run in args.runs]
    print(f"{len(res)} runs, in sample (the online windows and training routes each ensemble was refined on)\n")
    print("| run | windows | PDMS x100: generalist / ID4 / ID4 online / ceiling | fixed by ID4 online (of the "
          "generalist's < 0.5) | training routes DS: generalist / r2se / r2se_online | failed routes (DS < 1) |")
    print("|---|---|---|---|---|---|")
    for x in res:
        ol = {k: np.asarray(v) for k, v in x["open_loop"].items() if k != "ability"}
        fail = ol["generalist"] < 0.5
        cl = {p: np.array([row["DS"] for row in x["closed_loop"] if row["planner"] == p]) for p in PLANNERS}
        print(f"| {Path(x['run']).name} | {len(fail)} | " + " / ".join(f"{100 * ol[k].mean():.1f}" for k in
              ("generalist", "ID4", "ID4_online", "ceiling")) + f" | {int((ol['ID4_online'][fail] >= 0.5).sum())} of "
              f"{int(fail.sum())} (ID4: {int((ol['ID4'][fail] >= 0.5).sum())}) | "
              + " / ".join(f"{100 * cl[p].mean():.1f}" for p in PLANNERS) + " | "
              + " / ".join(str(int((cl[p] < 0.999).sum())) for p in PLANNERS) + " |")
    print("\nper ability, means over runs (windows: PDMS x100 generalist / ID4 / ID4 online; routes: DS x100 "
          "generalist / r2se / r2se_online)\n")
    print("| ability | windows | open loop | routes | closed loop |")
    print("|---|---|---|---|---|")
    for ab in ABILITIES:
        ol = [np.concatenate([np.asarray(x["open_loop"][k])[np.asarray(x["open_loop"]["ability"]) == ab] for x in res])
              for k in ("generalist", "ID4", "ID4_online")]
        cl = [np.array([row["DS"] for x in res for row in x["closed_loop"] if row["ability"] == ab and row["planner"] == p])
              for p in PLANNERS]
        olt = " / ".join(f"{100 * v.mean():.1f}" for v in ol) if len(ol[0]) else "-"
        print(f"| {ab} | {len(ol[0])} | {olt} | {len(cl[0])} | " + " / ".join(f"{100 * v.mean():.1f}" for v in cl) + " |")
    if args.json:
        atomic_write_bytes(args.json, json.dumps(res, indent=1).encode())


if __name__ == "__main__":
    main()
