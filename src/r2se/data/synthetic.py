"""Small generated scenes with known answers (numpy only), for tests and benchmarks.

``straight_road`` builds a multi-lane straight road cut into roadblocks, lane polygons per
roadblock and lane, a route along the ego lane and agents that drive at constant speed in their
lanes (plus optional parked cars and cones). Everything is deterministic in ``seed``.
"""

from __future__ import annotations

import numpy as np

from r2se.data.scene import AgentTrack, EgoTrack, Lane, MapData, Route, Scene, VehicleParams

LANE_WIDTH = 3.5  # [m]


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def straight_road(seed: int = 0, n_lanes: int = 3, length_m: float = 300.0, n_blocks: int = 8,
                  n_agents: int = 20, ego_speed: float = 10.0, ego_lane: int = 1, dt: float = 0.1,
                  history_s: float = 2.0, future_s: float = 5.0, extra_static: int = 0) -> Scene:
    """A straight road along +x from x = -length/4; lane i spans y in [i W, (i + 1) W].

    The ego starts at x = 0 in lane ``ego_lane`` at ``ego_speed`` m/s and drives on at constant
    speed (its logged future). Agents get random lanes, positions and speeds (seeded).
    """
    rng = np.random.default_rng(seed)
    x_start, x_end = -length_m / 4.0, 3.0 * length_m / 4.0
    edges = np.linspace(x_start, x_end, n_blocks + 1)
    drivable = [_rect(a, b, 0.0, n_lanes * LANE_WIDTH) for a, b in zip(edges[:-1], edges[1:])]
    lanes = []
    for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        for i in range(n_lanes):
            yc = (i + 0.5) * LANE_WIDTH
            succ = [f"lane_{i}_{j + 1}"] if j + 1 < n_blocks else []
            lanes.append(Lane(id=f"lane_{i}_{j}", polygon=_rect(a, b, i * LANE_WIDTH, (i + 1) * LANE_WIDTH),
                              centerline=np.array([[a, yc], [b, yc]]), successors=tuple(succ), speed_limit=15.0))
    y_ego = (ego_lane + 0.5) * LANE_WIDTH
    route = Route(lane_ids=tuple(f"lane_{ego_lane}_{j}" for j in range(n_blocks)),
                  centerline=np.stack([np.linspace(x_start, x_end, 301), np.full(301, y_ego)], axis=1))
    t = np.round(np.arange(-history_s, future_s + 1e-9, dt), 10)
    ego = EgoTrack(t=t, x=ego_speed * t, y=np.full_like(t, y_ego), heading=np.zeros_like(t),
                   vx=np.full_like(t, ego_speed), vy=np.zeros_like(t), ax=np.zeros_like(t), ay=np.zeros_like(t))
    agents = []
    for k in range(n_agents):
        lane = int(rng.integers(n_lanes))
        x0 = float(rng.uniform(-60.0, 120.0))
        speed = float(rng.uniform(0.0, 14.0)) if rng.random() > 0.15 else 0.0
        if lane == ego_lane:  # keep the ego lane passable: a gap around the ego, no parked car close ahead
            if abs(x0) < 15.0:
                x0 = 15.0 * np.sign(x0 if x0 != 0 else 1.0) + x0
            if 0.0 < x0 < 80.0:
                x0, speed = x0 + 20.0, max(speed, 0.8 * ego_speed)
        y0 = (lane + 0.5) * LANE_WIDTH + float(rng.normal(0, 0.2))
        agents.append(AgentTrack(id=f"car_{k}", type="vehicle", length=float(rng.uniform(4.2, 5.2)),
                                 width=float(rng.uniform(1.8, 2.1)), t=t, x=x0 + speed * t, y=np.full_like(t, y0),
                                 heading=np.zeros_like(t), vx=np.full_like(t, speed), vy=np.zeros_like(t)))
    for k in range(extra_static):
        x0 = float(rng.uniform(5.0, 100.0))
        y0 = float(rng.choice([0.3, n_lanes * LANE_WIDTH - 0.3]))
        agents.append(AgentTrack(id=f"cone_{k}", type="traffic_cone", length=0.5, width=0.5, t=t[:1] * 0 + 0.0,
                                 x=np.array([x0]), y=np.array([y0]), heading=np.zeros(1), vx=np.zeros(1),
                                 vy=np.zeros(1)))
    return Scene(token=f"synthetic_straight_{seed}", dt=dt, ego=ego, agents=tuple(agents),
                 map=MapData(drivable_areas=tuple(drivable), intersections=(), lanes=tuple(lanes)), route=route,
                 vehicle=VehicleParams(), log=f"synthetic_{seed}")


def plan_set(m: int, seed: int = 0, v0: float = 10.0) -> np.ndarray:
    """M diverse plans [M, 8, 3] (ego frame): speed changes, lateral shifts and curvature."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    acc = rng.uniform(-4.0, 3.0, m)[:, None]
    v = np.clip(v0 + acc * t, 0.0, None)
    s = np.cumsum(np.concatenate([np.zeros((m, 1)), 0.5 * (v[:, :-1] + v[:, 1:]) * 0.5], axis=1), axis=1)
    s = s + 0.5 * (v0 + v[:, :1]) * 0.5 - s[:, :1]
    curv = rng.normal(0.0, 0.01, m)[:, None]
    lat = rng.normal(0.0, 1.5, m)[:, None] * np.clip(t / 3.0, 0, 1) ** 2
    heading = curv * s
    x = s * np.cos(heading)
    y = s * np.sin(heading) + lat
    return np.stack([x, y, heading], axis=-1)
