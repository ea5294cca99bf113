"""Paired per-route closed-loop differences between two planners over seeds, with bootstrap 95 % intervals.

    .venv/bin/python benchmarks/closedloop_paired.py --pair r2se_online generalist --pair r2se generalist \\
        runs/closedloop-s0:runs/closedloop-gen-s0 runs/closedloop-s1:runs/closedloop-gen-s1 ...

``--alias I NAME AS`` lets seed argument I's planner NAME stand for AS too (one planner driven under the
name of the system it was chosen as, e.g. ``pick``).

Each positional argument is one seed: one or more result folders joined by ':' (planners of the
same seed driven in separate ``r2se closedloop`` calls). A folder written ``FOLDER@TAG`` names its planners
``NAME@TAG``, so that the same planner of two runs (say ``r2se`` refined two ways) can be paired:
``--pair r2se r2se@bce runs/closedloop-s27:runs/closedloop-bce-s27@bce``. Every folder's ``per_route.csv`` is read;
for each ``--pair A B`` the per-route difference A - B of DS (and RC, IS, success) is taken on the
routes both drove, [S seeds, N routes], and resampled over routes (``r2se.eval.stats.paired_bootstrap``).
The column "DS, routes and seeds" resamples the seeds too (a seed is a draw of a trained planner).
"""

import argparse
import csv
from pathlib import Path

import numpy as np

from r2se.eval.stats import paired_bootstrap

METRICS = ("DS", "RC", "IS", "success")


def seed_rows(spec: str) -> dict[str, dict[str, dict[str, float]]]:
    """{planner: {route: {metric: value}}} over the folders of one seed. A route is its name and its episode seed
    (``merging_003@2000500``): val and test routes have the same names (``r2se closedloop --split val``), so a val
    folder and a test folder share no route and are never paired."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for part in spec.split(":"):
        folder, _, tag = part.partition("@")
        f = Path(folder) / "per_route.csv"
        if not f.exists():
            raise SystemExit(f"{f}: no per_route.csv (run `r2se closedloop --out {folder}` first)")
        for r in csv.DictReader(f.open()):
            out.setdefault(r["planner"] + (f"@{tag}" if tag else ""), {})[f"{r['route']}@{r['seed']}"] = {
                m: float(r[m] == "True") if m == "success" else float(r[m]) for m in METRICS}
    return out


def load_seeds(specs: list[str], aliases: list[list[str]]) -> list[dict[str, dict[str, dict[str, float]]]]:
    """``seed_rows`` of every positional argument, with ``--alias I NAME AS`` applied."""
    seeds = [seed_rows(s) for s in specs]
    for i, name, alias in aliases:
        i = int(i)
        if not 0 <= i < len(seeds) or name not in seeds[i]:
            raise SystemExit(f"--alias {i} {name} {alias}: seed argument {i} has no planner {name!r}")
        seeds[i].setdefault(alias, seeds[i][name])
    return seeds


def shared_routes(seeds: list[dict], a: str, b: str) -> list[str]:
    """The routes both planners drove in every seed argument (sorted), or a message naming what is missing."""
    missing = [i for i, s in enumerate(seeds) if a not in s or b not in s]
    if missing:
        raise SystemExit(f"--pair {a} {b}: seed argument(s) {missing} lack one of the two planners")
    routes = sorted(set.intersection(*[set(s[a]) & set(s[b]) for s in seeds]))
    if not routes:
        raise SystemExit(f"--pair {a} {b}: no route driven by both in every seed argument (folders of "
                         "different splits, val and test, share none)")
    return routes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("seeds", nargs="+", help="per seed: folder[:folder...]")
    ap.add_argument("--pair", nargs=2, action="append", metavar=("A", "B"), required=True)
    ap.add_argument("--alias", nargs=3, action="append", default=[], metavar=("I", "NAME", "AS"),
                    help="seed argument I's planner NAME also counts as AS (e.g. `--alias 0 pick ft_margin` where "
                         "the run picked FT_M, so that its pick was not driven a second time as ft_margin)")
    args = ap.parse_args()
    seeds = load_seeds(args.seeds, args.alias)
    print("| difference | " + " | ".join(f"{m} x100" for m in METRICS) + " | DS, routes and seeds | DS per seed | routes |")
    print("|---|" + "---|" * (len(METRICS) + 3))
    for a, b in args.pair:
        routes = shared_routes(seeds, a, b)
        cells = []
        for m in METRICS:
            d = np.array([[s[a][r][m] - s[b][r][m] for r in routes] for s in seeds])  # [S, N]
            ci = paired_bootstrap(100 * d)
            cells.append(f"{ci['mean']:+.1f} [{ci['lo']:+.1f}, {ci['hi']:+.1f}]")
        d_ds = np.array([[s[a][r]["DS"] - s[b][r]["DS"] for r in routes] for s in seeds])  # [S, N]
        ci = paired_bootstrap(100 * d_ds, resample_seeds=True)
        cells.append(f"{ci['mean']:+.1f} [{ci['lo']:+.1f}, {ci['hi']:+.1f}]")
        per_seed = " / ".join(f"{100 * v:+.1f}" for v in d_ds.mean(axis=1))
        print(f"| {a} - {b} | " + " | ".join(cells) + f" | {per_seed} | {len(routes)} x {len(seeds)} |")


if __name__ == "__main__":
    main()
