"""Devices: names are checked when a config is built, CUDA that is not there is a clear error, ``auto``
falls back to the CPU with the CPU's exact numbers, and the device check script runs."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from r2se.config import ConfigError, PretrainConfig, RefineConfig
from r2se.planner.device import autocast, module_device, resolve_device

NO_CUDA = not torch.cuda.is_available()


def test_device_names_are_checked_on_construction():
    for good in ("cpu", "cuda", "cuda:1", "auto"):
        assert PretrainConfig(device=good).device == good and RefineConfig(device=good).device == good
    for bad in ("gpu", "cuda:x", "cpu:0", "", "CUDA"):
        with pytest.raises(ConfigError, match="cpu, cuda, cuda:N or auto"):
            PretrainConfig(device=bad)
    with pytest.raises(ConfigError, match="refine.device"):
        RefineConfig(device="tpu")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_cuda_without_a_gpu_names_the_fix_and_auto_is_the_cpu():
    assert resolve_device("auto") == torch.device("cpu") == resolve_device("cpu")
    with pytest.raises(ConfigError, match="sees no CUDA device; use --device cpu"):
        resolve_device("cuda")


def test_autocast_is_off_on_the_cpu_and_module_device():
    with autocast(torch.device("cpu"), amp=True):
        assert not torch.is_autocast_enabled()
        y = torch.nn.Linear(4, 4)(torch.ones(2, 4))
    assert y.dtype == torch.float32
    assert module_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    assert module_device(torch.nn.ReLU()) == torch.device("cpu")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_auto_on_a_cpu_machine_trains_the_same_weights(smoke_data, tmp_path):
    from r2se import pipeline
    from r2se.config import ModelConfig
    from r2se.planner.imitation import pretrain

    cfg = PretrainConfig(model=ModelConfig(d_model=16, d_ffn=32, n_decoder_layers=1, n_detection_queries=4),
                         vocab_size=16, epochs=1, batch_size=32, warmup_steps=2, threads=1)
    voc = pipeline.vocabulary(smoke_data, cfg.vocab_size, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    a = pretrain(cfg, fs, voc.poses, tmp_path / "cpu", progress=False, tensorboard=False)
    b = pretrain(PretrainConfig(**{**cfg.__dict__, "device": "auto"}), fs, voc.poses, tmp_path / "auto",
                 progress=False, tensorboard=False)
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_cli_device_errors_are_one_line(smoke_data, tmp_path, capsys):
    from r2se.cli import main

    assert main(["pretrain", "--data", str(smoke_data), "--out", str(tmp_path / "p"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("r2se: error:") and "no CUDA device" in err and err.count("\n") == 1
    assert main(["run", "--preset", "smoke", "--out", str(tmp_path / "r"), "--device", "gpu"]) == 2
    assert "cpu, cuda, cuda:N or auto" in capsys.readouterr().err


def test_device_check_script_runs_on_this_machine(smoke_data, tmp_path):
    """The script a GPU user runs: here it compares the CPU with ``auto`` (the CPU again, or the GPU)."""
    script = Path(__file__).parents[2] / "benchmarks" / "check_device.py"
    res = subprocess.run([sys.executable, str(script), "--data", str(smoke_data), "--json", str(tmp_path / "d.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    import json

    out = json.loads((tmp_path / "d.json").read_text())
    assert out["contract_ok_on_device"] and out["same_choice_share"] >= 0.99 and out["cpu_s_per_epoch"] > 0
    if NO_CUDA:
        assert out["max_abs_logprob_diff"] == 0.0 and out["cpu_loss_first_epoch"] == out["device_loss_first_epoch"]
