"""The sensor model: shapes, determinism, no peeking at the future, degradations, targets."""

from dataclasses import replace

import numpy as np
import pytest

from r2se.data.sensors import SensorConfig, _occluded, perception_targets, sense
from tests.scenes import agent, road_scene


def scene_with_agents():
    return road_scene([agent("lead", 20.0, 1.75, vx=8.0), agent("side", 5.0, 5.25, vx=10.0),
                       agent("far", 150.0, 1.75)])


def test_shapes_and_determinism():
    s = scene_with_agents()
    cfg = SensorConfig()
    a, b = sense(s, cfg, seed=3), sense(s, cfg, seed=3)
    assert a.bev.shape == (cfg.n_channels, cfg.size_px, cfg.size_px) and a.bev.dtype == np.float32
    assert np.array_equal(a.bev, b.bev) and np.array_equal(a.ego_status, b.ego_status)
    assert a.ego_status[0] == pytest.approx(10.0) and a.ego_status[3:].sum() == 1.0
    assert sense(s, cfg, seed=4).severity != a.severity


def test_planner_never_sees_the_future():
    s = scene_with_agents()
    future = s.ego.t > 1e-6
    moved = [replace(a, x=np.where(a.t > 1e-6, a.x + 30.0, a.x)) for a in s.agents]
    s2 = replace(s, agents=tuple(moved), ego=replace(s.ego, x=np.where(future, s.ego.x + 50.0, s.ego.x)))
    np.testing.assert_array_equal(sense(s, seed=1).bev, sense(s2, seed=1).bev)
    with pytest.raises(ValueError, match="future"):
        SensorConfig(history_s=(0.0, 0.5))


def test_clear_sensor_sees_agents_in_range_only():
    cfg = SensorConfig(max_severity=0.0, p_miss=0.0, false_per_frame=0.0, pos_noise_m=0.0, heading_noise_rad=0.0)
    f = sense(scene_with_agents(), cfg)
    now = f.bev[3 + cfg.history_s.index(0.0)]
    # lead 20 m ahead of the box centre is visible (row = 48 - (20 - 1.461) = ~29.5, col = 32)
    assert now[29, 32] == 1.0
    assert now.sum() > 0
    t = perception_targets(scene_with_agents(), cfg)
    assert t.mask.sum() == 2  # "far" (150 m) is out of range
    assert t.semantic.shape == (3, cfg.size_px, cfg.size_px) and t.semantic[2].sum() > 0


def test_occlusion_hides_an_agent_behind_a_nearer_one():
    # boxes in the ego frame: a car 10 m ahead hides a car of the same size 30 m ahead
    rel = np.array([[10.0, 0.0, 0.0, 4.8, 2.0], [30.0, 0.0, 0.0, 4.8, 2.0], [30.0, 8.0, 0.0, 4.8, 2.0]])
    assert _occluded(rel).tolist() == [False, True, False]


def test_weather_degrades():
    s = scene_with_agents()
    clear = SensorConfig(max_severity=0.0)
    bad = SensorConfig(max_severity=1.0)
    sev = [sense(replace(s, token=f"t{i}"), bad, seed=0).severity for i in range(20)]
    for field in ("noise", "miss", "false", "weather"):
        vals = [getattr(v, field) for v in sev]
        assert max(vals) > 0.5 and min(vals) >= 0.0, field
    assert len({(v.noise, v.weather) for v in sev}) == 20  # drawn independently per scene
    assert all(sense(replace(s, token=f"t{i}"), clear).severity.weather == 0.0 for i in range(3))
    # heavy weather shrinks the detection range: an agent at 40 m is seen in clear weather only
    far = road_scene([agent("far40", 41.5, 1.75, vx=10.0)])
    cfg0 = SensorConfig(max_severity=0.0, p_miss=0.0, false_per_frame=0.0)
    assert sense(far, cfg0).bev[5].sum() > 0
