"""Refinement of the diffusion planner (r2se.refine.diffusion): seeded, resumable, reloadable, and its
reward term raises the PDMS of the members' plans on the RL scenes."""

import numpy as np
import pytest
import torch

from r2se import pipeline
from r2se.config import AdapterConfig, DiffusionConfig, ModelConfig, PretrainConfig, RefineConfig
from r2se.eval.online import OnlineScorer
from r2se.planner.diffusion import DiffusionGeneralist
from r2se.planner.imitation import load_planner, pretrain
from r2se.refine.diffusion import chain_scale, members_plans, refine_diffusion

SMALL = ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=2, n_detection_queries=8,
                    diffusion=DiffusionConfig(n_anchors=6))
PRE = PretrainConfig(model=SMALL, vocab_size=32, epochs=4, batch_size=32, warmup_steps=2, threads=1)
CFG = RefineConfig(epochs=2, batch_size=8, lr=1e-2, adapters=AdapterConfig(k=2, rank=4), threads=1)


@pytest.fixture(scope="module")
def setup(smoke_data, tmp_path_factory):
    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    scores = pipeline.score_cache(smoke_data, voc, "train", fs.tokens, progress=False)
    rl = np.arange(16)
    scorer = OnlineScorer.for_tokens(smoke_data, "train", [str(fs.tokens[i]) for i in rl])
    out = tmp_path_factory.mktemp("diffusion_generalist")
    pretrain(PRE, fs, voc.poses, out, kind="diffusion", progress=False, tensorboard=False)
    return voc.poses, fs, scores, rl, scorer, out / "model.safetensors"


def planner(path):
    return load_planner(path)[0].eval()


def test_chain_scale_is_the_largest_step_std():
    p = DiffusionGeneralist(torch.as_tensor(np.zeros((8, 8, 3)) + np.linspace(0, 1, 8)[:, None, None],
                                            dtype=torch.float32), SMALL)
    assert chain_scale(p, 1.0) == pytest.approx(2 * chain_scale(p, 0.5))
    assert 0 < chain_scale(p, 1.0) < 1


def test_refine_is_seeded_resumable_and_reloads(setup, tmp_path):
    voc, fs, scores, rl, scorer, path = setup
    full, hist = refine_diffusion(CFG, planner(path), fs, rl, scorer, voc, scores, out_dir=tmp_path / "full")
    again, _ = refine_diffusion(CFG, planner(path), fs, rl, scorer, voc, scores, out_dir=tmp_path / "again")
    refine_diffusion(CFG, planner(path), fs, rl, scorer, voc, scores, out_dir=tmp_path / "cut", stop_after_epochs=1)
    assert not (tmp_path / "cut" / "adapters.safetensors").exists()
    resumed, hist_r = refine_diffusion(CFG, planner(path), fs, rl, scorer, voc, scores, out_dir=tmp_path / "cut")
    a, b, c = full.adapter_state(), again.adapter_state(), resumed.adapter_state()
    assert all(torch.equal(a[k], b[k]) for k in a), "same seed, different adapters"
    assert all(torch.equal(a[k], c[k]) for k in a), "resumed adapters differ from the uninterrupted run"
    assert len(hist) == len(hist_r) == 2
    assert {"expected_reward", "imitation", "plan", "mode", "gradnorm_reward"} <= set(hist[-1])
    assert hist == hist_r
    # the adapters read back onto a fresh copy of the planner give the same plans, in eval mode
    from r2se.refine.generic import load_generic_ensemble

    sub = fs.subset(np.arange(6))
    ref = members_plans(full, sub)
    ens2, meta = load_generic_ensemble(planner(path), tmp_path / "full" / "adapters.safetensors")
    got = members_plans(ens2, sub)
    assert meta["objective"] == "diffusion"
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k])
    assert ref["specialist_plan"].shape == (6, 8, 3) and ref["uncertainty"].shape == (6,)


def test_reward_term_raises_the_members_pdms(setup):
    voc, fs, scores, rl, scorer, path = setup
    cfg = RefineConfig(epochs=8, batch_size=8, lr=1e-2, alpha_pretrain=0.0, lam=0.0,
                       adapters=AdapterConfig(k=2, rank=4), threads=1)
    ens, _ = refine_diffusion(cfg, planner(path), fs, rl, scorer, voc, scores)
    sub = fs.subset(rl)
    o = members_plans(ens, sub)
    toks = [str(t) for t in sub.tokens]
    g = np.array([scorer.score(t, o["generalist_plan"][i][None])[0, 6] for i, t in enumerate(toks)])
    s = np.array([scorer.score(t, o["specialist_plan"][i][None])[0, 6] for i, t in enumerate(toks)])
    assert s.mean() > g.mean() + 0.04, (g.mean(), s.mean())  # measured: 0.222 -> 0.313
