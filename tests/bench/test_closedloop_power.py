"""benchmarks/closedloop_power.py: variance components from per_route.csv folders, and its refusals."""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import closedloop_power  # noqa: E402


def _seed(path: Path, a: list[float], b: list[float]) -> str:
    """A per_route.csv where planner a and b drove routes merging_000.. with these DS values."""
    path.mkdir()
    with (path / "per_route.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, ["route", "seed", "planner", "DS", "RC", "IS", "success"])
        w.writeheader()
        for name, ds in (("a", a), ("b", b)):
            for i, v in enumerate(ds):
                w.writerow({"route": f"merging_{i:03d}", "seed": 2000500 + i, "planner": name, "DS": v, "RC": 1.0,
                            "IS": 1.0, "success": "False"})
    return str(path)


def test_components_of_a_hand_table(tmp_path, monkeypatch, capsys):
    # differences x100: seed 0 [1, 2], seed 1 [3, 6] -> mean 3, var_seed 4, var_route 1.5, var_resid 1
    s0 = _seed(tmp_path / "s0", [0.01, 0.02], [0.0, 0.0])
    s1 = _seed(tmp_path / "s1", [0.53, 0.56], [0.5, 0.5])
    out = tmp_path / "power.json"
    monkeypatch.setattr(sys, "argv", ["closedloop_power.py", "--pair", "a", "b", "--json", str(out), s0, s1])
    closedloop_power.main()
    text = capsys.readouterr().out
    assert "| a - b | +3.00 | 2.00 | 1.22 | 1.00 | 2 x 2 |" in text
    r = json.loads(out.read_text())["a - b"]
    assert abs(r["se"] - np.sqrt(4 / 2 + 1.5 / 2 + 1 / 4)) < 1e-9
    assert r["detectable_80_grid"]["3x100"] < r["detectable_80"]  # more seeds and routes resolve less
    assert r["chance_to_resolve_effect_grid"]["3x100"] > r["chance_to_resolve_effect"]  # and resolve +3 more often
    assert "chance to resolve a true +3, a - b" in text


def test_refuses_one_seed(tmp_path, monkeypatch):
    s0 = _seed(tmp_path / "s0", [0.1, 0.2], [0.0, 0.0])
    monkeypatch.setattr(sys, "argv", ["closedloop_power.py", "--pair", "a", "b", s0])
    with pytest.raises(SystemExit, match="at least two seeds"):
        closedloop_power.main()
