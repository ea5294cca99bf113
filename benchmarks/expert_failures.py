"""Every scene of a split where the expert's own logged plan fails (PDMS 0), with its cause.

    .venv/bin/python benchmarks/expert_failures.py [data/default] [--split test] [--json out.json]

Causes:
* ``tracked_off_road`` / ``tracked_contact``: the logged path itself keeps every box corner on the
  drivable area and touches no object, but the scorer's execution of the plan (NAVSIM's LQR
  tracker and bicycle model, from a straight wheel) deviates from it by ``max_dev_m`` and leaves
  the road or touches an object;
* ``logged_off_road`` / ``logged_contact``: the logged expert itself does (a map or a log error).
Also prints the share of scenes with PDMS 0 and with DAC = 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import shapely

from r2se.bench.build import iter_scenes
from r2se.data.plans import expert_plan
from r2se.sim.scorer import MetricCache


def _box(x, y, h, length, width):
    b = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
    return shapely.affinity.translate(shapely.affinity.rotate(b, h, use_radians=True, origin=(0, 0)), x, y)


def diagnose(scene) -> dict:
    e, v = scene.ego, scene.vehicle
    fut = np.flatnonzero((e.t > -1e-6) & (e.t < 4.0 + 1e-6))
    area = shapely.union_all([shapely.Polygon(p) for p in scene.map.drivable_areas + scene.map.intersections])
    logged_off = logged_contact = False
    for k in fut:
        h = e.heading[k]
        c = (e.x[k] + v.rear_axle_to_center * np.cos(h), e.y[k] + v.rear_axle_to_center * np.sin(h))
        box = _box(*c, h, v.length, v.width)
        logged_off |= not area.contains(box)
        for a in scene.agents:
            j = np.flatnonzero(np.abs(a.t - e.t[k]) < 1e-6)
            if len(j) and box.intersects(_box(a.x[j[0]], a.y[j[0]], a.heading[j[0]], a.length, a.width)):
                logged_contact = True
    sim = MetricCache(scene).simulate(expert_plan(scene)[None])[0]
    log = np.stack([e.x[fut], e.y[fut]], 1)
    dense = np.concatenate([np.linspace(log[i], log[i + 1], 10, endpoint=False) for i in range(len(log) - 1)])
    dev = max(float(np.min(np.hypot(*(dense - p).T))) for p in sim[:, :2])
    s = scene.meta["expert_scores"]
    if s["DAC"] < 1:
        cause = "logged_off_road" if logged_off else "tracked_off_road"
    else:
        cause = "logged_contact" if logged_contact else "tracked_contact"
    return {"token": scene.token, "family": scene.meta["family"], "NC": s["NC"], "DAC": s["DAC"], "cause": cause,
            "max_dev_m": round(dev, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default="data/default")
    ap.add_argument("--split", default="test")
    ap.add_argument("--json", help="write the list here too")
    args = ap.parse_args(argv)
    n = dac_ok = 0
    rows = []
    for scene in iter_scenes(args.data, args.split):
        n += 1
        s = scene.meta["expert_scores"]
        dac_ok += s["DAC"] == 1
        if s["PDMS"] == 0:
            rows.append(diagnose(scene))
    print(f"{args.split}: {n} scenes; expert PDMS 0 on {len(rows)} ({100 * len(rows) / max(n, 1):.2f} %), "
          f"DAC = 1 on {dac_ok} ({100 * dac_ok / max(n, 1):.2f} %)")
    print("| scene | family | NC | DAC | cause | max deviation of the tracked plan [m] |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['token']} | {r['family']} | {r['NC']:g} | {r['DAC']:g} | {r['cause']} | {r['max_dev_m']} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"scenes": n, "dac_ok": dac_ok, "failures": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
