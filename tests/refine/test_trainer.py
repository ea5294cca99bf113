"""Refinement: the generalist stays bit-identical, every adapter moves, resume equals uninterrupted."""

import numpy as np
import pytest
import torch

from r2se import pipeline
from r2se.config import AdapterConfig, ConfigError, ModelConfig, PretrainConfig, RefineConfig
from r2se.planner.imitation import load_planner, pretrain
from r2se.refine.trainer import imitation_weights, load_ensemble, refine

PCFG = PretrainConfig(model=ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=2, n_detection_queries=4),
                      vocab_size=32, epochs=1, batch_size=32, warmup_steps=2, threads=1)
RCFG = RefineConfig(adapters=AdapterConfig(k=2, rank=4), epochs=2, batch_size=8, group_size=4, threads=1)


@pytest.fixture(scope="module")
def setup(smoke_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("refine")
    voc = pipeline.vocabulary(smoke_data, PCFG.vocab_size, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    scores = pipeline.score_cache(smoke_data, voc, "train", fs.tokens, progress=False)
    pretrain(PCFG, fs, voc.poses, out / "gen", scores=scores, progress=False, tensorboard=False)
    return out, fs, scores, np.arange(0, len(fs), 3)


def test_generalist_frozen_and_adapters_move(setup):
    out, fs, scores, rl = setup
    path = out / "gen" / "model.safetensors"
    before = {k: v.clone() for k, v in load_planner(path)[0].state_dict().items()}
    ens = refine(RCFG, path, fs, rl, scores, out / "r1", progress=False, tensorboard=False)
    after = {k.replace(".base.", "."): v for k, v in ens.generalist.state_dict().items()
             if not k.endswith((".A", ".B"))}
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before), "generalist parameters changed"
    init = refine.__globals__["AdapterEnsemble"](load_planner(path)[0], RCFG.adapters).adapter_state()
    moved = {k: not torch.equal(v, init[k]) for k, v in ens.adapter_state().items()}
    assert moved and all(moved.values()), [k for k, m in moved.items() if not m]
    loaded, meta = load_ensemble(path, out / "r1" / "adapters.safetensors")
    assert all(torch.equal(a, loaded.adapter_state()[k]) for k, a in ens.adapter_state().items())
    assert meta["history"][-1]["epoch"] == 2 and "reward_mean" in meta["history"][-1]


def test_refine_resume_equals_uninterrupted(setup, caplog):
    out, fs, scores, rl = setup
    path = out / "gen" / "model.safetensors"
    full = refine(RCFG, path, fs, rl, scores, out / "full", progress=False, tensorboard=False).adapter_state()
    refine(RCFG, path, fs, rl, scores, out / "cut", progress=False, stop_after_epochs=1, tensorboard=False)
    with caplog.at_level("INFO", logger="r2se"):
        resumed = refine(RCFG, path, fs, rl, scores, out / "cut", progress=False, tensorboard=False).adapter_state()
    # it resumed at epoch 1 (a restart from scratch would give the same weights and prove nothing)
    assert "resuming refinement at epoch 1/2" in caplog.text
    assert all(torch.equal(full[k], resumed[k]) for k in full)


def test_imitation_masks_hand_values():
    near = np.array([0.9, 0.8, 0.5, 1.0])
    hard = np.array([False, False, False, True])
    cfg = RefineConfig(imitation_on_hard=False, imitation_min_pdms=0.8)
    assert imitation_weights(near, hard, cfg).tolist() == [1.0, 0.0, 0.0, 0.0]  # <= 0.8 masked; hard masked
    off = RefineConfig(imitation_on_hard=True, imitation_min_pdms=0.0)
    assert imitation_weights(near, hard, off).tolist() == [1.0, 1.0, 1.0, 1.0]  # masks off


def test_dense_objective_refines_and_logs_gradient_shares(setup):
    out, fs, scores, rl = setup
    path = out / "gen" / "model.safetensors"
    cfg = RefineConfig(adapters=AdapterConfig(k=2, rank=4), epochs=2, batch_size=8, objective="dense",
                       imitation_on_hard=False, imitation_min_pdms=0.8, threads=1, w_subscore=1.0)
    refine(cfg, path, fs, rl, scores, out / "dense", progress=False, tensorboard=False, hard_index=rl[:2])
    _, meta = load_ensemble(path, out / "dense" / "adapters.safetensors")
    h = meta["history"][-1]
    assert h["gradnorm_reward"] > 0 and h["gradnorm_cost"] > 0 and h["gradnorm_subscore_bce"] > 0
    assert "expected_reward" in h and "is_mean" not in h  # no sampling, no ratio
    # without reward and cost the RL terms carry no gradient
    off = RefineConfig(adapters=AdapterConfig(k=2, rank=4), epochs=1, batch_size=8, objective="dense", w_reward=0.0,
                       lam=0.0, threads=1)
    refine(off, path, fs, rl, scores, out / "dense0", progress=False, tensorboard=False)
    h0 = load_ensemble(path, out / "dense0" / "adapters.safetensors")[1]["history"][-1]
    assert h0["gradnorm_reward"] == 0.0 and h0["gradnorm_cost"] == 0.0


def _mean_kl_to_generalist(path, adapters, fs, idx):
    """Mean over the K members and the scenes ``idx`` of KL(pi_k || pi_gen)."""
    from r2se.planner.imitation import observation

    ens, _ = load_ensemble(path, adapters)
    with torch.no_grad():
        lp = ens.members(observation(fs, idx))[0]  # [K + 1, B, M]
    return float((lp[1:].exp() * (lp[1:] - lp[:1])).sum(-1).mean())


def test_trust_region_keeps_members_near_the_generalist(setup):
    out, fs, scores, rl = setup
    path = out / "gen" / "model.safetensors"
    base = dict(adapters=AdapterConfig(k=2, rank=4), epochs=3, batch_size=8, objective="dense", lr=5e-2, threads=1,
                beta_on_hard=True)
    refine(RefineConfig(**base, beta=0.0), path, fs, rl, scores, out / "tr0", progress=False, tensorboard=False)
    refine(RefineConfig(**base, beta=20.0), path, fs, rl, scores, out / "tr5", progress=False, tensorboard=False)
    kl0 = _mean_kl_to_generalist(path, out / "tr0" / "adapters.safetensors", fs, rl)
    kl5 = _mean_kl_to_generalist(path, out / "tr5" / "adapters.safetensors", fs, rl)
    assert 0 < kl5 < 0.7 * kl0, (kl0, kl5)  # measured: about half
    h = load_ensemble(path, out / "tr5" / "adapters.safetensors")[1]["history"][-1]
    assert h["gradnorm_reference_kl"] > 0 and h["reference_kl"] > 0
    h0 = load_ensemble(path, out / "tr0" / "adapters.safetensors")[1]["history"][-1]
    assert h0["gradnorm_reference_kl"] == 0.0


def test_trust_region_config():
    with pytest.raises(ConfigError, match="beta"):
        RefineConfig(beta=-1.0)
    from r2se.config import refine_key

    assert "beta" not in refine_key(RefineConfig(beta=0.0, beta_on_hard=True))  # off: the keys of before it existed
    assert refine_key(RefineConfig(beta=0.5))["beta"] == 0.5


def test_subscore_weight_zero_leaves_the_heads_without_the_cached_scores(setup):
    out, fs, scores, rl = setup
    path = out / "gen" / "model.safetensors"
    base = dict(adapters=AdapterConfig(k=2, rank=4), epochs=1, batch_size=8, objective="dense", w_reward=0.0,
                lam=0.0, threads=1)
    refine(RefineConfig(**base, w_subscore=1.0), path, fs, rl, scores, out / "bce1", progress=False,
           tensorboard=False)
    refine(RefineConfig(**base, w_subscore=0.0), path, fs, rl, scores, out / "bce0", progress=False,
           tensorboard=False)
    h1 = load_ensemble(path, out / "bce1" / "adapters.safetensors")[1]["history"][-1]
    h0 = load_ensemble(path, out / "bce0" / "adapters.safetensors")[1]["history"][-1]
    assert h1["gradnorm_subscore_bce"] > 0 and h0["gradnorm_subscore_bce"] == 0.0
    assert h0["subscore_bce"] > 0  # still logged, as a diagnostic: the heads' BCE they were not trained on
    assert h0["gradnorm_imitation_kl"] > 0  # imitation alone still moves the adapters


def test_subscore_weight_config():
    from r2se.config import refine_key

    with pytest.raises(ConfigError, match="w_subscore"):
        RefineConfig(w_subscore=-0.5)
    assert "w_subscore" not in refine_key(RefineConfig(w_subscore=1.0))  # at 1: the keys of before the weight existed
    assert RefineConfig().w_subscore == 0.0  # the default since 2026-12-24 (docs/preregistered.md)
    assert refine_key(RefineConfig(w_subscore=0.0))["w_subscore"] == 0.0
