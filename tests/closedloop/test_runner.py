"""Closed loop: driving into a stopped car is a collision; a plan that leaves the road is caught."""

import numpy as np
import pytest

from r2se.closedloop.runner import ClosedLoopConfig, pure_pursuit, run_closed_loop
from r2se.eval.baselines import constant_velocity

CFG = ClosedLoopConfig(duration_s=8.0)


def stopped_car_ahead(distance_m):
    def setup(road, ego, rng):
        from highway_env.vehicle.kinematics import Vehicle

        lane = road.network.get_lane(ego.lane_index)
        s, _ = lane.local_coordinates(ego.position)
        car = Vehicle(road, lane.position(s + distance_m, 0.0), lane.heading_at(s + distance_m), 0.0)
        car.LENGTH, car.WIDTH = 4.8, 2.0
        road.vehicles.append(car)
    return setup


def test_driving_into_a_stopped_car_is_a_collision():
    r = run_closed_loop("highway", 5, constant_velocity, CFG, setup=stopped_car_ahead(40.0))
    assert r.collision_frame is not None and r.collision_frame < 40  # within 4 s at highway speed
    free = run_closed_loop("highway", 5, constant_velocity, CFG)  # the same route without the stopped car
    assert free.collision_frame is None and free.off_road_frames == 0 and free.replans >= 16


def test_a_plan_leaving_the_road_is_caught():
    def veer_left(scene):
        t = np.arange(1, 9) * 0.5
        x = float(scene.ego.vx[scene.ego.index_t0]) * t
        return np.stack([x, 0.08 * x ** 2, np.arctan(0.16 * x)], axis=1)

    r = run_closed_loop("highway", 5, veer_left, CFG)
    assert r.off_road_frames > 10


def test_closed_loop_is_deterministic():
    a = run_closed_loop("highway", 7, constant_velocity, ClosedLoopConfig(duration_s=4.0))
    b = run_closed_loop("highway", 7, constant_velocity, ClosedLoopConfig(duration_s=4.0))
    assert np.array_equal(a.log.ego, b.log.ego)


def test_pure_pursuit_hand_values():
    plan = np.stack([np.arange(9) * 5.0, np.zeros(9), np.zeros(9)], axis=1)  # straight, 10 m/s
    act = pure_pursuit(plan, np.zeros(2), 0.0, 9.0, 0.0, CFG, wheelbase_m=2.5)
    assert abs(act["steering"]) < 1e-9 and abs(act["acceleration"] - (10.0 - 9.0) / 0.5) < 1e-9
    left = plan.copy()
    left[:, 1] = 2.0  # the path is 2 m to the left: steer left
    assert pure_pursuit(left, np.zeros(2), 0.0, 8.0, 0.0, CFG, wheelbase_m=2.5)["steering"] > 0
    # lookahead max(4, 8 * 1) = 8 m: the target (8, 2) is at alpha = atan2(2, 8) (interpolated on the plan)
    alpha = np.arctan2(2.0, 8.0)
    d = np.hypot(8.0, 2.0)  # pure pursuit: delta = atan(2 L sin(alpha) / l_d), l_d = 8 m
    steer = pure_pursuit(left, np.zeros(2), 0.0, 8.0, 0.0, CFG, wheelbase_m=2.5)["steering"]
    assert d > 8.0 and abs(steer - np.arctan(2 * 2.5 * np.sin(alpha) / 8.0)) < 0.02


def test_speed_control_follows_a_braking_plan_without_lag():
    # the plan brakes at 3 m/s^2 from 17.6 m/s: segment speeds are 17.6 - 3 * (0.25 + 0.5 k);
    # 0.5 s ahead the plan runs at 16.1 m/s, reached in 0.5 s: a = (16.1 - 17.6) / 0.5 = -3.0
    t = np.arange(9) * 0.5
    x = 17.6 * t - 1.5 * t ** 2
    plan = np.stack([x, np.zeros(9), np.zeros(9)], axis=1)
    act = pure_pursuit(plan, np.zeros(2), 0.0, 17.6, 0.0, CFG, wheelbase_m=5.0)
    assert abs(act["acceleration"] + 3.0) < 1e-9
    # a plan that stays put: from 0.2 m/s, a = (0 - 0.2) / 0.5, which cannot overshoot below 0 m/s in one 0.1 s step
    stop = np.zeros((9, 3))
    assert abs(pure_pursuit(stop, np.zeros(2), 0.0, 0.2, 0.0, CFG, wheelbase_m=5.0)["acceleration"] + 0.4) < 1e-12


