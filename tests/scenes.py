"""Tiny hand-made scenes for tests with answers that can be worked out by hand."""

import numpy as np

from r2se.data.scene import AgentTrack, EgoTrack, Lane, MapData, ReferenceTrajectory, Route, Scene

T = np.round(np.arange(0, 51) * 0.1, 10)  # 0 ... 5 s


def rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def agent(aid, x0, y0, vx=0.0, vy=0.0, heading=0.0, typ="vehicle", length=4.8, width=2.0):
    return AgentTrack(id=aid, type=typ, length=length, width=width, t=T, x=x0 + vx * T, y=y0 + vy * T,
                      heading=np.full_like(T, heading), vx=np.full_like(T, vx), vy=np.full_like(T, vy))


def straight_plan(v0, accel=0.0, lateral=0.0):
    """Plan [8, 3]: speed v0 + accel t (>= 0) along x, optional constant lateral offset."""
    t = np.arange(1, 9) * 0.5
    t_stop = np.where(accel < 0, -v0 / accel if accel else np.inf, np.inf)
    tt = np.minimum(t, t_stop)
    x = v0 * tt + 0.5 * accel * tt**2
    return np.stack([x, np.full(8, lateral), np.zeros(8)], axis=1)


def road_scene(agents=(), v0=10.0, reference_speed=None, n_lanes=2, length=200.0, intersections=(),
               token="hand"):
    """Two-lane road along +x: lane 0 is y in [0, 3.5] (the ego's, on route), lane 1 y in [3.5, 7].

    The ego starts at x = 0, y = 1.75 with speed v0. The reference drives straight at
    ``reference_speed`` (default v0).
    """
    w = 3.5
    lanes = tuple(
        Lane(id=f"lane_{i}", polygon=rect(-50, length, i * w, (i + 1) * w),
             centerline=np.array([[-50, (i + 0.5) * w], [length, (i + 0.5) * w]]), speed_limit=15.0)
        for i in range(n_lanes)
    )
    ego = EgoTrack(t=T, x=v0 * T, y=np.full_like(T, 1.75), heading=np.zeros_like(T), vx=np.full_like(T, v0),
                   vy=np.zeros_like(T), ax=np.zeros_like(T), ay=np.zeros_like(T))
    vr = v0 if reference_speed is None else reference_speed
    ref = ReferenceTrajectory(t=T, x=vr * T, y=np.full_like(T, 1.75), heading=np.zeros_like(T),
                              vx=np.full_like(T, vr), vy=np.zeros_like(T), ax=np.zeros_like(T), ay=np.zeros_like(T))
    return Scene(token=token, dt=0.1, ego=ego, agents=tuple(agents),
                 map=MapData(drivable_areas=(rect(-50, length, 0, n_lanes * w),), intersections=tuple(intersections),
                             lanes=lanes),
                 route=Route(lane_ids=("lane_0",), centerline=np.array([[-50, 1.75], [length, 1.75]])),
                 reference=ref)


def transform_scene(scene, theta, tx, ty):
    """The same scene in another global frame: rotate by theta, then translate by (tx, ty)."""
    from dataclasses import replace

    from r2se.data.scene import Lane, MapData, ReferenceTrajectory, Route

    c, s = np.cos(theta), np.sin(theta)

    def pts(p):
        p = np.asarray(p)
        return np.stack([c * p[:, 0] - s * p[:, 1] + tx, s * p[:, 0] + c * p[:, 1] + ty], axis=1)

    def xy(x, y):
        q = pts(np.stack([x, y], axis=1))
        return q[:, 0], q[:, 1]

    ex, ey = xy(scene.ego.x, scene.ego.y)
    ego = replace(scene.ego, x=ex, y=ey, heading=scene.ego.heading + theta)
    agents = []
    for a in scene.agents:
        ax, ay = xy(a.x, a.y)
        agents.append(replace(a, x=ax, y=ay, heading=a.heading + theta, vx=c * a.vx - s * a.vy,
                              vy=s * a.vx + c * a.vy))
    m = scene.map
    lanes = tuple(Lane(id=l.id, polygon=pts(l.polygon), centerline=pts(l.centerline), successors=l.successors,
                       speed_limit=l.speed_limit) for l in m.lanes)
    new_map = MapData(drivable_areas=tuple(pts(p) for p in m.drivable_areas),
                      intersections=tuple(pts(p) for p in m.intersections), lanes=lanes)
    route = Route(lane_ids=scene.route.lane_ids, centerline=pts(scene.route.centerline))
    ref = None
    if scene.reference is not None:
        r = scene.reference
        rx, ry = xy(r.x, r.y)
        ref = ReferenceTrajectory(t=r.t, x=rx, y=ry, heading=r.heading + theta, vx=r.vx, vy=r.vy, ax=r.ax, ay=r.ay)
    return replace(scene, ego=ego, agents=tuple(agents), map=new_map, route=route, reference=ref)
