"""highway-env's closest-lane query against r2se's indexed one, on the queries of real episodes.

    .venv/bin/python benchmarks/bench_lane_index.py [--seconds 12] [--json out.json]

Records every ``get_closest_lane_index`` call of one episode per family (all vehicles, every
step), then answers the same queries with both implementations: microseconds per query
(median of 3 passes each) and whether every answer is the same lane.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
from highway_env.road.road import RoadNetwork

from r2se.bench import lane_index
from r2se.bench.episode import FAMILIES


def per_query_us(fn, net, calls) -> float:
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _, p, h in calls:
            fn(net, p, h)
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times)) / len(calls)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=12.0, help="episode length per family [s]")
    ap.add_argument("--json")
    args = ap.parse_args()
    plain = RoadNetwork.get_closest_lane_index
    indexed = lane_index._network_class().get_closest_lane_index
    rows = []
    for family in FAMILIES:
        calls = lane_index.recorded_queries(family, 3, args.seconds)
        net = calls[0][0]
        same = all(indexed(net, p, h) == plain(net, p, h) for _, p, h in calls)
        rows.append({"family": family, "queries": len(calls),
                     "lanes": sum(len(v) for d in net.graph.values() for v in d.values()),
                     "highway_env_us": round(per_query_us(plain, net, calls), 1),
                     "indexed_us": round(per_query_us(indexed, net, calls), 1), "same_answers": same})
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
