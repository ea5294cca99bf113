"""How hard can the vocabulary and the expert plans brake at speed? (closed-loop study)

    .venv/bin/python benchmarks/vocab_coverage.py [--data data/default] [--m 256 1024 8192]

A vocabulary planner (the generalist, the ego MLP, every R2SE specialist: they only re-weight the
same candidates) can brake no harder than its vocabulary's candidates. For candidates and for the
train split's expert plans starting above a speed, prints the mean deceleration over the 4 s
horizon, (v(0.25 s) - v(3.75 s)) / 3.5 s from the plans' 0.5 s segment speeds: its maximum and 99th
percentile, and how many reach 2 and 4 m/s^2 (an emergency stop from 20 m/s in 25 m needs ~6).
"""

import argparse
import json

import numpy as np

from r2se import pipeline


def decel(plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(initial speed [m/s], mean deceleration [m/s^2]) of plans [N, 8, 3] (ego frame, 0.5 ... 4 s)."""
    xy = np.concatenate([np.zeros((len(plans), 1, 2)), plans[:, :, :2]], axis=1)
    v = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)) / 0.5  # [N, 8]
    return v[:, 0], (v[:, 0] - v[:, -1]) / 3.5


def row(name, plans, above):
    v0, d = decel(plans)
    m = v0 > above
    if not m.any():
        return {"set": name, "above_m_s": above, "plans": 0}
    d = d[m]
    return {"set": name, "above_m_s": above, "plans": int(m.sum()), "max": round(float(d.max()), 2),
            "p99": round(float(np.percentile(d, 99)), 2), "n_ge_2": int((d >= 2).sum()), "n_ge_4": int((d >= 4).sum())}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--m", type=int, nargs="+", default=[256, 1024, 8192])
    args = ap.parse_args()
    rows = []
    expert = pipeline.features(args.data, "train").expert  # [N, 8, 3]
    for above in (5.0, 10.0, 15.0):
        rows.append(row("train expert plans", expert, above))
        for m in args.m:
            rows.append(row(f"vocabulary M={m}", pipeline.vocabulary(args.data, m).poses, above))
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
