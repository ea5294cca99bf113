"""A sound benchmark: the expert drives on the map, routes follow its lanes, every obstacle is
logged, and no input depends on the future (the sound-benchmark issue)."""

from dataclasses import replace

import numpy as np
import pytest
import shapely

from r2se.bench.build import iter_scenes
from r2se.bench.episode import STATIC_OBJECT_TYPE, EpisodeLog, run_episode
from r2se.bench.scenes import RoadGeometry, backward_rate, progress_along, route_centerline, window_scene
from r2se.data.sensors import sense


def _box(x, y, h, length, width):
    b = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
    return shapely.affinity.translate(shapely.affinity.rotate(b, h, use_radians=True, origin=(0, 0)), x, y)


def test_backward_rate_by_hand():
    v = np.array([10.0, 10.5, 11.5, 11.0])
    assert np.allclose(backward_rate(v, 0.1), [5.0, 5.0, 10.0, -5.0])
    assert np.allclose(backward_rate(np.array([3.0]), 0.1), [0.0])


def test_every_logged_position_lies_on_the_drivable_area(smoke_data):
    """Ego and agent box centres of every smoke scene, at every sample, are inside the scene's own
    drivable area (lanes + shoulder + junctions), except agents that have driven past the end
    of the road (highway-env lets them go on) and the static objects (placed at a lane's end)."""
    checked = outside = 0
    for scene in iter_scenes(smoke_data):
        area = shapely.union_all([shapely.Polygon(p) for p in scene.map.drivable_areas + scene.map.intersections])
        shapely.prepare(area)
        lanes = shapely.union_all([shapely.Polygon(l.polygon).buffer(0) for l in scene.map.lanes])
        e, v = scene.ego, scene.vehicle
        cx = e.x + v.rear_axle_to_center * np.cos(e.heading)
        cy = e.y + v.rear_axle_to_center * np.sin(e.heading)
        assert shapely.contains_xy(area, cx, cy).all(), scene.token  # windows keep the expert on the map
        for a in scene.agents:
            if a.type == STATIC_OBJECT_TYPE:
                continue
            near = np.hypot(a.x - e.x[e.index_t0], a.y - e.y[e.index_t0]) < 100.0
            on_lane = shapely.contains_xy(lanes.buffer(0.5), a.x, a.y) | ~near
            inside = shapely.contains_xy(area, a.x, a.y)
            checked += int(near.sum())
            outside += int((near & on_lane & ~inside).sum())
    assert checked > 1000 and outside == 0


