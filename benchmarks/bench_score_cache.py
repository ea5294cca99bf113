"""Vocabulary score-cache throughput: trajectories scored per second, 2 workers, simulation included.

    .venv/bin/python benchmarks/bench_score_cache.py [--data data/default] [--split val] [--m 256 1024] [--json out.json]

Fits a vocabulary of M plans on the train split (k-means++), then scores every scene of --split
against it from scratch (each scene: metric cache incl. PDM-Closed only if absent, then M plans).
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from r2se.bench.build import iter_scenes
from r2se.bench.score_cache import build_score_cache
from r2se.data.vocabulary import build_vocabulary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--split", default="val")
    ap.add_argument("--m", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args()
    out = []
    for m in args.m:
        t0 = time.perf_counter()
        voc = build_vocabulary(iter_scenes(args.data, "train"), m=m, seed=0)
        t_vocab = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            res = build_score_cache(args.data, voc.poses, tmp, split=args.split, workers=args.workers, progress=False)
        res["vocabulary_fit_s"] = round(t_vocab, 2)
        out.append(res)
        print(json.dumps(res))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
