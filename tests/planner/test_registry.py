"""Which planner a config names: built-ins, module:Class and path/to/file.py:Class."""

import sys
from pathlib import Path

import pytest
import torch

from r2se.config import ConfigError
from r2se.planner.base import check_planner
from r2se.planner.registry import build_planner, check_spec, planner_class

ROOT = Path(__file__).resolve().parents[2]
VOC = torch.zeros(16, 8, 3)


def test_specs_are_checked_before_import():
    assert check_spec("generalist") == "generalist" and check_spec("a.b:C") == "a.b:C"
    for bad in ("", "nocolon", "mod:", ":Cls", "mod:not an identifier"):
        with pytest.raises(ConfigError, match="module:Class"):
            check_spec(bad)


def test_module_and_file_specs_build_the_same_planner(monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(ROOT))])
    by_module = build_planner("examples.my_planner:PooledBevPlanner", VOC, seed=3)
    by_file = build_planner(f"{ROOT / 'examples' / 'my_planner.py'}:PooledBevPlanner", VOC, seed=3)
    assert type(by_module).__name__ == type(by_file).__name__ == "PooledBevPlanner"
    for (n, a), (_, b) in zip(by_module.state_dict().items(), by_file.state_dict().items()):
        torch.testing.assert_close(a, b, msg=n)  # same seed, same weights
    obs_bev = torch.rand(2, 6, 32, 32)
    from r2se.planner.base import Observation

    out = by_module(Observation(obs_bev, torch.rand(2, 6)))
    assert out.log_probs.shape == (2, 16)


def test_a_planner_without_a_vocabulary_buffer_is_refused(tmp_path):
    f = tmp_path / "p.py"
    f.write_text("from r2se.planner.base import Planner\nclass P(Planner):\n    def __init__(self, voc):\n"
                 "        super().__init__()\n")
    with pytest.raises(ConfigError, match="must keep the vocabulary as a buffer"):
        build_planner(f"{f}:P", VOC)
    g = tmp_path / "boom.py"
    g.write_text("raise RuntimeError('boom at import')\n")
    for _ in range(2):  # a failed import is not cached: the second try fails the same way
        with pytest.raises(ConfigError, match="cannot import .*RuntimeError: boom at import"):
            planner_class(f"{g}:P")


def test_the_example_planner_passes_the_contract_checker(smoke_data):
    from r2se import pipeline
    from r2se.planner.imitation import observation

    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "val", 0, progress=False)
    planner = build_planner(f"{ROOT / 'examples' / 'my_planner.py'}:PooledBevPlanner", voc.poses)
    import numpy as np

    check_planner(planner, observation(fs, np.arange(4)), raise_on_failure=True)
