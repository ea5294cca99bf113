"""CARLA -> r2se: frames (hand values), actors from real carla objects, lanes, scenes, controls."""

import numpy as np
import pytest

from r2se.closedloop.leaderboard.convert import (ControlConfig, PlanningLoop, SceneBuilder, SpeedPID, WaypointSample,
                                                 actor_state, densify, heading_from_carla, longitudinal,
                                                 map_from_waypoints, steer_to_carla, xy_from_carla)
from r2se.closedloop.leaderboard.dryrun import dry_run, straight_road
from r2se.data.scene import VehicleParams


def test_frames_hand_values():
    assert xy_from_carla([10.0, 5.0, 2.0]).tolist() == [10.0, -5.0]
    assert abs(heading_from_carla(90.0) + np.pi / 2) < 1e-12  # CARLA yaw 90 (toward +y, "south") is -pi/2 here
    assert abs(heading_from_carla(-180.0) - np.pi) < 1e-12
    assert steer_to_carla(0.1, 0.5) == pytest.approx(-0.2)  # a left turn here is a negative CARLA steer
    assert steer_to_carla(-2.0, 0.5) == 1.0


def test_actor_state_from_real_carla_objects():
    import carla

    from r2se.closedloop.leaderboard.agent import state_of, vehicle_params

    tr = carla.Transform(carla.Location(10.0, 5.0, 0.0), carla.Rotation(yaw=90.0))
    bb = carla.BoundingBox(carla.Location(1.0, 0.0, 0.5), carla.Vector3D(2.4, 1.0, 0.8))
    a = state_of(42, "vehicle.tesla.model3", tr, bb, carla.Vector3D(0.0, 10.0, 0.0))
    # the box centre is 1 m ahead of the origin along yaw 90 (CARLA +y): (10, 6) there, (10, -6) here
    assert (a.id, a.type) == ("42", "vehicle")
    assert a.x == pytest.approx(10.0, abs=1e-5) and a.y == pytest.approx(-6.0, abs=1e-5)
    assert a.heading == pytest.approx(-np.pi / 2) and (a.vx, a.vy) == pytest.approx((0.0, -10.0))
    assert (a.length, a.width) == pytest.approx((4.8, 2.0))
    assert state_of(1, "walker.pedestrian.0001", tr, bb, carla.Vector3D()).type == "pedestrian"
    assert state_of(2, "vehicle.bh.crossbike", tr, bb, carla.Vector3D()).type == "bicycle"
    assert state_of(3, "static.prop.trafficcone01", tr, bb, carla.Vector3D()).type == "traffic_cone"
    # axles from the wheels (cm): front at x = +1.4 m, rear at -1.5 m, the box centre at 0
    v = vehicle_params((2.45, 1.05), [(140, -80), (140, 80), (-150, -80), (-150, 80)], (0.0, 0.0), 0.0)
    assert v.wheel_base == pytest.approx(2.9) and v.rear_axle_to_center == pytest.approx(1.5)
    assert (v.length, v.width) == pytest.approx((4.9, 2.1))


def test_lanes_from_waypoints_hand_values():
    fwd = [WaypointSample(1, 0, -1, s, s, 0.0, 0.0, 3.5) for s in (0.0, 2.0, 4.0)]
    # OpenDRIVE s grows against the travel direction (yaw 180): the centreline must run along travel
    back = [WaypointSample(2, 0, 1, s, s, -3.5, 180.0, 3.0, is_junction=True) for s in (0.0, 2.0, 4.0)]
    m = map_from_waypoints(fwd + back)
    a, b = m.lane("1_0_-1"), m.lane("2_0_1")
    assert a.centerline.tolist() == [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]
    assert np.allclose(a.polygon, [[0, 1.75], [2, 1.75], [4, 1.75], [4, -1.75], [2, -1.75], [0, -1.75]])
    assert b.centerline[:, 0].tolist() == [4.0, 2.0, 0.0] and np.allclose(b.centerline[:, 1], 3.5)
    assert np.allclose(b.polygon[0], [4.0, 3.5 - 1.5])  # left of a lane heading -x is -y
    assert len(m.drivable_areas) == 1 and len(m.intersections) == 1
    assert np.allclose(densify(np.array([[0.0, 0.0], [0.0, 2.5]])), [[0, 0], [0, 1], [0, 2], [0, 2.5]])


