"""Mean and std of closed-loop summaries over seeds (learned planners retrained per seed).

    python benchmarks/closedloop_seeds.py runs/closedloop-s0 runs/closedloop-s1 runs/closedloop-s2

Prints a markdown table: DS, SR, RC, IS and the success per ability, x100.
"""

import json
import sys
from pathlib import Path

import numpy as np

from r2se.closedloop.routes import ABILITIES


def main():
    runs = [json.loads((Path(d) / "summary.json").read_text()) for d in sys.argv[1:]]
    names = list(dict.fromkeys(n for r in runs for n in r))
    keys = ("DS", "SR", "RC", "IS")
    print("| planner | " + " | ".join(keys) + " | " + " | ".join(ABILITIES) + " | seeds |")
    print("|---|" + "---|" * (len(keys) + len(ABILITIES) + 1))
    for n in names:
        rs = [r[n] for r in runs if n in r]
        def cell(vals):
            vals = 100 * np.asarray(vals)
            return f"{vals.mean():.1f}" + (f" ± {vals.std():.1f}" if len(vals) > 1 else "")
        row = [cell([r[k] for r in rs]) for k in keys] + [cell([r["ability_success"][a] for r in rs]) for a in ABILITIES]
        print(f"| {n} | " + " | ".join(row) + f" | {len(rs)} |")


if __name__ == "__main__":
    main()
