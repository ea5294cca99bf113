"""Bulk format versus JSON: size on disk and load time for N scenes (default 200 synthetic scenes).

    .venv/bin/python benchmarks/bench_bulk.py [--n 200] [--json out.json]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from r2se.data.io import load_bulk, load_scene, save_bulk, save_scene
from r2se.data.synthetic import straight_road


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--json")
    args = ap.parse_args()
    scenes = [straight_road(seed=i, n_agents=20) for i in range(args.n)]
    scenes = [s.__class__(**{**s.__dict__, "token": f"s{i}"}) for i, s in enumerate(scenes)]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        t0 = time.perf_counter()
        for s in scenes:
            save_scene(d / "json" / f"{s.token}.json", s)
        t_write_json = time.perf_counter() - t0
        t0 = time.perf_counter()
        save_bulk(d / "all.r2sb", scenes)
        t_write_bulk = time.perf_counter() - t0
        size_json = sum(f.stat().st_size for f in (d / "json").glob("*.json"))
        size_bulk = (d / "all.r2sb").stat().st_size
        t0 = time.perf_counter()
        a = [load_scene(f) for f in sorted((d / "json").glob("*.json"))]
        t_json = time.perf_counter() - t0
        t0 = time.perf_counter()
        b = load_bulk(d / "all.r2sb")
        t_bulk = time.perf_counter() - t0
        assert len(a) == len(b) == args.n
    res = {"scenes": args.n, "json_mb": round(size_json / 1e6, 2), "bulk_mb": round(size_bulk / 1e6, 2),
           "size_ratio": round(size_json / size_bulk, 2), "json_load_s": round(t_json, 3),
           "bulk_load_s": round(t_bulk, 3), "load_speedup": round(t_json / t_bulk, 1),
           "json_write_s": round(t_write_json, 3), "bulk_write_s": round(t_write_bulk, 3)}
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
