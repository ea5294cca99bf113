"""Routes and Bench2Drive-style route metrics: completion in order, the route end, the expert's route, ramp starts."""

import numpy as np

from r2se.closedloop.runner import ClosedLoopConfig, run_closed_loop
from r2se.eval.baselines import constant_velocity


def straight_log(xs, family="highway"):
    """A log of an ego at 10 m/s along x, at positions ``xs`` (one per 0.1 s frame), no agents."""
    from r2se.bench.episode import EpisodeLog

    n = len(xs)
    ego = np.zeros((n, 6))
    ego[:, 0] = xs
    ego[:, 3] = 10.0
    return EpisodeLog(family, 0, np.arange(n) * 0.1, ego, [None] * n, np.zeros(n, bool), {}, None)


def test_route_metrics_hand_values():
    from r2se.closedloop.routes import route_metrics

    log = straight_log
    expert = log(np.linspace(0, 10, 11))
    half = log(np.minimum(np.linspace(0, 10, 11), 5.0))
    m = route_metrics(half, expert, 0, np.ones(11, bool), [{"frame": 3, "id": "a", "type": "vehicle"}])
    assert abs(m["RC"] - 0.5) < 1e-9 and abs(m["IS"] - 0.6) < 1e-12 and abs(m["DS"] - 0.3) < 1e-9
    assert not m["success"] and m["timeout"]
    assert route_metrics(expert, expert, 0, np.ones(11, bool), [])["success"]
    # every infraction counts, each with its own coefficient: vehicle 0.60 x static 0.65 x pedestrian 0.50
    three = [{"frame": 1, "id": "a", "type": "vehicle"}, {"frame": 2, "id": "b", "type": "barrier"},
             {"frame": 4, "id": "c", "type": "pedestrian"}]
    m = route_metrics(expert, expert, 0, np.ones(11, bool), three)
    assert abs(m["IS"] - 0.60 * 0.65 * 0.50) < 1e-12 and m["RC"] == 1.0 and not m["success"]
    assert (m["collisions_vehicle"], m["collisions_static"], m["collisions_pedestrian"]) == (1, 1, 1)
    # off the map for 2 of the 9 m driven until the route is complete (the end within 1 m, at
    # frame 9): IS is scaled by 1 - 2 / 9
    off = np.ones(11, bool)
    off[4:6] = False
    m = route_metrics(expert, expert, 0, off, [])
    assert abs(m["off_road_share"] - 2 / 9) < 1e-9 and abs(m["IS"] - 7 / 9) < 1e-9 and not m["success"]


def test_collision_events_count_every_contact_once():
    from r2se.bench.episode import EpisodeLog
    from r2se.closedloop.routes import collision_events

    n = 100
    ego = np.zeros((n, 6))
    ego[:, 0] = np.arange(n) * 1.0
    crashed = np.zeros(n, bool)
    crashed[[10, 11, 12, 40, 90]] = True  # one contact of 3 frames, 2.8 s later again, 5 s after that again
    car = np.full((n, 6), np.nan)
    car[:, :] = [0, 0, 0, 0, 4.5, 2.0]
    car[:, 0] = ego[:, 0] + 3.0  # always just ahead
    wall = np.full((n, 6), np.nan)
    wall[88:92] = [91.0, 0.0, 0.0, 0.0, 2.0, 2.0]
    log = EpisodeLog("merge", 0, np.arange(n) * 0.1, ego, [None] * n, crashed, {"veh_000": car, "obj_000": wall},
                     None, agent_types={"obj_000": "barrier"})
    ev = collision_events(log, 0)
    assert [(e["frame"], e["id"], e["type"]) for e in ev] == [(10, "veh_000", "vehicle"), (90, "obj_000", "barrier")]


def test_the_closed_loop_route_is_the_route_logs_route():
    """At the takeover the closed-loop scene is the open-loop scene of the expert's log: same route
    (the intersection exit the expert takes), not the map's first successor."""
    from r2se.bench.scenes import RoadGeometry, window_scene
    from r2se.closedloop.routes import expert_log, routes, setup_for

    route = next(r for r in routes(1, 0) if r.ability == "give_way")  # an intersection route
    expert = expert_log(route)
    ref = window_scene(expert, RoadGeometry(expert), 20, "ref", "test", with_reference=False)
    first = {}

    def planner(scene):
        first.setdefault("scene", scene)
        return constant_velocity(scene)

    run_closed_loop(route.family, route.seed, planner, ClosedLoopConfig(duration_s=1.0), setup=setup_for(route),
                    route_log=expert)
    got = first["scene"].route
    assert got.lane_ids == ref.route.lane_ids and np.allclose(got.centerline[-1], ref.route.centerline[-1])
    first.clear()
    run_closed_loop(route.family, route.seed, planner, ClosedLoopConfig(duration_s=1.0), setup=setup_for(route))
    assert first["scene"].route.lane_ids != ref.route.lane_ids  # the first successor leads to another exit


