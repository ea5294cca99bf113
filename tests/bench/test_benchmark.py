"""The embedded benchmark: determinism, validity, scoring, splits, resumability, the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from r2se.bench.build import PRESETS, BenchPreset, build, episode_seed, iter_scenes, plan_shards
from r2se.bench.episode import FAMILIES, run_episode
from r2se.bench.scenes import expert_plan
from r2se.data.io import scene_from_dict, scene_to_dict
from r2se.sim.scorer import MetricCache


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "smoke"
    man = build("smoke", out, seed=0, workers=2, progress=False)
    return out, man


def test_same_seed_same_bytes(smoke, tmp_path):
    out, man = smoke
    # rebuild two shards from scratch in another folder: identical files
    tasks = plan_shards(PRESETS["smoke"], tmp_path, 0)
    from r2se.bench.build import build_shard

    for t in (tasks[0], tasks[-1]):
        build_shard(t)
        a = Path(t.path).read_bytes()
        b = (out / Path(t.path).relative_to(tmp_path)).read_bytes()
        assert a == b, t.path


def test_episode_log_deterministic_and_seed_dependent():
    a = run_episode("merge", 11, 8.0)
    b = run_episode("merge", 11, 8.0)
    c = run_episode("merge", 12, 8.0)
    assert np.array_equal(a.ego, b.ego) and a.agents.keys() == b.agents.keys()
    assert not np.array_equal(a.ego, c.ego)


def test_every_scene_validates_and_scores(smoke):
    out, man = smoke
    n = 0
    families = set()
    for scene in iter_scenes(out):
        again = scene_from_dict(scene_to_dict(scene))  # passes the validator
        assert again.reference is not None
        assert len(scene.ego.t) == 71 and scene.ego.t[0] == -2.0 and scene.ego.t[-1] == 5.0
        table = MetricCache(scene).score(expert_plan(scene)[None])
        assert 0.0 <= table.PDMS[0] <= 1.0
        assert abs(table.PDMS[0] - scene.meta["expert_scores"]["PDMS"]) < 1e-5
        families.add(scene.meta["family"])
        n += 1
    assert n == sum(man["scenes"].values()) >= 200
    assert families == set(FAMILIES) and len(families) >= 5


def test_splits_by_episode_with_disjoint_seeds(smoke):
    out, man = smoke
    seeds = {s: set() for s in ("train", "val", "test")}
    for sh in man["shards"]:
        seeds[sh["split"]] |= set(sh["seeds"])
    assert not (seeds["train"] & seeds["val"]) and not (seeds["train"] & seeds["test"]) and not (
        seeds["val"] & seeds["test"])
    logs = {s: {sc.log for sc in iter_scenes(out, s)} for s in seeds}
    assert not (logs["train"] & logs["test"])
    assert episode_seed(0, "train", "merge", 0) != episode_seed(1, "train", "merge", 0)


def test_heldout_preset_draws_further_val_episodes(tmp_path):
    """default-heldout: val episodes 3..11 of default's val seed stream, disjoint from every default split, and
    no train or test; default keeps the hash it had before ``first_episode`` existed (every built benchmark and
    every run recording it stay valid)."""
    held, default = PRESETS["default-heldout"], PRESETS["default"]
    assert default.config_hash(0) == "f31b389dab3f8680" and "first_episode" not in default.as_dict()
    tasks = plan_shards(held, tmp_path, 0)
    mine = {x for t in tasks for x in t.seeds}
    assert all(t.split == "val" for t in tasks)
    assert mine == {episode_seed(0, "val", f, i) for f in held.families for i in range(3, 12)}
    assert not mine & {x for t in plan_shards(default, tmp_path, 0) for x in t.seeds}
    with pytest.raises(ValueError, match="at least one"):
        BenchPreset("empty", {"train": 0, "val": 0, "test": 0})
    with pytest.raises(ValueError, match="first_episode"):
        BenchPreset("neg", first_episode=-1)


def test_train2x_preset_adds_train_episodes_only(tmp_path):
    """default-train2x: default's val and test episodes (the same seeds, so the same scenes) and twice its train
    episodes, the first half default's own."""
    big, default = PRESETS["default-train2x"], PRESETS["default"]

    def seeds(preset, split):
        return {x for t in plan_shards(preset, tmp_path, 0) if t.split == split for x in t.seeds}

    for split in ("val", "test"):
        assert seeds(big, split) == seeds(default, split)
    assert seeds(default, "train") < seeds(big, "train")
    assert len(seeds(big, "train")) == 2 * len(seeds(default, "train")) == 32 * len(default.families)
    assert (big.episode_s, big.stride_frames) == (default.episode_s, default.stride_frames)


