"""Pretraining: resume equals an uninterrupted run, same seed same weights, checkpoints carry provenance."""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from r2se import pipeline
from r2se.config import ModelConfig, PretrainConfig
from r2se.planner.base import check_planner
from r2se.planner.imitation import load_planner, observation, plan_all, pretrain

CFG = PretrainConfig(model=ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=2, n_detection_queries=8),
                     vocab_size=32, epochs=2, batch_size=32, warmup_steps=2, threads=1)


def _weights(planner):
    return {k: v.clone() for k, v in planner.state_dict().items()}


def test_resume_equals_uninterrupted(smoke_train, tmp_path, caplog):
    voc, fs, scores = smoke_train
    full = pretrain(CFG, fs, voc.poses, tmp_path / "full", scores=scores, progress=False, tensorboard=False)
    part = pretrain(CFG, fs, voc.poses, tmp_path / "cut", scores=scores, progress=False, stop_after_epochs=1,
                    tensorboard=False)
    assert not (tmp_path / "cut" / "model.safetensors").exists()  # interrupted: only last.safetensors
    w_part = _weights(part)
    with caplog.at_level("INFO", logger="r2se"):
        resumed = pretrain(CFG, fs, voc.poses, tmp_path / "cut", scores=scores, progress=False, tensorboard=False)
    # it resumed at epoch 1 (a restart from scratch would give the same weights and prove nothing)
    assert "at epoch 1/2" in caplog.text and "starting from scratch" not in caplog.text
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from the uninterrupted run"
    assert any(not torch.equal(a[k], w_part[k]) for k in a)  # the second epoch did train


