"""Evaluation over a split: per-scene rows, summaries, the table, the CLI."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from r2se.eval.baselines import BASELINES, constant_velocity, pdm_closed
from r2se.eval.benchmark import format_table, score_planners, summarize
from tests.scenes import road_scene


def test_baselines_on_a_free_road():
    scene = road_scene(v0=10.0)
    np.testing.assert_allclose(constant_velocity(scene)[:, 0], 10.0 * np.arange(1, 9) * 0.5)
    np.testing.assert_allclose(pdm_closed(scene)[:, 0], 10.0 * np.arange(1, 9) * 0.5, atol=1e-9)
    rows = score_planners([scene], BASELINES)
    assert [r["planner"] for r in rows] == list(BASELINES)
    assert all(r["PDMS"] == pytest.approx(1.0) for r in rows)


def test_summary_means_per_subset_by_hand():
    rows = [{"planner": "p", "family": "a", "hard": True, **dict.fromkeys(("NC", "DAC", "DDC", "TTC", "EP", "C"), 1.0),
             "PDMS": 1.0},
            {"planner": "p", "family": "b", "hard": False, **dict.fromkeys(("NC", "DAC", "DDC", "TTC", "EP", "C"), 0.0),
             "PDMS": 0.0}]
    s = summarize(rows)
    assert s["p"]["all"]["PDMS"] == 0.5 and s["p"]["all"]["scenes"] == 2
    assert s["p"]["hard"]["PDMS"] == 1.0 and s["p"]["family:b"]["PDMS"] == 0.0
    assert "50.0" in format_table(s)


def test_cli_evaluate_on_smoke(tmp_path_factory):
    from r2se.bench.build import build, iter_scenes

    data = tmp_path_factory.mktemp("evalbench") / "smoke"
    build("smoke", data, seed=1, workers=2, progress=False)
    out = tmp_path_factory.mktemp("evalout")
    r = subprocess.run([sys.executable, "-m", "r2se.cli", "evaluate", "--split", "test", "--data", str(data),
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "[hard]" in r.stdout and "pdm_closed" in r.stdout
    rows = list(csv.DictReader(open(out / "per_scene.csv")))
    scenes = {s.token: s for s in iter_scenes(data, "test")}
    assert len(rows) == 3 * len(scenes)
    for row in rows:
        if row["planner"] == "expert":  # the expert's score equals the one stored at build time
            assert float(row["PDMS"]) == pytest.approx(scenes[row["token"]].meta["expert_scores"]["PDMS"], abs=1e-5)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == set(BASELINES) and summary["expert"]["all"]["scenes"] == len(scenes)
    bad = subprocess.run([sys.executable, "-m", "r2se.cli", "evaluate", "--data", str(data), "--planners", "nope"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "nope" in bad.stderr


def test_a_failing_planner_scores_zero_with_its_reason_and_the_rest_goes_on():
    scene = road_scene(v0=10.0)

    def short(scene):
        return constant_velocity(scene)[:5]  # 5 poses instead of 8

    def raises(scene):
        raise RuntimeError("model exploded")

    def nan(scene):
        return np.full((8, 3), np.nan)

    rows = score_planners([scene, road_scene(v0=5.0)],
                          {"cv": constant_velocity, "short": short, "raises": raises, "nan": nan})
    by = {(r["planner"], i // 4): r for i, r in enumerate(rows)}
    assert by[("cv", 0)]["PDMS"] == pytest.approx(1.0) and by[("cv", 1)]["PDMS"] == pytest.approx(1.0)
    assert by[("short", 0)]["PDMS"] == 0.0 and by[("short", 0)]["reason"] == "bad_plan_shape [5, 3] (expected [8, 3])"
    assert by[("raises", 1)]["PDMS"] == 0.0 and by[("raises", 1)]["reason"] == \
        "planner_error: RuntimeError: model exploded"
    assert by[("nan", 0)]["reason"] == "non_finite_pose"