def test_route_progress_is_sequential():
    from r2se.closedloop.routes import path_progress

    u_turn = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 10.0], [0.0, 10.0]])  # 210 m
    # along the first leg, then a jump across to the last leg: that part of the route is not reached
    xy = np.array([[0.0, 0.0], [5.0, 0.5], [5.0, 9.5]])
    prog = path_progress(u_turn, xy)
    assert prog[1] == 5.0 and np.isnan(prog[2])
    # driven in order, the same point counts: 100 + 10 + 95 m
    xy = np.array([[x, 0.0] for x in range(0, 101, 10)] + [[100.0, 5.0]] + [[x, 10.0] for x in range(95, 4, -10)])
    assert path_progress(u_turn, xy)[-1] == 205.0
    # an invalid (off-map) point makes no progress
    assert np.isnan(path_progress(u_turn, xy[:3], valid=np.array([True, True, False]))[2])


def test_leaving_the_map_after_the_route_is_complete_is_no_infraction():
    from r2se.closedloop.routes import route_metrics

    def log(xs):
        return straight_log(xs, "merge")

    expert = log(np.minimum(np.arange(13), 10.0))  # the road ends at x = 10 m
    faster = log(np.arange(13) * 1.2)  # reaches the end at frame 9, then drives off the map's end
    on_map = faster.ego[:, 0] <= 10.0
    m = route_metrics(faster, expert, 0, on_map, [])
    assert m["RC"] == 1.0 and m["off_road_frames"] == 0 and m["success"] and m["first_off_road"] is None
    early = on_map.copy()
    early[5] = False  # off the map half-way: an infraction
    m = route_metrics(faster, expert, 0, early, [])
    assert m["off_road_frames"] == 1 and m["first_off_road"] == 5 and not m["success"]


def test_merging_routes_start_on_the_ramp_and_the_expert_joins_the_main_road():
    from r2se.closedloop.routes import RAMP_LANE, expert_log, routes

    route = next(r for r in routes(1, 0) if r.ability == "merging")
    log = expert_log(route)
    lanes = [li for li in log.ego_lane if li is not None]
    assert tuple(lanes[0]) == RAMP_LANE and tuple(lanes[-1])[:2] == ("c", "d")  # from the ramp onto the main road
    assert not log.ego_crashed.any()


def test_cut_in_routes_put_a_braking_car_into_the_egos_lane():
    from r2se.closedloop.routes import CUT_IN_FINAL_SPEED, expert_log, routes, setup_for

    route = next(r for r in routes(2, 0) if r.ability == "emergency_brake" and r.index == 1)  # odd: a cut-in
    log = expert_log(route)
    assert not log.ego_crashed.any()  # the IDM expert brakes in time
    start = 20
    lane = log.road.network.get_lane(log.ego_lane[start])
    v0 = log.ego[start, 3]
    cut = None
    for a in log.agents.values():  # the cut-in car: in the next lane at the takeover, in the ego's lane later
        seen = np.flatnonzero(~np.isnan(a[:, 0]))  # logged while near the ego
        if np.isnan(a[start, 0]):
            continue
        last = a[seen[-1]]
        lat0 = lane.local_coordinates(a[start, :2])[1]
        lat1 = lane.local_coordinates(last[:2])[1]
        s0 = lane.local_coordinates(a[start, :2])[0] - lane.local_coordinates(log.ego[start, :2])[0]
        if 3.0 < abs(lat0) < 5.0 and abs(lat1) < 1.0 and abs(s0 - 25.0) < 1.0:
            cut = last
    assert cut is not None
    assert abs(cut[3] - CUT_IN_FINAL_SPEED * v0) < 0.5  # it braked to 40 % of its speed and held it
    r = run_closed_loop(route.family, route.seed, constant_velocity, ClosedLoopConfig(duration_s=8.0),
                        setup=setup_for(route))
    assert r.collision_frame is not None  # driving on at constant speed runs into it
