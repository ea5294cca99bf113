"""r2se pretrain / check / evaluate --checkpoint on the smoke preset, and their bad-input errors."""

import json

from r2se.cli import main

SMALL = ["--set", "epochs=1", "--set", "vocab_size=32", "--set", "batch_size=32", "--set", "warmup_steps=2",
         "--set", "model.d_model=32", "--set", "model.d_ffn=64", "--set", "model.n_decoder_layers=1"]


def test_pretrain_check_evaluate(smoke_data, tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["pretrain", "--data", str(smoke_data), "--out", str(out), "--no-progress", *SMALL]) == 0
    ckpt = out / "model.safetensors"
    assert ckpt.exists() and (out / "tensorboard").is_dir()
    capsys.readouterr()
    assert main(["check", "--data", str(smoke_data), "constant_velocity", "expert", str(ckpt)]) == 0
    assert capsys.readouterr().out.count(": OK") == 3
    ev = tmp_path / "ev"
    assert main(["evaluate", "--data", str(smoke_data), "--out", str(ev), "--planners", "constant_velocity",
                 "--checkpoint", f"mine={ckpt}"]) == 0
    summary = json.loads((ev / "summary.json").read_text())
    assert set(summary) == {"constant_velocity", "mine"} and 0 <= summary["mine"]["all"]["PDMS"] <= 1
    header = (ev / "per_scene.csv").read_text().splitlines()[0]
    assert header.split(",")[:4] == ["token", "family", "hard", "planner"]


def test_bad_inputs_are_named(smoke_data, tmp_path, capsys):
    assert main(["pretrain", "--data", str(smoke_data), "--set", "sigma=-1", "--out", str(tmp_path)]) == 2
    assert "sigma" in capsys.readouterr().err
    assert main(["pretrain", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path)]) == 2
    assert "no benchmark here" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"junk")
    assert main(["evaluate", "--data", str(smoke_data), "--planners", "--checkpoint", f"x={bad}",
                 "--out", str(tmp_path / "e")]) == 2
    assert "bad.safetensors" in capsys.readouterr().err


def test_a_planner_class_by_name_in_check_and_evaluate(smoke_data, tmp_path, capsys):
    """module:Class (or path/file.py:Class) names a user's planner in check and evaluate."""
    from pathlib import Path

    spec = f"{Path(__file__).resolve().parents[2] / 'examples' / 'my_planner.py'}:PooledBevPlanner"
    assert main(["check", "--data", str(smoke_data), spec]) == 0
    assert ": OK" in capsys.readouterr().out
    ev = tmp_path / "ev"
    assert main(["evaluate", "--data", str(smoke_data), "--out", str(ev), "--planners", "constant_velocity", spec,
                 "--workers", "1"]) == 0
    summary = json.loads((ev / "summary.json").read_text())
    assert set(summary) == {"constant_velocity", spec}
    assert main(["evaluate", "--data", str(smoke_data), "--planners", "nosuch_mod_xyz:P"]) == 2
    assert "cannot import nosuch_mod_xyz" in capsys.readouterr().err