def test_same_seed_same_weights_other_seed_differs(smoke_train, tmp_path):
    voc, fs, _ = smoke_train
    cfg = PretrainConfig(**{**CFG.__dict__, "epochs": 1})
    a = _weights(pretrain(cfg, fs, voc.poses, tmp_path / "a", kind="ego_mlp", progress=False, tensorboard=False))
    b = _weights(pretrain(cfg, fs, voc.poses, tmp_path / "b", kind="ego_mlp", progress=False, tensorboard=False))
    c = _weights(pretrain(PretrainConfig(**{**cfg.__dict__, "seed": 1}), fs, voc.poses, tmp_path / "c",
                          kind="ego_mlp", progress=False, tensorboard=False))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_checkpoint_provenance_and_reload(smoke_train, tmp_path):
    voc, fs, scores = smoke_train
    cfg = PretrainConfig(**{**CFG.__dict__, "epochs": 1})
    planner = pretrain(cfg, fs, voc.poses, tmp_path, scores=scores, progress=False, tensorboard=True)
    path = tmp_path / "model.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["r2se"])
    assert meta["format"] == "r2se.checkpoint/1" and meta["kind"] == "generalist"
    assert meta["data_fingerprint"] == fs.fingerprint and meta["git_commit"]
    assert meta["config"]["model"]["d_model"] == 32 and meta["history"][0]["epoch"] == 1
    assert meta["platform"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert meta["platform"]["threads"] == cfg.threads and meta["platform"]["torch"] == torch.__version__
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    loaded, _ = load_planner(path)
    idx = np.arange(8)
    with torch.no_grad():
        assert torch.equal(planner.eval()(observation(fs, idx)).log_probs, loaded(observation(fs, idx)).log_probs)
    assert check_planner(loaded, observation(fs, idx)).ok
    plans = plan_all(loaded, fs)
    assert plans.shape == (len(fs), 8, 3) and np.isfinite(plans).all()


def test_bad_checkpoint_is_named(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="x.safetensors"):
        load_planner(bad)


def test_same_kernels_hand_values():
    from r2se.planner.checkpoint import compute_platform, same_kernels

    here = compute_platform()
    assert same_kernels(here, dict(here)) and same_kernels(here, {**here, "cpu": "another model name"})
    assert not same_kernels(here, {**here, "cpu_capability": "DEFAULT" if here["cpu_capability"] != "DEFAULT" else "AVX2"})
    assert not same_kernels(here, {**here, "threads": here["threads"] + 1})
    assert not same_kernels(here, None) and not same_kernels(None, None)  # unrecorded: not the same


def test_resuming_on_another_platform_warns(smoke_train, tmp_path, caplog):
    from safetensors.torch import load_file, save_file

    voc, fs, _ = smoke_train
    pretrain(CFG, fs, voc.poses, tmp_path, kind="ego_mlp", progress=False, stop_after_epochs=1, tensorboard=False)
    last = tmp_path / "last.safetensors"
    with safe_open(str(last), framework="pt") as f:
        meta = json.loads(f.metadata()["r2se"])
    meta["platform"]["cpu_capability"] = "NOT_THIS_CPU"  # as if epoch 1 had run on another CPU
    save_file(load_file(str(last)), str(last), metadata={"r2se": json.dumps(meta)})
    with caplog.at_level("INFO", logger="r2se"):
        pretrain(CFG, fs, voc.poses, tmp_path, kind="ego_mlp", progress=False, tensorboard=False)
    assert "resuming ego_mlp" in caplog.text and "another compute platform" in caplog.text
    assert (tmp_path / "model.safetensors").exists()  # it still resumes and finishes


def test_checkpoint_checksum_and_refusals(smoke_train, smoke_data, tmp_path, capsys):
    """A bit flipped in a tensor is caught by the checksum; NaN weights are refused by evaluate (and
    reported by the checker); a checkpoint missing its config or a tensor is a clean error."""
    from safetensors.torch import load_file, save_file

    from r2se.cli import main
    from r2se.planner.checkpoint import CheckpointError, read_checkpoint

    voc, fs, scores = smoke_train
    cfg = CFG.__class__(**{**CFG.__dict__, "epochs": 1})
    pretrain(cfg, fs, voc.poses, tmp_path / "p", scores=scores, progress=False, tensorboard=False)
    good = tmp_path / "p" / "model.safetensors"
    data = bytearray(good.read_bytes())
    data[-3] ^= 0x10  # a bit of the last tensor
    flipped = tmp_path / "flipped.safetensors"
    flipped.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        read_checkpoint(flipped)
    with safe_open(str(good), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(good))
    tensors["model.imi_head.0.weight"][0, 0] = float("nan")
    from r2se.planner.checkpoint import tensors_sha256

    nan = tmp_path / "nan.safetensors"
    save_file(tensors, str(nan), metadata={**meta, "sha256": tensors_sha256(tensors)})
    with pytest.raises(CheckpointError, match="non-finite weights"):
        load_planner(nan)
    assert load_planner(nan, allow_nonfinite=True)[0] is not None
    no_cfg = tmp_path / "nocfg.safetensors"
    m = json.loads(meta["r2se"])
    m.pop("config")
    save_file(load_file(str(good)), str(no_cfg), metadata={"r2se": json.dumps(m)})
    with pytest.raises(CheckpointError, match="no 'config'"):
        load_planner(no_cfg)
    fewer = {k: v for k, v in load_file(str(good)).items() if "imi_head" not in k}
    missing = tmp_path / "missing.safetensors"
    save_file(fewer, str(missing), metadata={**meta, "sha256": tensors_sha256(fewer)})
    with pytest.raises(CheckpointError, match="does not match the planner"):
        load_planner(missing)
    # the CLI: one clean line, exit 2
    for bad in (flipped, nan, no_cfg, missing):
        assert main(["evaluate", "--data", str(smoke_data), "--checkpoint", str(bad), "--out", str(tmp_path / "ev")]) == 2
        lines = capsys.readouterr().err.splitlines()  # a log warning (e.g. "no checksum") may come first
        assert lines[-1].startswith("r2se: error:") and sum(ln.startswith("r2se: error:") for ln in lines) == 1
        assert not any("Traceback" in ln for ln in lines)
