"""benchmarks/same_scenes.py: the check that a study's benchmark keeps val and test scene for scene."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import same_scenes  # noqa: E402


def test_a_benchmark_is_the_same_as_itself_and_not_as_another(smoke_data, capsys):
    assert same_scenes.main([str(smoke_data), str(smoke_data)]) == 0
    r = same_scenes.compare(str(smoke_data), str(smoke_data), "val")
    assert r["first"] == r["second"] == r["identical"] > 0 and r["added"] == 0
    held = smoke_data.with_name("smoke-heldout")  # other val episodes, no test
    assert same_scenes.main([str(smoke_data), str(held)]) == 1
    r = same_scenes.compare(str(smoke_data), str(held), "val")
    assert r["identical"] == 0 and r["missing_or_changed"] == r["first"] and r["added"] == r["second"] > 0
    assert same_scenes.main([str(smoke_data), str(held), "--same", "train"]) == 1  # held-out has no train either
    assert "| val |" in capsys.readouterr().out
