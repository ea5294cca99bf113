"""How many seeds and routes a closed-loop comparison needs: variance components of per-route differences and
the power of other designs.

    .venv/bin/python benchmarks/closedloop_power.py --pair r2se_online generalist --effect 3 \\
        runs/closedloop-s27 runs/closedloop-s28 runs/closedloop-s29

The positional arguments, ``--pair`` and ``--alias`` read as in ``closedloop_paired.py`` (one argument per seed,
folders joined by ':', ``FOLDER@TAG``). For each pair the per-route DS difference A - B (x100) [S seeds, N routes]
is split into a seed, a route and a residual variance (``r2se.eval.stats.variance_components``: two-way
random effects, method of moments). From them: the standard error of the mean at the measured design and at
others (fresh seeds, fresh routes, every seed driving every route), the smallest effect resolved 80 % of the
time (two-sided 95 % interval above 0), the chance that a true ``--effect`` is resolved (at the measured design and at the others), and the routes (at the
measured seed count) or seeds (at the measured route count) that ``--effect`` needs. Normal quantiles: with
three seeds this is optimistic. ``--json`` writes the numbers.
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np

from closedloop_paired import load_seeds, shared_routes
from r2se.eval.stats import (chance_to_resolve, design_se, detectable_effect, routes_needed, seeds_needed,
                             variance_components)

SEED_GRID = (3, 5, 10, 20)
ROUTE_GRID = (100, 250, 500, 1000)  # routes per seed: 5 abilities x 20, 50, 100, 200


def analyse(d: np.ndarray, effect: float) -> dict:
    """The power analysis of one pair's differences ``d`` [S, N] (DS x100)."""
    vc = variance_components(d)
    var = (vc["var_seed"], vc["var_route"], vc["var_resid"])
    se = design_se(*var, vc["n_seeds"], vc["n_routes"])
    se_grid = {f"{s}x{n}": design_se(*var, s, n) for s in SEED_GRID for n in ROUTE_GRID}
    return {**vc, "se": se, "detectable_80": detectable_effect(se), "effect": effect,
            "chance_to_resolve_effect": chance_to_resolve(effect, se),
            "routes_needed_at_measured_seeds": routes_needed(effect, *var, vc["n_seeds"]),
            "seeds_needed_at_measured_routes": seeds_needed(effect, *var, vc["n_routes"]),
            "detectable_80_grid": {k: detectable_effect(v) for k, v in se_grid.items()},
            "chance_to_resolve_effect_grid": {k: chance_to_resolve(effect, v) for k, v in se_grid.items()}}


def _n(x: float) -> str:
    return "never" if math.isinf(x) else f"{math.ceil(x)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("seeds", nargs="+", help="per seed: folder[:folder...]")
    ap.add_argument("--pair", nargs=2, action="append", metavar=("A", "B"), required=True)
    ap.add_argument("--alias", nargs=3, action="append", default=[], metavar=("I", "NAME", "AS"))
    ap.add_argument("--effect", type=float, default=3.0, help="the effect to resolve, DS x100 (default 3)")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    args = ap.parse_args()
    if len(args.seeds) < 2:
        raise SystemExit("closedloop_power.py: give at least two seeds (one cannot separate seed from route)")
    seeds = load_seeds(args.seeds, args.alias)
    out = {}
    print(f"| difference | mean | SD seed | SD route | SD residual | design | SE | resolved 80 % | "
          f"P(resolve {args.effect:+g}) | routes for {args.effect:+g} | seeds for {args.effect:+g} |")
    print("|---|" + "---|" * 10)
    for a, b in args.pair:
        routes = shared_routes(seeds, a, b)
        d = 100 * np.array([[s[a][r]["DS"] - s[b][r]["DS"] for r in routes] for s in seeds])  # [S, N]
        r = out[f"{a} - {b}"] = analyse(d, args.effect)
        print(f"| {a} - {b} | {r['mean']:+.2f} | {math.sqrt(r['var_seed']):.2f} | {math.sqrt(r['var_route']):.2f} | "
              f"{math.sqrt(r['var_resid']):.2f} | {r['n_seeds']} x {r['n_routes']} | {r['se']:.2f} | "
              f"{r['detectable_80']:.1f} | {r['chance_to_resolve_effect']:.2f} | "
              f"{_n(r['routes_needed_at_measured_seeds'])} at {r['n_seeds']} seeds | "
              f"{_n(r['seeds_needed_at_measured_routes'])} at {r['n_routes']} routes |")
    for name, r in out.items():
        for key, what, fmt in (("detectable_80_grid", "smallest effect resolved 80 % of the time (DS x100)", ".1f"),
                               ("chance_to_resolve_effect_grid", f"chance to resolve a true {args.effect:+g}", ".2f")):
            print(f"\n{what}, {name}, seeds x routes per seed:\n")
            print("| seeds | " + " | ".join(f"{n} routes" for n in ROUTE_GRID) + " |")
            print("|---|" + "---|" * len(ROUTE_GRID))
            for s in SEED_GRID:
                print(f"| {s} | " + " | ".join(f"{r[key][f'{s}x{n}']:{fmt}}" for n in ROUTE_GRID) + " |")
    if args.json:
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(args.json)


if __name__ == "__main__":
    main()
