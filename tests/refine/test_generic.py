"""Model-agnostic refinement: LoRA members on planners other than r2se's generalist (a user's planner in
examples/my_planner.py, and the ego-status MLP) raise the expected PDMS of their RL scenes."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from r2se import pipeline
from r2se.config import AdapterConfig, RefineConfig
from r2se.planner.baselines import EgoStatusMLP
from r2se.planner.imitation import observation
from r2se.planner.losses import kl_divergence, soft_target
from r2se.refine.generic import refine_any

ROOT = Path(__file__).resolve().parents[2]
CFG = RefineConfig(epochs=4, batch_size=16, lr=2e-2, adapters=AdapterConfig(k=2, rank=4), threads=1)


def user_planner_class():
    spec = importlib.util.spec_from_file_location("my_planner", ROOT / "examples" / "my_planner.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.PooledBevPlanner


@pytest.fixture(scope="module")
def smoke_rl(smoke_data):
    voc = pipeline.vocabulary(smoke_data, 32, 0)
    fs = pipeline.features(smoke_data, "train", 0, progress=False)
    scores = pipeline.score_cache(smoke_data, voc, "train", fs.tokens, progress=False)
    return voc.poses, fs, scores


def imitate(planner, fs, voc, steps=60):
    torch.manual_seed(0)
    opt = torch.optim.AdamW(planner.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        idx = np.sort(rng.choice(len(fs), 32, replace=False))
        out = planner(observation(fs, idx))
        loss = kl_divergence(soft_target(torch.as_tensor(voc, dtype=torch.float32), torch.from_numpy(fs.expert[idx]),
                                         0.5), out.log_probs).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return planner.eval()


def expected_pdms(ens, fs, scores, idx):
    with torch.no_grad():
        lp, _ = ens.members(observation(fs, idx))  # [K + 1, N, M]
    return (lp.exp().double() * torch.from_numpy(scores[idx, :, 6]).double()).sum(-1).mean(-1).numpy()


@pytest.mark.parametrize("kind", ["user_planner", "ego_mlp"])
def test_members_of_any_planner_raise_the_expected_pdms(kind, smoke_rl):
    voc, fs, scores = smoke_rl
    torch.manual_seed(0)
    planner = user_planner_class()(voc) if kind == "user_planner" else EgoStatusMLP(torch.as_tensor(voc))
    imitate(planner, fs, voc)
    rl = np.arange(len(fs))
    with torch.no_grad():
        before = planner(observation(fs, rl)).log_probs.clone()
    ens, history = refine_any(CFG, planner, fs, rl, scores, voc)
    e = expected_pdms(ens, fs, scores, rl)
    with torch.no_grad():
        lp, cand = ens.members(observation(fs, rl))
    torch.testing.assert_close(lp[0], before)  # row 0 is the frozen planner, unchanged
    assert cand.shape == (len(rl), len(voc), 8, 3)
    assert np.all(e[1:] > e[0] + 0.01), e  # every member's expected PDMS above the planner's
    assert len(history) == CFG.epochs and history[-1]["rl"] < history[0]["rl"]


def test_generic_refinement_is_deterministic(smoke_rl):
    voc, fs, scores = smoke_rl
    cfg = RefineConfig(epochs=1, batch_size=16, adapters=AdapterConfig(k=2, rank=4), threads=1)
    states = []
    for _ in range(2):
        torch.manual_seed(0)
        ens, _ = refine_any(cfg, EgoStatusMLP(torch.as_tensor(voc)), fs, np.arange(40), scores, voc)
        states.append(ens.adapter_state())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_candidates_other_than_the_vocabulary_and_missing_targets_are_clear_errors(smoke_rl):
    voc, fs, scores = smoke_rl
    cfg = RefineConfig(epochs=1, batch_size=8, adapters=AdapterConfig(k=2, rank=2), threads=1)
    with pytest.raises(ValueError, match="not the score cache's vocabulary"):
        refine_any(cfg, EgoStatusMLP(torch.as_tensor(voc) + 1.0), fs, np.arange(8), scores, voc)

    class NoTargets(EgoStatusMLP):
        adapter_targets = ()

    with pytest.raises(ValueError, match="no adapter targets"):
        refine_any(cfg, NoTargets(torch.as_tensor(voc)), fs, np.arange(8), scores, voc)


def test_generic_refinement_resumes_to_the_same_adapters(smoke_rl, tmp_path):
    """With out_dir: a run stopped after one epoch and resumed ends with the adapters of an uninterrupted run,
    and load_generic_ensemble reads them back; the prefix split of the example planner matches forward."""
    from r2se.refine.generic import load_generic_ensemble

    voc, fs, scores = smoke_rl
    cfg = RefineConfig(epochs=2, batch_size=16, adapters=AdapterConfig(k=2, rank=4), threads=1)
    rl = np.arange(len(fs))
    torch.manual_seed(0)
    base = user_planner_class()(voc)
    state = {k: v.clone() for k, v in base.state_dict().items()}

    def fresh():
        p = user_planner_class()(voc)
        p.load_state_dict(state)
        return p

    ens_a, _ = refine_any(cfg, fresh(), fs, rl, scores, voc, out_dir=tmp_path / "a")
    refine_any(cfg, fresh(), fs, rl, scores, voc, out_dir=tmp_path / "b", stop_after_epochs=1)
    assert not (tmp_path / "b" / "adapters.safetensors").exists()
    ens_b, hist_b = refine_any(cfg, fresh(), fs, rl, scores, voc, out_dir=tmp_path / "b")
    assert len(hist_b) == 2
    for k, v in ens_a.adapter_state().items():
        torch.testing.assert_close(ens_b.adapter_state()[k], v, msg=k)
    loaded, meta = load_generic_ensemble(fresh(), tmp_path / "a" / "adapters.safetensors")
    obs = observation(fs, rl[:8])
    with torch.no_grad():
        torch.testing.assert_close(loaded.members(obs)[0], ens_a.members(obs)[0])
    assert meta["targets"] == ["head.0", "head.2"] and "gradnorm_reward" in meta["history"][-1]
