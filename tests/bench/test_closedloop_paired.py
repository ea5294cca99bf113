"""benchmarks/closedloop_paired.py: per-route pairs, and a val folder never paired with a test folder."""

import csv
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import closedloop_paired  # noqa: E402


def _folder(path: Path, episode: int, ds: dict[str, float]) -> str:
    """A per_route.csv of one route (merging_000 on ``episode``) driven by each planner of ``ds``."""
    path.mkdir()
    with (path / "per_route.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, ["route", "seed", "planner", "DS", "RC", "IS", "success"])
        w.writeheader()
        for name, v in ds.items():
            w.writerow({"route": "merging_000", "seed": episode, "planner": name, "DS": v, "RC": 1.0, "IS": v,
                        "success": "False"})
    return str(path)


def test_pairs_per_route_and_refuses_routes_of_another_split(tmp_path, monkeypatch, capsys):
    test = _folder(tmp_path / "test", 2000500, {"a": 0.5, "b": 0.3})
    val = _folder(tmp_path / "val", 1000500, {"a": 0.9})  # the same route name on a val episode
    monkeypatch.setattr(sys, "argv", ["closedloop_paired.py", "--pair", "a", "b", test])
    closedloop_paired.main()
    assert "| a - b | +20.0 [+20.0, +20.0] |" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["closedloop_paired.py", "--pair", "a@v", "a", f"{test}:{val}@v"])
    with pytest.raises(SystemExit, match="share none"):
        closedloop_paired.main()
