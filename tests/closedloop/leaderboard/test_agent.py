"""The leaderboard agent: its config is checked with errors that name the field; it imports
without the leaderboard installed; the route comes from the leaderboard's global plan."""

import numpy as np
import pytest

from r2se.closedloop.leaderboard.agent import R2SEAgent, get_entry_point, load_agent_config
from r2se.config import AgentConfig, ConfigError


@pytest.mark.parametrize("text, words", [
    ("run: runs/x\ncheckpoint: m.safetensors\n", ["either 'run'", "not both"]),
    ("planner: r2se\n", ["either 'run'"]),
    ("run: runs/x\nplanner: best\n", ["'planner'", "'best'", "generalist"]),
    ("run: runs/x\nspeed: 3\n", ["unknown field 'speed'", "checkpoint"]),
    ("checkpoint: m.safetensors\nsensor_seed: one\n", ["'sensor_seed'", "integer"]),
    ("- a\n- b\n", ["expected a mapping"]),
])
def test_agent_config_errors_name_the_field(tmp_path, text, words):
    p = tmp_path / "agent.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_agent_config(p)
    assert str(p) in str(e.value) and all(w in str(e.value) for w in words), str(e.value)


def test_agent_config_defaults(tmp_path):
    p = tmp_path / "agent.yaml"
    p.write_text("run: runs/default-s0\n")
    assert load_agent_config(p) == AgentConfig(run="runs/default-s0", planner="r2se", checkpoint=None, sensor_seed=0)
    with pytest.raises(ConfigError, match="not found"):
        load_agent_config(tmp_path / "missing.yaml")


def test_agent_takes_the_route_from_the_global_plan():
    import carla

    assert get_entry_point() == "R2SEAgent"
    agent = R2SEAgent.__new__(R2SEAgent)  # the leaderboard constructs it with host and port, then calls setup
    plan = [(carla.Transform(carla.Location(float(x), 2.0, 0.0)), None) for x in range(0, 50, 10)]
    agent.set_global_plan([], plan)
    assert np.allclose(agent._route_carla, [[x, 2.0] for x in range(0, 50, 10)])
    assert agent.sensors()[0]["type"] == "sensor.speedometer"
