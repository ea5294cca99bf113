"""The r2se command line: score table, --json contract, exit codes, scene tools."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scene_junction.json"
POSES = ROOT / "examples" / "candidates_junction.json"


def r2se(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "r2se.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def test_help_and_version():
    out = r2se("--help")
    assert out.returncode == 0 and "score" in out.stdout
    assert r2se("score", "--help").returncode == 0
    assert r2se("--version").stdout.startswith("r2se ")


def test_score_json_is_exactly_a_list_of_objects():
    out = r2se("score", SCENE, POSES, "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    n = len(json.loads(POSES.read_text())["poses"])
    assert len(rows) == n
    assert all(set(r) == {"NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS"} for r in rows)


def test_score_table_and_npy(tmp_path):
    poses = np.array(json.loads(POSES.read_text())["poses"])
    np.save(tmp_path / "p.npy", poses)
    out = r2se("score", SCENE, tmp_path / "p.npy")
    assert out.returncode == 0, out.stderr
    assert "PDMS" in out.stdout and "mean" in out.stdout


def test_bad_input_exit_code_and_empty_stdout(tmp_path):
    np.save(tmp_path / "bad.npy", np.zeros((3, 7, 3)))
    for args in [(SCENE, tmp_path / "bad.npy", "--json"), (tmp_path / "missing.json", POSES, "--json"),
                 (SCENE, tmp_path / "none.npy", "--json")]:
        out = r2se("score", *args)
        assert out.returncode == 2, args
        assert out.stdout == ""
        assert "error" in out.stderr
    bad_scene = json.loads(SCENE.read_text())
    del bad_scene["ego"]["vx"]
    (tmp_path / "s.json").write_text(json.dumps(bad_scene))
    out = r2se("score", tmp_path / "s.json", POSES, "--json")
    assert out.returncode == 2 and out.stdout == "" and "ego.vx" in out.stderr and "s.json" in out.stderr


def test_nan_candidate_scores_zero_with_warning(tmp_path):
    poses = np.array(json.loads(POSES.read_text())["poses"])
    poses[0, 2, 1] = np.nan
    np.save(tmp_path / "p.npy", poses)
    out = r2se("score", SCENE, tmp_path / "p.npy", "--json")
    assert out.returncode == 0
    assert json.loads(out.stdout)[0]["PDMS"] == 0.0
    assert "non_finite_pose" in out.stderr


def test_scene_validate_and_convert(tmp_path):
    d = tmp_path / "scenes"
    d.mkdir()
    (d / "a.json").write_text(SCENE.read_text())
    assert r2se("scene", "validate", d / "a.json").returncode == 0
    assert r2se("scene", "convert", d, tmp_path / "x.r2sb").returncode == 0
    assert r2se("scene", "validate", tmp_path / "x.r2sb").returncode == 0
    assert r2se("scene", "convert", tmp_path / "x.r2sb", tmp_path / "back").returncode == 0
    assert (tmp_path / "back").glob("*.json")


def test_sigterm_stops_cleanly_and_the_rerun_resumes(tmp_path):
    """SIGTERM mid-build: exit 143 with one line, no temporary file left, and the rerun completes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "smoke"
    cmd = [sys.executable, "-m", "r2se.cli", "data", "build", "--preset", "smoke", "--out", str(out), "--no-progress"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.rglob("*.r2sb")):
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    built = list(out.rglob("*.r2sb"))
    assert built and not (out / "manifest.json").exists()
    assert not [f for f in out.rglob("*") if f.name.endswith(".tmp")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (out / "manifest.json").exists()
    assert f"built now {sum(json.loads((out / 'manifest.json').read_text())['scenes'].values())}" not in done.stdout


def test_disk_full_and_read_only_are_one_line_and_leave_no_temporary_file(tmp_path, monkeypatch, capsys):
    import errno
    import os
    import shutil

    from r2se.cli import main

    src = tmp_path / "json"
    src.mkdir()
    shutil.copy(SCENE, src / "a.json")
    for code, rc, needle in ((errno.ENOSPC, 1, "free disk space"), (errno.EROFS, 2, "read-only")):
        out = tmp_path / f"out{code}"
        out.mkdir()

        def full(fd, code=code):
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(os, "fsync", full)
        assert main(["scene", "convert", str(src), str(out / "s.r2sb")]) == rc
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert err.startswith("r2se: error:") and needle in err and err.count("\n") == 1
        assert list(out.iterdir()) == []  # no partial file, no temporary file


def test_git_commit_is_asked_once_per_process():
    from r2se.planner.checkpoint import git_commit

    git_commit.cache_clear()
    first = git_commit()
    for _ in range(5):
        assert git_commit() == first
    assert git_commit.cache_info().misses == 1  # one `git status` per process, not one per checkpoint


def test_data_list_prints_the_tokens_show_and_export_take(smoke_data, capsys, tmp_path):
    from r2se.cli import main

    assert main(["data", "list", "--data", str(smoke_data), "--split", "test", "--hard", "--limit", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "token\tsplit\tfamily\thard" and len(lines) == 3
    token = lines[1].split("\t")[0]
    assert lines[1].endswith("\t1")
    assert main(["data", "export", token, "-o", str(tmp_path / "s.json"), "--data", str(smoke_data)]) == 0
