"""Closed loop: driving into a stopped car is a collision; a plan that leaves the road is caught."""

import numpy as np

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
    act = pure_pursuit(plan, np.zeros(2), 0.0, 8.0, 0.0, CFG, wheelbase_m=2.5)
    assert abs(act["steering"]) < 1e-9 and abs(act["acceleration"] - 1.5 * (10.0 - 8.0)) < 1e-9
    left = plan.copy()
    left[:, 1] = 2.0  # the path is 2 m to the left: steer left
    assert pure_pursuit(left, np.zeros(2), 0.0, 8.0, 0.0, CFG, wheelbase_m=2.5)["steering"] > 0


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


def test_cli_closedloop_writes_routes_and_summary(tmp_path):
    import json

    from r2se.cli import main
    from r2se.closedloop.routes import ABILITIES

    out = tmp_path / "cl"
    assert main(["closedloop", "--routes-per-ability", "1", "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"constant_velocity", "expert"}
    for d in s.values():
        assert set(d) >= {"DS", "SR", "RC", "IS", "ability_success"} and set(d["ability_success"]) == set(ABILITIES)
        assert 0 <= d["DS"] <= d["RC"] <= 1
    assert s["expert"]["RC"] > s["constant_velocity"]["RC"]
    assert (out / "per_route.csv").read_text().count("\n") == 1 + 2 * len(ABILITIES)
    assert main(["closedloop", "--planners", "nonsense", "--out", str(out)]) == 2


def test_route_metrics_hand_values():
    from r2se.bench.episode import EpisodeLog
    from r2se.closedloop.routes import route_metrics

    t = np.arange(11) * 0.1
    def log(xs):
        ego = np.zeros((11, 6))
        ego[:, 0] = xs
        ego[:, 3] = 10.0
        return EpisodeLog("highway", 0, t, ego, [None] * 11, np.zeros(11, bool), {}, None)
    expert = log(np.linspace(0, 10, 11))
    half = log(np.minimum(np.linspace(0, 10, 11), 5.0))
    m = route_metrics(half, expert, 0, np.ones(11, bool), collided_with=1)
    assert abs(m["RC"] - 0.5) < 1e-9 and abs(m["IS"] - 0.6) < 1e-12 and abs(m["DS"] - 0.3) < 1e-9
    assert not m["success"]
    assert route_metrics(expert, expert, 0, np.ones(11, bool), 0)["success"]
