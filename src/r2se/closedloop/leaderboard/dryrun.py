"""A dry run of the CARLA adapter without a server: the same ``PlanningLoop`` the agent uses,
fed with CARLA-frame waypoints and actors of a straight two-lane road, the hero moved by a point-mass
response to throttle (4 m/s^2 at full) and brake (8 m/s^2 at full) and its steer ignored.

It checks the wiring a user can get wrong (config, checkpoint, scene building, plan and control
conventions) before a CARLA server is at hand; it says nothing of how the planner drives in CARLA.
"""

from __future__ import annotations

import time

import numpy as np

from r2se.closedloop.leaderboard.convert import PlanningLoop, WaypointSample, actor_state, map_from_waypoints, xy_from_carla
from r2se.data.scene import VehicleParams

CARLA_TICK_S = 0.05  # Bench2Drive runs CARLA at 20 Hz


def straight_road(length_m: float = 400.0, lane_width_m: float = 3.5) -> list[WaypointSample]:
    """Two lanes along CARLA's +x (yaw 0), at y = 0 and y = +3.5 (the right lane, in CARLA's frame)."""
    xs = np.arange(-50.0, length_m, 2.0)
    return [WaypointSample(1, 0, -(k + 1), float(x + 50.0), float(x), k * lane_width_m, 0.0, lane_width_m)
            for k in range(2) for x in xs]


def dry_run(planner, seconds: float = 4.0, lead_gap_m: float = 40.0, lead_speed: float = 5.0,
            hero_speed: float = 8.0) -> dict:
    """Drive ``planner`` (scene -> plan [8, 3]) through the adapter for ``seconds`` of 20 Hz ticks."""
    vehicle = VehicleParams()
    lanes = map_from_waypoints(straight_road())
    route = xy_from_carla(np.array([[-50.0, 0.0], [400.0, 0.0]]))
    loop = PlanningLoop(planner, vehicle, lanes, route, max_steer_rad=np.deg2rad(70.0))
    x, v, lead_x = 0.0, hero_speed, lead_gap_m
    controls, plan_s = [], []
    n = int(round(seconds / CARLA_TICK_S))
    for k in range(n):
        t = k * CARLA_TICK_S
        ego = actor_state("hero", "vehicle.lincoln.mkz_2020", (x, 0.0, 0.0), 0.0, (v, 0.0, 0.0), (2.45, 1.07, 0.75))
        lead = actor_state(7, "vehicle.audi.a2", (lead_x, 0.0, 0.0), 0.0, (lead_speed, 0.0, 0.0), (1.85, 0.9, 0.77))
        before = loop.replans
        t0 = time.perf_counter()
        c = loop.step(t, ego, [lead])
        if loop.replans > before:
            plan_s.append(time.perf_counter() - t0)
        for key, lo in (("throttle", 0.0), ("steer", -1.0), ("brake", 0.0)):
            if not lo <= c[key] <= 1.0 or not np.isfinite(c[key]):
                raise ValueError(f"the adapter produced {key}={c[key]!r}; CARLA needs it in [{lo}, 1]")
        controls.append(c)
        a = 4.0 * c["throttle"] - 8.0 * c["brake"]
        v = max(v + a * CARLA_TICK_S, 0.0)
        x += v * CARLA_TICK_S
        lead_x += lead_speed * CARLA_TICK_S
    return {"ticks": n, "replans": loop.replans, "final_speed": v, "final_gap_m": lead_x - x - 2.45 - 1.85,
            "mean_throttle": float(np.mean([c["throttle"] for c in controls])),
            "brake_ticks": int(sum(c["brake"] > 0 for c in controls)),
            "max_abs_steer": float(max(abs(c["steer"]) for c in controls)),
            "ms_per_replan": 1000.0 * float(np.mean(plan_s))}
