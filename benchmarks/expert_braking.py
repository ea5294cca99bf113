"""How the IDM/MOBIL expert handles the closed-loop emergency-brake routes.

    .venv/bin/python benchmarks/expert_braking.py [--routes-per-ability 20] [--seed 0]

For each emergency-brake route: the expert's peak deceleration after the takeover, its speed drop
and whether it changes lane; then how many routes brake harder than 4 m/s^2 and the median drop.
"""

import argparse

import numpy as np

from r2se.bench.episode import DT
from r2se.bench.scenes import HISTORY_FRAMES
from r2se.closedloop.routes import expert_log, routes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes-per-ability", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    takeover = HISTORY_FRAMES  # the expert drives the history of every route before the takeover
    peaks, drops, changes = [], [], []
    for r in (r for r in routes(args.routes_per_ability, args.seed) if r.ability == "emergency_brake"):
        log = expert_log(r)
        v_mps = log.ego[takeover:, 3]
        a_mps2 = np.diff(v_mps) / DT
        lanes = {tuple(li)[2] for li in log.ego_lane[takeover:] if li is not None}
        peaks.append(-a_mps2.min())
        drops.append(v_mps[0] - v_mps.min())
        changes.append(len(lanes) > 1)
        print(f"route {r.seed}: peak deceleration {peaks[-1]:.1f} m/s^2, speed {v_mps[0]:.1f} -> min "
              f"{v_mps.min():.1f} m/s{', lane change' if changes[-1] else ''}")
    n = len(peaks)
    print(f"{sum(p > 4.0 for p in peaks)} of {n} brake harder than 4 m/s^2; median speed drop "
          f"{np.median(drops):.1f} m/s; {sum(changes)} of {n} change lane")


if __name__ == "__main__":
    main()
