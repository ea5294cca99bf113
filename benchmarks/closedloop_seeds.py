"""Mean and std of closed-loop results over seeds (learned planners retrained per seed).

    .venv/bin/python benchmarks/closedloop_seeds.py runs/closedloop-s0 runs/closedloop-s1 runs/closedloop-s2

Reads each folder's per_route.csv and prints two markdown tables, x100: DS, SR, RC, IS with the
success per ability, and the driving score per ability (more telling where success is rare).
"""

import csv
import sys
from pathlib import Path

import numpy as np

from r2se.closedloop.routes import ABILITIES


def per_run(folder: Path) -> dict:
    rows = list(csv.DictReader((folder / "per_route.csv").open()))
    out: dict = {}
    for name in dict.fromkeys(r["planner"] for r in rows):
        rs = [r for r in rows if r["planner"] == name]
        d = {k: float(np.mean([float(r[k]) for r in rs])) for k in ("DS", "RC", "IS")}
        d["SR"] = float(np.mean([r["success"] == "True" for r in rs]))
        for a in ABILITIES:
            ra = [r for r in rs if r["ability"] == a]
            d[f"SR {a}"] = float(np.mean([r["success"] == "True" for r in ra]))
            d[f"DS {a}"] = float(np.mean([float(r["DS"]) for r in ra]))
        out[name] = d
    return out


def table(runs: list[dict], keys: list[str], heads: list[str]) -> list[str]:
    names = list(dict.fromkeys(n for r in runs for n in r))
    lines = ["| planner | " + " | ".join(heads) + " | seeds |", "|---|" + "---|" * (len(heads) + 1)]
    for n in names:
        rs = [r[n] for r in runs if n in r]

        def cell(vals):
            vals = 100 * np.asarray(vals)
            return f"{vals.mean():.1f}" + (f" ± {vals.std():.1f}" if len(vals) > 1 else "")
        lines.append(f"| {n} | " + " | ".join(cell([r[k] for r in rs]) for k in keys) + f" | {len(rs)} |")
    return lines


def main():
    runs = [per_run(Path(d)) for d in sys.argv[1:]]
    print("\n".join(table(runs, ["DS", "SR", "RC", "IS"] + [f"SR {a}" for a in ABILITIES],
                          ["DS", "SR", "RC", "IS"] + [f"SR {a}" for a in ABILITIES])))
    print()
    print("\n".join(table(runs, [f"DS {a}" for a in ABILITIES], [f"DS {a}" for a in ABILITIES])))


if __name__ == "__main__":
    main()
