"""NAVSIM submission pickle and per-token CSV: written as navsim defines them, read without running code."""

import csv
import io
import json
import pickle

import numpy as np
import pytest

from r2se.cli import main
from r2se.navsim.pickles import ForeignPickleError, Trajectory, dumps, load
from r2se.navsim.submission import (PDM_RESULTS, SubmissionError, pdm_rows, read_submission, write_pdm_csv,
                                    write_submission)

TEAM = {"team_name": "r2se", "authors": "A. Person", "email": "a@b.c", "institution": "Lab", "country / region": "X"}


def test_pickle_names_navsims_classes_and_reads_back(tmp_path):
    plans = {"tok_a": np.arange(24.0).reshape(8, 3), "tok_b": np.zeros((8, 3))}
    write_submission(tmp_path / "s.pkl", plans, TEAM)
    raw = (tmp_path / "s.pkl").read_bytes()
    # the classes navsim's unpickler will look up, by module path and name
    assert b"navsim.common.dataclasses" in raw and b"Trajectory" in raw
    assert b"nuplan.planning.simulation.trajectory.trajectory_sampling" in raw and b"TrajectorySampling" in raw
    assert b"r2se" not in raw.replace(b"'r2se'", b"").replace(b"\x04r2se", b"")  # no r2se class inside
    team, back = read_submission(tmp_path / "s.pkl")
    assert team == TEAM and set(back) == set(plans)
    np.testing.assert_array_equal(back["tok_a"], plans["tok_a"].astype(np.float32))
    import sys
    assert "navsim" not in sys.modules  # the writer's module shims are gone


def test_restricted_reader_refuses_other_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo pwned",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"predictions": [{"t": Evil()}]}))
    with pytest.raises(ForeignPickleError, match="refused class posix.system"):
        load(tmp_path / "evil.pkl")
    (tmp_path / "trunc.pkl").write_bytes(dumps({"predictions": [{"t": Trajectory(np.zeros((8, 3)))}]})[:30])
    with pytest.raises(ForeignPickleError, match="not a readable pickle"):
        load(tmp_path / "trunc.pkl")


@pytest.mark.parametrize("bad,needle", [
    ({"predictions": "x"}, "predictions"),
    ({"nope": 1}, "predictions"),
    ({"predictions": [{"t": Trajectory(np.zeros((6, 3)))}]}, "poses [6, 3]"),
])
def test_bad_submissions_are_named(tmp_path, bad, needle):
    (tmp_path / "b.pkl").write_bytes(dumps(bad))
    with pytest.raises(SubmissionError, match=needle.replace("[", r"\[")):
        read_submission(tmp_path / "b.pkl")


def test_team_fields_and_plans_are_checked(tmp_path):
    with pytest.raises(SubmissionError, match="team fields"):
        write_submission(tmp_path / "s.pkl", {"t": np.zeros((8, 3))}, {**TEAM, "email": ""})
    with pytest.raises(SubmissionError, match="non-finite"):
        write_submission(tmp_path / "s.pkl", {"t": np.full((8, 3), np.nan)}, TEAM)
    assert not (tmp_path / "s.pkl").exists()


def test_pdm_csv_as_navsim_writes_it_by_hand(tmp_path):
    rows = [{"token": "a", "planner": "p", "reason": "", "NC": 1.0, "DAC": 1.0, "EP": 0.5, "TTC": 1.0, "C": 1.0,
             "DDC": 1.0, "PDMS": 0.8},
            {"token": "b", "planner": "p", "reason": "", "NC": 0.0, "DAC": 1.0, "EP": 0.0, "TTC": 0.0, "C": 1.0,
             "DDC": 1.0, "PDMS": 0.0},
            {"token": "c", "planner": "p", "reason": "planner_error: boom", **dict.fromkeys(
                ("NC", "DAC", "EP", "TTC", "C", "DDC", "PDMS"), 0.0)}]
    avg = write_pdm_csv(tmp_path / "x.csv", pdm_rows(rows, "p"))
    assert avg["score"] == pytest.approx(0.4) and avg["ego_progress"] == pytest.approx(0.25) and avg["valid"] is False
    lines = list(csv.reader(io.StringIO((tmp_path / "x.csv").read_text())))
    assert lines[0] == ["", "token", "valid", *(n for n, _ in PDM_RESULTS)]
    assert lines[3][:3] == ["2", "c", "False"] and lines[3][3:] == [""] * 7  # failed: no values, as navsim
    assert lines[4][1] == "average" and float(lines[4][-1]) == pytest.approx(0.4)


def test_cli_submission_round_trip_scores_like_evaluate(smoke_data, tmp_path, capsys):
    """A submission written from a baseline and scored back gives evaluate's numbers for that baseline."""
    sub = tmp_path / "cv.pkl"
    team = ["--team-name", "r2se", "--authors", "A", "--email", "a@b.c", "--institution", "L", "--country", "X"]
    assert main(["navsim", "submission", "--data", str(smoke_data), "--planner", "constant_velocity", "--out",
                 str(sub), *team]) == 0
    assert main(["navsim", "score", str(sub), "--data", str(smoke_data), "--out", str(tmp_path / "cv.csv")]) == 0
    assert main(["evaluate", "--data", str(smoke_data), "--planners", "constant_velocity", "--out",
                 str(tmp_path / "ev")]) == 0
    ours = json.loads((tmp_path / "ev" / "summary.json").read_text())["constant_velocity"]["all"]["PDMS"]
    lines = list(csv.reader(io.StringIO((tmp_path / "cv.csv").read_text())))
    assert lines[-1][1] == "average" and float(lines[-1][-1]) == pytest.approx(ours, abs=1e-6)
    capsys.readouterr()
    assert main(["navsim", "score", str(tmp_path / "cv.csv"), "--data", str(smoke_data)]) == 2
    assert "not a readable pickle" in capsys.readouterr().err
