"""Two families of runs paired per held-out scene: e.g. the same seeds at M = 1024 and at M = 256.

    .venv/bin/python benchmarks/gate_rules.py runs/vocab1024/default-s27 ... --json runs/a.json
    .venv/bin/python benchmarks/gate_rules.py runs/nobce27/default-s27 ... --json runs/b.json
    .venv/bin/python benchmarks/heldout_pair.py runs/a.json runs/b.json [--names M1024 M256]

Reads two ``gate_rules.py --json`` files (runs matched in the order given; their folders' names, e.g.
``default-s27``, must agree, so the same seeds are paired), takes
each run's generalist (ID1), specialist always on (ID4), oracle gate and calibrate-stage gate (ID0, the rule
"U, D, M") on the held-out sample, and prints

1. per family: the means over runs of held-out ID1, ID4, ID0, the oracle gate and ID0's forget rate, and val ID1 / ID4;
2. A minus B per held-out scene for ID1, ID4, ID0, the oracle, and the gains ID0 - ID1 and ID4 - ID1, with bootstrap
   95 % intervals over scenes and over scenes and runs (``r2se.eval.stats.paired_bootstrap``), and per run.

Nothing is scored here; the held-out sample is never the test split.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from r2se.expansion.gate import forget_rate

from margin_gate import cell  # this folder is on sys.path

DEFAULT = "U, D, M"


def family(path: Path) -> dict:
    """{name: [R, N] array} of one ``gate_rules.py --json`` file, plus the tokens and val means."""
    try:
        runs = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"{path}: not a gate_rules.py --json file ({exc})") from None
    if not isinstance(runs, list) or not runs or any(DEFAULT not in r.get("rules", {}) for r in runs):
        raise SystemExit(f"{path}: expected a list of runs each with rules[{DEFAULT!r}]; write it with "
                         f"benchmarks/gate_rules.py RUN... --json {path}")
    tokens = runs[0]["heldout_tokens"]
    if any(r["heldout_tokens"] != tokens for r in runs):
        raise SystemExit(f"{path}: the runs do not share the same held-out scenes")
    g = np.array([r["heldout_ID1"] for r in runs])  # [R, N]
    s = np.array([r["heldout_ID4"] for r in runs])
    i0 = np.array([r["rules"][DEFAULT]["heldout_ID0"] for r in runs])
    return {"runs": [r["run"] for r in runs], "tokens": tokens, "ID1": g, "ID4": s, "ID0": i0,
            "oracle": np.maximum(g, s), "ID0 - ID1": i0 - g, "ID4 - ID1": s - g,
            "forget": [forget_rate(a, b) for a, b in zip(i0, g)],
            "val_ID1": [r["val_ID1"] for r in runs], "val_ID4": [r["val_ID4"] for r in runs]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="gate_rules.py --json of family A")
    ap.add_argument("b", type=Path, help="gate_rules.py --json of family B (the baseline)")
    ap.add_argument("--names", nargs=2, default=("A", "B"), metavar=("A", "B"))
    args = ap.parse_args()
    fa, fb = family(args.a), family(args.b)
    if fa["tokens"] != fb["tokens"]:
        raise SystemExit(f"{args.a} and {args.b}: different held-out scenes; pairing needs the same sample")
    if fa["ID1"].shape != fb["ID1"].shape:
        raise SystemExit(f"{args.a} has {len(fa['runs'])} runs, {args.b} {len(fb['runs'])}: pair the same seeds")
    seeds_a, seeds_b = [Path(r).name for r in fa["runs"]], [Path(r).name for r in fb["runs"]]
    if seeds_a != seeds_b:  # runs are paired in order, so the folders' names (<preset>-s<seed>) must match
        raise SystemExit(f"{args.a} runs {', '.join(seeds_a)} against {args.b} runs {', '.join(seeds_b)}: write both "
                         f"files with gate_rules.py over the same seeds in the same order")
    na, nb = args.names
    print(f"held-out sample: {fa['ID1'].shape[0]} runs x {fa['ID1'].shape[1]} scenes; PDMS x100, means over runs\n")
    print("| family | runs | val ID1 / ID4 | held-out ID1 | ID4 | ID0 | oracle gate | ID0 forget |")
    print("|---|---|---|---|---|---|---|---|")
    for name, f in ((na, fa), (nb, fb)):
        print(f"| {name} | {', '.join(Path(r).name for r in f['runs'])} | {100 * np.mean(f['val_ID1']):.2f} / "
              f"{100 * np.mean(f['val_ID4']):.2f} | {100 * f['ID1'].mean():.2f} | {100 * f['ID4'].mean():.2f} | "
              f"{100 * f['ID0'].mean():.2f} | {100 * f['oracle'].mean():.2f} | {100 * np.mean(f['forget']):.2f} % |")
    print(f"\n| {na} - {nb} | over held-out scenes | over scenes and runs | per run |")
    print("|---|---|---|---|")
    for k in ("ID1", "ID4", "ID0", "oracle", "ID0 - ID1", "ID4 - ID1"):
        d = fa[k] - fb[k]
        print(f"| {k} | {cell(d)} | {cell(d, resample_seeds=True)} | "
              f"{' / '.join(f'{100 * x:+.2f}' for x in d.mean(1))} |")


if __name__ == "__main__":
    main()
