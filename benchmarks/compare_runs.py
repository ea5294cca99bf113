"""Paired per-scene test differences of the same planners between two versions of the same runs.

    .venv/bin/python benchmarks/compare_runs.py --planners ID4 ID0 \\
        --new runs/default-s0/evaluate runs/default-s1/evaluate ... \\
        --old saved/s0 saved/s1 ...

Each ``--new`` / ``--old`` folder holds an evaluate stage's ``per_scene.csv`` (copy a run's
``evaluate/per_scene.csv`` aside before re-running it with a changed setting). The i-th new folder
is paired with the i-th old one (the same seed, the same test scenes). For each planner, the per-scene
PDMS difference new - old [S seeds, N scenes] is resampled over scenes with
``r2se.eval.stats.paired_bootstrap``: on all scenes, and on the cells where that seed's generalist
(ID1, which both versions share) fails (< 0.5); on the rule hard subset; and over logs and seeds (the test
logs resampled, each with all its scenes, and the seeds with them). Prints one JSON line per planner.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.eval.stats import paired_bootstrap
from r2se.report import read_rows


def rows_of(folder: str) -> dict[str, dict[str, dict]]:
    """{planner: {scene token: row}} of one evaluate folder's per_scene.csv."""
    f = Path(folder) / "per_scene.csv"
    if not f.exists():
        raise SystemExit(f"{f}: no per_scene.csv (the evaluate stage writes it)")
    return read_rows(f)


def pdms(per_scene: dict[str, dict[str, dict]]) -> dict[str, dict[str, float]]:
    """{planner: {scene token: PDMS}} of one evaluate folder's rows (``rows_of``)."""
    return {planner: {t: r["PDMS"] for t, r in rows.items()} for planner, rows in per_scene.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planners", nargs="+", default=["ID4", "ID0"])
    ap.add_argument("--new", nargs="+", required=True)
    ap.add_argument("--old", nargs="+", required=True)
    args = ap.parse_args()
    if len(args.new) != len(args.old):
        raise SystemExit(f"--new has {len(args.new)} folders and --old {len(args.old)}: pair them seed by seed")
    old_rows = [rows_of(f) for f in args.old]
    new, old = [pdms(rows_of(f)) for f in args.new], [pdms(o) for o in old_rows]
    gen_rows = old_rows[0]["ID1"]
    tokens0 = sorted(gen_rows)
    logs = np.array([gen_rows[t].get("log") or "" for t in tokens0])
    hard = np.array([bool(gen_rows[t]["hard"]) for t in tokens0])
    for name in args.planners:
        diffs, fails, per_seed, same_scenes = [], [], [], True
        for f_new, f_old, a, b in zip(args.new, args.old, new, old):
            if name not in a or name not in b:
                raise SystemExit(f"planner {name!r} is missing in {f_new if name not in a else f_old}")
            tokens = sorted(set(a[name]) & set(b[name]))
            if len(tokens) != len(a[name]) or "ID1" not in b or any(a["ID1"][t] != b["ID1"][t] for t in tokens):
                raise SystemExit(f"{f_new} and {f_old}: not the same scenes and generalist; pair the same seed")
            d = np.array([a[name][t] - b[name][t] for t in tokens])
            diffs.append(d)
            fails.append(np.array([b["ID1"][t] < 0.5 for t in tokens]))
            per_seed.append(round(100 * float(d.mean()), 2))
            same_scenes &= tokens == tokens0
        if len({len(d) for d in diffs}) > 1:
            raise SystemExit("the seeds have different numbers of test scenes")
        d, m = np.stack(diffs), np.stack(fails)
        res = {"planner": name, "all": paired_bootstrap(100 * d), "generalist_failures": paired_bootstrap(100 * d, m),
               "per_seed": per_seed}
        if same_scenes:  # every seed has the first old folder's test scenes: its logs and hard flags apply
            res["hard_subset"] = paired_bootstrap(100 * d, np.broadcast_to(hard, d.shape))
            if all(logs):
                res["over_logs_and_seeds"] = paired_bootstrap(100 * d, groups=logs, resample_seeds=True)
        print(json.dumps(res))


if __name__ == "__main__":
    main()