def test_routes_never_turn_back_and_the_expert_progresses_along_them(smoke_data):
    n = 0
    for scene in iter_scenes(smoke_data):
        line = scene.route.centerline
        d = np.diff(line, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        assert np.abs(np.angle(np.exp(1j * np.diff(h)))).max(initial=0.0) < np.pi / 2, scene.token
        e = scene.ego
        fut = (e.t > -1e-6) & (e.t < 4.0 + 1e-6)
        prog, off = progress_along(line, np.stack([e.x[fut], e.y[fut]], 1))
        assert np.all(np.diff(prog) > -0.5), scene.token
        assert off.max() < 3.0, (scene.token, off.max())  # lane changes are in the route
        n += 1
    assert n > 150


def _two_lane_log(change_frame: int, n: int = 120) -> EpisodeLog:
    """A hand-made log on a straight two-lane road (lanes at y = 0 and y = 4): the ego drives
    at 10 m/s in lane 0 and is assigned lane 1 from ``change_frame`` on."""
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road, RoadNetwork

    net = RoadNetwork()
    for k, y in enumerate((0.0, 4.0)):
        net.add_lane("a", "b", StraightLane([0.0, y], [600.0, y]))
    x = 50.0 + 1.0 * np.arange(n)
    y = np.where(np.arange(n) < change_frame, 0.5, 3.5)
    ego = np.stack([x, y, np.zeros(n), np.full(n, 10.0), np.zeros(n), np.zeros(n)], 1)
    lanes = [("a", "b", 0 if f < change_frame else 1) for f in range(n)]
    return EpisodeLog("highway", 0, np.arange(n) * 0.1, ego, lanes, np.zeros(n, bool), {}, Road(network=net))


def test_route_follows_a_lane_change_by_hand():
    log = _two_lane_log(change_frame=60)
    roads = RoadGeometry(log)
    names, line = route_centerline(log, roads, 30, set(roads.lanes), log.ego[30, :2], 120.0)
    assert names == ["a>b>0", "a>b>1"]
    # before the change the route is lane 0, after it lane 1; the blend spans 2 s x 10 m/s = 20 m
    # centred on the switch (x = 110 m), monotone in x and y
    y_at = lambda x: float(np.interp(x, line[:, 0], line[:, 1]))  # noqa: E731
    assert y_at(95.0) == pytest.approx(0.0) and y_at(125.0) == pytest.approx(4.0)
    assert y_at(110.0) == pytest.approx(2.0, abs=0.3)
    assert np.all(np.diff(line[:, 0]) > 0) and np.all(np.diff(line[:, 1]) >= -1e-9)
    # no lane change: the route stays in lane 0
    log0 = _two_lane_log(change_frame=10_000)
    names0, line0 = route_centerline(log0, RoadGeometry(log0), 30, set(roads.lanes), log0.ego[30, :2], 120.0)
    assert names0 == ["a>b>0"] and np.allclose(line0[:, 1], 0.0)


def test_merge_obstacle_is_logged_and_agrees_with_the_simulators_collision():
    """merge-v0's obstacle at the end of the merge lane is logged as a static object; an ego
    driven straight down the merge lane crashes in highway-env exactly when its box first
    overlaps the logged obstacle's box."""
    from r2se.closedloop.routes import RAMP_LANE

    def start(road, ego):  # on the merge lane's straight part, heading along it
        lane = road.network.get_lane(("b", "c", 2))
        ego.position, ego.heading, ego.speed = lane.position(10.0, 0.0), lane.heading_at(10.0), 10.0
        ego.lane_index = ego.target_lane_index = ("b", "c", 2)
        ego.lane = lane

    log = run_episode("merge", 3, 12.0, warmup_s=0.0, takeover_frame=1, start=start, stop_when_off_road=False,
                      controller=lambda f, get_log, ego: {"acceleration": 0.0, "steering": 0.0})
    assert RAMP_LANE  # the same map as the closed-loop merging routes
    static = [k for k, t in log.agent_types.items() if t == STATIC_OBJECT_TYPE]
    assert len(static) == 1
    obs = log.agents[static[0]]
    crash = int(np.flatnonzero(log.ego_crashed)[0])
    from r2se.bench.episode import EGO_LENGTH, EGO_WIDTH

    def overlaps(f):
        o = obs[f]
        return _box(*log.ego[f, :3], EGO_LENGTH, EGO_WIDTH).intersects(_box(o[0], o[1], o[2], o[4], o[5]))

    assert overlaps(crash) and not overlaps(crash - 2)
    scene_log = replace(log)
    roads = RoadGeometry(scene_log)
    f0 = max(20, crash - 30)
    scene = window_scene(scene_log, roads, f0, "merge_obstacle", "test", with_reference=False)
    assert any(a.type == STATIC_OBJECT_TYPE for a in scene.agents)  # the scorer and the sensors get it


def test_no_input_depends_on_the_future():
    """Changing every state after t0 (ego and agents) leaves the sensors, the ego status and the
    planner features unchanged; the route (navigation, from the log as NAVSIM's) is held fixed."""
    from r2se.planner.features import scene_features

    log = run_episode("highway", 7, 10.0)
    roads = RoadGeometry(log)
    f0 = 40
    rng = np.random.default_rng(0)
    ego = log.ego.copy()
    ego[f0 + 1:, :4] += rng.normal(0.0, 1.0, ego[f0 + 1:, :4].shape)
    agents = {}
    for k, a in log.agents.items():
        b = a.copy()
        b[f0 + 1:, :4] += rng.normal(0.0, 1.0, b[f0 + 1:, :4].shape)
        agents[k] = b
    moved = replace(log, ego=ego, agents=agents)
    a = window_scene(log, roads, f0, "a", "test", with_reference=False)
    b = window_scene(moved, roads, f0, "a", "test", with_reference=False)
    b = replace(b, route=a.route)
    assert not np.allclose(a.ego.x, b.ego.x)
    sa, sb = sense(a), sense(b)
    assert np.array_equal(sa.bev, sb.bev) and np.array_equal(sa.ego_status, sb.ego_status)
    fa, fb = scene_features(a), scene_features(b)
    for key in ("bev", "ego_status", "boxes", "box_mask", "semantic"):
        assert np.array_equal(fa[key], fb[key]), key
