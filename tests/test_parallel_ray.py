"""The Ray engine runs the same tasks as the local pool, on a local Ray instance started here, and
gives the same outputs: the same shard bytes of the benchmark build, the same score cache, the
same evaluation rows."""

import dataclasses
import filecmp

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from r2se import parallel  # noqa: E402
from r2se.parallel import run_tasks, shared  # noqa: E402


def _task(x: int) -> tuple[int, int]:
    return x, x * shared()["factor"]


def _fails(x: int) -> int:
    if x == 2:
        raise ValueError(f"task {x} is bad input")
    return x


@pytest.fixture(scope="module")
def ray_engine():
    """A local Ray instance with 2 CPUs for this module's tests; the engine reset afterwards."""
    parallel.ray_init(None, 2)
    yield
    parallel.configure(None, None)
    ray.shutdown()


def test_shared_state_and_errors_on_ray(ray_engine):
    out = sorted(run_tasks(_task, list(range(6)), workers=2, progress=False, shared={"factor": 7}, engine="ray"))
    assert out == [(x, 7 * x) for x in range(6)]
    assert shared() == {}
    with pytest.raises(ValueError, match="task 2 is bad input"):  # the task's own exception, unwrapped
        run_tasks(_fails, [1, 2, 3], workers=2, progress=False, engine="ray")


def test_engine_choice_and_bad_names(monkeypatch):
    from r2se.config import ConfigError

    monkeypatch.delenv("R2SE_ENGINE", raising=False)
    monkeypatch.delenv("R2SE_RAY_ADDRESS", raising=False)
    assert parallel.engine_choice() == ("local", None)
    monkeypatch.setenv("R2SE_ENGINE", "ray")
    monkeypatch.setenv("R2SE_RAY_ADDRESS", "auto")
    assert parallel.engine_choice() == ("ray", "auto")
    assert parallel.engine_choice("local") == ("local", "auto")
    monkeypatch.setenv("R2SE_ENGINE", "dask")
    with pytest.raises(ConfigError, match="one of local, ray"):
        parallel.engine_choice()
    with pytest.raises(ValueError, match="one of local, ray"):
        parallel.configure("spark")


def test_build_score_cache_and_evaluation_match_the_local_engine(ray_engine, smoke_data, tmp_path):
    from r2se.bench.build import build, iter_scenes, load_manifest
    from r2se.bench.score_cache import build_score_cache, load_score_cache
    from r2se.data.synthetic import plan_set
    from r2se.eval.benchmark import evaluate_baselines

    parallel.configure("ray")
    try:
        man = build("smoke", tmp_path / "smoke", seed=0, workers=2, progress=False)
        vocab = plan_set(8)
        on_ray = build_score_cache(smoke_data, vocab, tmp_path / "cache_ray", split="val", workers=2, progress=False)
        rows_ray = evaluate_baselines(smoke_data, ["expert", "constant_velocity"], "val", workers=2)
    finally:
        parallel.configure("local")
    assert man["built_now"]["shards"] == len(man["shards"]) > 0
    for sh in load_manifest(smoke_data)["shards"]:  # the same bytes as the local build of the session
        assert filecmp.cmp(smoke_data / sh["path"], tmp_path / "smoke" / sh["path"], shallow=False), sh["path"]
    build_score_cache(smoke_data, vocab, tmp_path / "cache_local", split="val", workers=2, progress=False)
    (t_ray, s_ray), (t_loc, s_loc) = (load_score_cache(tmp_path / d, "val") for d in ("cache_ray", "cache_local"))
    assert on_ray["scenes_now"] == len(list(iter_scenes(smoke_data, "val"))) and t_ray == t_loc
    assert np.array_equal(s_ray, s_loc)
    assert rows_ray == evaluate_baselines(smoke_data, ["expert", "constant_velocity"], "val", workers=2)


def test_mining_forward_pass_matches_the_local_engine(ray_engine, smoke_data, tmp_path):
    """Mining's forward pass as Ray tasks (one per batch of scenes) gives the local engine's arrays."""
    import torch

    from r2se import pipeline
    from r2se.config import ModelConfig
    from r2se.planner.checkpoint import save_checkpoint
    from r2se.planner.imitation import planner_forward
    from r2se.planner.model import Generalist

    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    torch.manual_seed(0)
    cfg = ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=1, n_detection_queries=8)
    ck = tmp_path / "model.safetensors"
    save_checkpoint(ck, Generalist(torch.as_tensor(voc.poses, dtype=torch.float32), cfg),
                    {"kind": "generalist", "config": {"model": dataclasses.asdict(cfg), "vocab_size": 32}})
    lp, per = planner_forward(ck, fs, batch=16)
    lp_r, per_r = planner_forward(ck, fs, batch=16, workers=2, engine="ray")
    assert lp.shape == (len(fs), 32) and per.shape == (len(fs),) and bool((per > 0).all())
    assert np.array_equal(lp, lp_r) and np.array_equal(per, per_r)


def test_cli_engine_flags(tmp_path, capsys):
    from r2se.cli import main

    assert main(["--ray-address", "auto", "--engine", "local", "data", "list", "--data", str(tmp_path)]) == 2
    assert "only used with --engine ray" in capsys.readouterr().err