def test_scene_builder_keeps_10hz_history_and_builds_a_valid_scene():
    from r2se.data.io import scene_from_dict, scene_to_dict
    from r2se.data.sensors import sense

    vehicle = VehicleParams()
    b = SceneBuilder(vehicle)
    for k in range(60):  # 3 s at 20 Hz, ego at 10 m/s along CARLA +x, a car stopped 30 m ahead
        t = k * 0.05
        ego = actor_state("hero", "vehicle.lincoln.mkz_2020", (10.0 * t, 0.0, 0.0), 0.0, (10.0, 0.0, 0.0), (2.4, 1.0, 0.7))
        car = actor_state(9, "vehicle.audi.a2", (60.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0), (1.9, 0.9, 0.8))
        b.record(t, ego, [car, ego])  # the hero among the actors is dropped
    lanes = map_from_waypoints(straight_road())
    scene = b.scene(lanes, densify(xy_from_carla(np.array([[-50.0, 0.0], [400.0, 0.0]]))), "carla_t")
    e = scene.ego
    assert len(e.t) == 21 and e.t[0] == pytest.approx(-2.0) and e.t[-1] == 0.0  # 2 s at 10 Hz
    assert e.x[-1] == pytest.approx(29.0 - vehicle.rear_axle_to_center)  # last kept tick: t = 2.9 s (2.95 is off the grid)
    assert np.allclose(e.vx, 10.0) and np.allclose(e.ax, 0.0)
    assert [a.id for a in scene.agents] == ["9"] and len(scene.agents[0].t) == 21
    assert scene.route.lane_ids == ("1_0_-1",) and len(scene.map.lanes) == 2
    again = scene_from_dict(scene_to_dict(scene))  # a valid r2se.scene/1 scene
    assert again.token == "carla_t"
    frame = sense(scene)
    assert frame.bev[3:].sum() > 0 and frame.ego_status[0] == pytest.approx(10.0)


def test_longitudinal_control_transfuser_rule():
    cfg = ControlConfig()
    pid = SpeedPID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_window)
    # desired 10 m/s at 5 m/s: the error is clipped to 0.25; P 5 * 0.25 + I 0.5 * 0.25 + D 1.0 * 0 = 1.375 -> 0.75
    assert longitudinal(10.0, 5.0, pid, cfg) == (0.75, 0.0)
    assert longitudinal(0.2, 5.0, pid, cfg) == (0.0, 1.0)  # desired below 0.4 m/s: brake
    assert longitudinal(10.0, 11.5, pid, cfg) == (0.0, 1.0)  # 1.15x too fast: brake
    pid2 = SpeedPID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_window)
    t, _ = longitudinal(10.0, 9.9, pid2, cfg)  # error 0.1: 5 * 0.1 + 0.5 * 0.1 = 0.55
    assert t == pytest.approx(0.55)
    t, _ = longitudinal(10.0, 9.95, pid2, cfg)  # error 0.05: 0.25 + 0.5 * 0.075 + 1.0 * (0.05 - 0.1) = 0.2375
    assert t == pytest.approx(0.2375)


def test_planning_loop_replans_at_2hz_and_brakes_for_a_plan_that_stops():
    seen = []

    def stop_if_car_ahead(scene):
        e = scene.ego
        ahead = [a for a in scene.agents if 0 < a.x[-1] - e.x[e.index_t0] < 40 and abs(a.y[-1] - e.y[e.index_t0]) < 2]
        seen.append(len(ahead))
        v = 0.0 if ahead else 8.0
        return np.stack([v * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=1)

    r = dry_run(stop_if_car_ahead, seconds=2.0, lead_gap_m=30.0, lead_speed=0.0)
    assert r["replans"] == 4 and r["ticks"] == 40 and seen == [1, 1, 1, 1]  # t = 0, 0.5, 1.0, 1.5 s
    assert r["brake_ticks"] == 40 and r["final_speed"] == 0.0 and r["max_abs_steer"] < 1e-9
    free = dry_run(stop_if_car_ahead, seconds=2.0, lead_gap_m=300.0, hero_speed=3.0)
    assert free["brake_ticks"] == 0 and free["mean_throttle"] > 0.1


def test_planning_loop_steers_toward_a_plan_that_turns():
    def turn_right(scene):  # r2se frame: right is -y, a CARLA steer > 0
        x = np.arange(1, 9) * 4.0
        return np.stack([x, -0.05 * x ** 2, -np.arctan(0.1 * x)], axis=1)

    loop = PlanningLoop(turn_right, VehicleParams(), map_from_waypoints(straight_road()),
                        xy_from_carla(np.array([[-50.0, 0.0], [400.0, 0.0]])), max_steer_rad=np.deg2rad(70.0))
    ego = actor_state("hero", "vehicle.lincoln.mkz_2020", (0.0, 0.0, 0.0), 0.0, (8.0, 0.0, 0.0), (2.45, 1.07, 0.75))
    c = loop.step(0.0, ego, [])
    assert c["steer"] > 0.02 and c["brake"] == 0.0