def test_rerun_skips_finished_and_rebuilds_broken(smoke):
    out, man = smoke
    victim = out / man["shards"][3]["path"]
    before = victim.read_bytes()
    victim.write_bytes(b"interrupted")  # a half-written / foreign file
    again = build("smoke", out, seed=0, workers=1, progress=False)
    assert again["built_now"]["shards"] == 1
    assert victim.read_bytes() == before
    assert again["scenes"] == man["scenes"]


def test_a_complete_benchmark_keeps_its_manifest_bytes(smoke, tmp_path):
    """`r2se data build` on a complete benchmark must not rewrite manifest.json: runs record its hash, and a
    rewrite (other build statistics) would make every run on it redo all its stages."""
    import shutil

    out, _ = smoke
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("derived"))
    before = (copy / "manifest.json").read_bytes()
    again = build("smoke", copy, seed=0, workers=2, progress=False)
    assert (copy / "manifest.json").read_bytes() == before and again["built_now"]["shards"] == 0
    assert {k: v for k, v in again.items() if k != "built_now"} == {k: v for k, v in json.loads(before).items()
                                                                      if k != "built_now"}
    (copy / "manifest.json").write_text((copy / "manifest.json").read_text().replace('"smoke"', '"smoke" ', 1))
    build("smoke", copy, seed=0, workers=1, progress=False)  # same content, other bytes: kept as it is
    assert (copy / "manifest.json").read_bytes() != before
    m = json.loads((copy / "manifest.json").read_text())
    m["scenes"]["train"] += 1  # a manifest that disagrees with the shards is rewritten
    (copy / "manifest.json").write_text(json.dumps(m))
    assert build("smoke", copy, seed=0, workers=1, progress=False)["scenes"] == json.loads(before)["scenes"]


def test_hard_rule_flags_some_but_not_all(smoke):
    out, _ = smoke
    hard = [bool(s.meta["hard"]) for s in iter_scenes(out, "test")]
    assert 0 < sum(hard) < len(hard)


def test_preset_validation():
    with pytest.raises(ValueError, match="families"):
        BenchPreset("x", families=("moon",))
    with pytest.raises(ValueError, match="episode_s"):
        BenchPreset("x", episode_s=3.0)


def test_cli_stats_show_export(smoke, tmp_path):
    out, man = smoke
    run = lambda *a: subprocess.run([sys.executable, "-m", "r2se.cli", *map(str, a)], capture_output=True, text=True)
    st = run("data", "stats", out, "--json")
    assert st.returncode == 0, st.stderr
    obj = json.loads(st.stdout)
    assert obj["scenes"] == man["scenes"] and set(obj["expert_pdms"]) == {"train", "val", "test"}
    token = next(iter_scenes(out, "test")).token
    png = tmp_path / "scene.png"
    plans = tmp_path / "p.npy"
    np.save(plans, np.stack([expert_plan(next(iter_scenes(out, "test"))), np.zeros((8, 3))]))
    r = run("data", "show", token, "--data", out, "-o", png, "--candidates", plans)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # not blank
    r = run("data", "export", token, "--data", out, "-o", tmp_path / "s.json")
    assert r.returncode == 0
    from r2se.data.io import load_scene

    assert load_scene(tmp_path / "s.json").token == token
    bad = run("data", "show", "nope_1_0000", "--data", out, "-o", png)
    assert bad.returncode == 2 and "nope_1_0000" in bad.stderr


def test_score_cache_matches_direct_scoring_and_resumes(smoke, tmp_path):
    from r2se.bench.score_cache import build_score_cache, load_score_cache
    from r2se.data.vocabulary import build_vocabulary
    from r2se.sim.pdms import SUBSCORES

    out, _ = smoke
    voc = build_vocabulary(iter_scenes(out, "train"), m=16, seed=0)
    res = build_score_cache(out, voc.poses, tmp_path / "cache", split="val", workers=2, progress=False)
    assert res["built_now"] == res["shards"] and res["scenes_now"] > 0
    tokens, scores = load_score_cache(tmp_path / "cache", "val")
    assert scores.shape == (len(tokens), 16, len(SUBSCORES))
    scene = next(iter_scenes(out, "val"))
    i = tokens.index(scene.token)
    direct = MetricCache(scene).score(voc.poses)
    np.testing.assert_allclose(scores[i, :, -1], direct.PDMS, atol=1e-6)
    again = build_score_cache(out, voc.poses, tmp_path / "cache", split="val", workers=1, progress=False)
    assert again["built_now"] == 0


def test_cli_build_resume_and_bad_input(smoke, tmp_path):
    out, man = smoke
    run = lambda *a: subprocess.run([sys.executable, "-m", "r2se.cli", *map(str, a)], capture_output=True, text=True)
    r = run("data", "build", "--preset", "smoke", "--out", out, "--workers", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "built now 0 scenes" in r.stdout  # everything already there: nothing rebuilt
    assert run("data", "build", "--preset", "huge").returncode == 2
    bad = run("data", "stats", tmp_path / "nothing")
    assert bad.returncode == 2 and "manifest" in bad.stderr and bad.stdout == ""