def test_tracker_keeps_highway_env_vehicle_on_a_curved_plan():
    """Pure pursuit about highway-env's pivot (L / 2 behind the centre, wheelbase L) follows a
    circle of radius 40 m at 12 m/s within 0.3 m, plans renewed every 0.5 s as in closed loop."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    from r2se.closedloop.runner import kinematic_path

    radius, speed = 40.0, 12.0
    road = Road(RoadNetwork.straight_road_network(1), np_random=np.random.default_rng(0))
    car = Vehicle(road, np.array([0.0, -radius]), 0.0, speed)  # on the circle about (0, 0), heading +x
    car.LENGTH = 5.176
    errors = []
    for step in range(100):  # 10 s: three quarters of the circle
        h = float(car.heading)
        d = np.array([np.cos(h), np.sin(h)])
        pivot = car.position - car.LENGTH / 2 * d
        if step % 5 == 0:
            rear = car.position - 1.461 * d
            phi0 = np.arctan2(rear[1], rear[0])
            phi = phi0 + speed * np.arange(9) * 0.5 / radius
            plan = np.stack([radius * np.cos(phi), radius * np.sin(phi), phi + np.pi / 2], axis=1)  # rear axle
            path, t0 = kinematic_path(plan, car.LENGTH), step * 0.1
        car.action = pure_pursuit(path, pivot, h, float(car.speed), step * 0.1 - t0, CFG, wheelbase_m=car.LENGTH)
        car.step(0.1)
        rear = car.position - 1.461 * np.array([np.cos(car.heading), np.sin(car.heading)])
        errors.append(abs(np.hypot(*rear) - radius))
    assert max(errors) < 0.3 and abs(car.speed - speed) < 0.2


def test_a_contract_planner_drives_in_closed_loop():
    import torch

    from r2se.closedloop.runner import contract_planner
    from r2se.config import ModelConfig
    from r2se.planner.model import Generalist
    from tests.planner.conftest import make_vocab

    torch.manual_seed(0)
    g = Generalist(torch.tensor(make_vocab(16)), ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=1))
    r = run_closed_loop("highway", 5, contract_planner(g), ClosedLoopConfig(duration_s=3.0))
    assert r.replans == 7 and r.frames == 31  # frames 20, 25, ..., 50 and r.distance_m > 0


def test_contract_planner_pickles_and_plans_the_same_on_its_device():
    import pickle

    import torch

    from r2se.closedloop.runner import contract_planner
    from r2se.config import ConfigError, ModelConfig
    from r2se.planner.model import Generalist
    from tests.planner.conftest import make_vocab
    from tests.scenes import agent, road_scene

    torch.manual_seed(0)
    g = Generalist(torch.tensor(make_vocab(16)), ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=1))
    scene = road_scene([agent("a1", 25.0, 0.0, vx=8.0)])
    cpu = contract_planner(g)
    plan = cpu(scene)
    copy = pickle.loads(pickle.dumps(cpu))  # what a spawned worker gets
    assert copy._dev is None and np.array_equal(copy(scene), plan) and plan.shape == (8, 3)
    if not torch.cuda.is_available():  # auto is the CPU here: the same plan
        np.testing.assert_array_equal(contract_planner(g, device="auto")(scene), plan)
    with pytest.raises(ConfigError, match="cpu, cuda, cuda:N or auto"):
        contract_planner(g, device="gpu")


def test_speed_law_feeds_back_the_arc_length_lag_by_hand():
    from r2se.closedloop.runner import plan_arc_length, progress_on_plan

    plan = np.stack([np.arange(9) * 2.5, np.zeros(9), np.zeros(9)], axis=1)  # 5 m/s straight
    assert plan_arc_length(plan, 1.0) == 5.0 and plan_arc_length(plan, 9.0) == 20.0
    assert progress_on_plan(plan, np.array([4.0, 0.7])) == 4.0
    # at t = 1 s the plan is at 5 m; the ego at 4 m at 5 m/s lags 1 m: a = 0 + 0.5 * 1
    act = pure_pursuit(plan, np.array([4.0, 0.0]), 0.0, 5.0, 1.0, CFG, wheelbase_m=5.0)
    assert abs(act["acceleration"] - CFG.position_gain * 1.0) < 1e-9
    # a plan that has stopped at 2 m; the ego 0.5 m past it, rolling at 0.3 m/s: it brakes harder than
    # the speed term alone, a = (0 - 0.3) / 0.5 + 0.5 * (2.0 - 2.5), but never into reverse
    stop = np.zeros((9, 3))
    stop[1:, 0] = 2.0
    a = pure_pursuit(stop, np.array([2.5, 0.0]), 0.0, 0.3, 2.0, CFG, wheelbase_m=5.0)["acceleration"]
    assert abs(a - max(-0.3 / 0.5 - 0.25, -0.3 / 0.1)) < 1e-9


def test_steering_limit_is_highway_envs():
    from highway_env.vehicle.controller import ControlledVehicle

    assert CFG.max_steer_rad == ControlledVehicle.MAX_STEERING_ANGLE
    hard_left = np.stack([np.zeros(9), np.arange(9) * 3.0, np.full(9, np.pi / 2)], axis=1)  # 90 deg to the left
    steer = pure_pursuit(hard_left, np.zeros(2), 0.0, 3.0, 0.0, CFG, wheelbase_m=5.176)["steering"]
    assert 0.6 < steer <= np.pi / 3 + 1e-12


def test_a_planner_that_fails_brakes_the_ego_and_is_counted():
    """NaN plans, wrong shapes and exceptions do not stop the evaluation: the ego brakes, the route is
    driven to its end and the failures are counted with the first reason."""
    calls = {"n": 0}

    def flaky(scene):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise ValueError("bad input")
        return np.full((8, 3), np.nan) if calls["n"] % 3 == 1 else constant_velocity(scene)

    r = run_closed_loop("highway", 7, flaky, ClosedLoopConfig(duration_s=4.0))
    assert r.replans == 9 and r.planner_failures == 6 and r.failure_reason == "non_finite_pose"
    assert np.isfinite(r.log.ego).all()
    only_nan = run_closed_loop("highway", 7, lambda s: np.full((8, 3), np.nan), ClosedLoopConfig(duration_s=4.0))
    assert only_nan.planner_failures == only_nan.replans and only_nan.log.ego[-1, 3] < only_nan.log.ego[20, 3]  # braking
