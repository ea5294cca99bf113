"""How wide the paired intervals are when the resampling unit is the scene, the log, the seed, or both.

    .venv/bin/python benchmarks/interval_units.py runs/default-s0 runs/default-s1 runs/default-s2 ...

Each run's ``evaluate/per_scene.csv`` must have the ``log`` column (written since 2026-12-22; rerun an
older run's evaluate stage with ``r2se run ... --force evaluate``). Prints a markdown table, x100 PDMS:
the mean per-scene difference and its bootstrap 95 % interval (10,000 resamples,
``r2se.eval.stats.paired_bootstrap``) over scenes, over logs (all scenes of a log together), over seeds
and scenes, and over seeds and logs; then how many logs the test split has.
"""

import argparse
from pathlib import Path

import numpy as np

from r2se.eval.stats import paired_bootstrap
from r2se.report import load_test_pdms

PAIRS = (("ID0", "ID1"), ("ID4", "ID1"), ("ID3", "ID1"), ("ID4", "ID2"), ("ID0", "ID4"), ("oracle gate", "ID1"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args()
    try:
        tokens, _, logs, pdms = load_test_pdms(args.runs)
    except ValueError as exc:
        raise SystemExit(str(exc))
    if not all(logs):
        raise SystemExit(f"{args.runs[0]}/evaluate/per_scene.csv has no log column: rerun its evaluate stage "
                         "(r2se run ... --force evaluate)")
    logs = np.array(logs)
    pdms["oracle gate"] = np.maximum(pdms["ID1"], pdms["ID4"])

    def cell(d: np.ndarray, **kw) -> str:
        r = paired_bootstrap(d, **kw)
        return f"{100 * r['mean']:+.2f} [{100 * r['lo']:+.2f}, {100 * r['hi']:+.2f}]"

    print("| difference | scenes | logs | seeds and scenes | seeds and logs |\n|---|---|---|---|---|")
    for a, b in PAIRS:
        d = pdms[a] - pdms[b]
        print(f"| {a} - {b} | {cell(d)} | {cell(d, groups=logs)} | {cell(d, resample_seeds=True)} | "
              f"{cell(d, groups=logs, resample_seeds=True)} |")
    _, counts = np.unique(logs, return_counts=True)
    print(f"\n{len(args.runs)} seeds, {len(tokens)} test scenes from {len(counts)} logs "
          f"({counts.min()}-{counts.max()} scenes each)")


if __name__ == "__main__":
    main()
