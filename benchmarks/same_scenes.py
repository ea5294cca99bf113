"""Are two built benchmarks' splits the same scenes? Per split: how many scenes each has, how many of the first's are
in the second with identical content (the scene's ``r2se.scene/1`` dict), and how many the second adds.

    .venv/bin/python benchmarks/same_scenes.py data/default data/default-train2x

Shard files differ in bytes whenever the presets differ (each shard records its preset's config hash), so the
comparison is of scenes, not files. Exit code 1 if a scene of the first benchmark is missing from the second or
differs there, in a split named by ``--same`` (default: val and test).
"""

import argparse
import json
import sys

from r2se.bench.build import SPLITS, iter_scenes
from r2se.data.io import scene_to_dict


def scene_texts(benchmark: str, split: str) -> dict[str, str]:
    """token -> the scene's canonical JSON, for every scene of ``split``."""
    return {s.token: json.dumps(scene_to_dict(s), sort_keys=True) for s in iter_scenes(benchmark, split)}


def compare(a: str, b: str, split: str) -> dict:
    sa, sb = scene_texts(a, split), scene_texts(b, split)
    same = sum(sa[t] == sb.get(t) for t in sa)
    return {"split": split, "first": len(sa), "second": len(sb), "identical": same,
            "missing_or_changed": len(sa) - same, "added": len(set(sb) - set(sa))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("first")
    ap.add_argument("second")
    ap.add_argument("--same", nargs="+", default=["val", "test"], choices=SPLITS,
                    help="splits whose scenes of the first must all be in the second, unchanged (default: val test)")
    args = ap.parse_args(argv)
    ok = True
    print("| split | first | second | identical | missing or changed | added in the second |")
    print("|---|---|---|---|---|---|")
    for split in SPLITS:
        r = compare(args.first, args.second, split)
        print(f"| {split} | {r['first']} | {r['second']} | {r['identical']} | {r['missing_or_changed']} | {r['added']} |")
        ok &= split not in args.same or r["missing_or_changed"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
