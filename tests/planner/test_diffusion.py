"""The diffusion generalist: its math by hand, the planner contract, training, resumption, the CLI path."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from r2se.config import ConfigError, DiffusionConfig, ModelConfig, PretrainConfig
from r2se.planner.base import check_planner
from r2se.planner.diffusion import (DiffusionGeneralist, anchors_from_vocabulary, ddim_posterior, ddim_step,
                                    ddim_timesteps, gaussian_log_prob, q_sample, scaled_linear_alphas_cumprod,
                                    sigmoid_focal_loss)
from r2se.planner.imitation import load_planner, pretrain, pretrain_loss
from tests.planner.conftest import make_obs, make_vocab

SMALL = ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=2, n_detection_queries=8,
                    diffusion=DiffusionConfig(n_anchors=6))
CFG = PretrainConfig(model=SMALL, vocab_size=32, epochs=2, batch_size=32, warmup_steps=2, threads=1)


def test_schedule_by_hand():
    abar = scaled_linear_alphas_cumprod()
    b0 = 1e-4
    b1 = (math.sqrt(1e-4) + (math.sqrt(0.02) - math.sqrt(1e-4)) / 999) ** 2
    assert abar.shape == (1000,)
    assert float(abar[0]) == pytest.approx(1 - b0, abs=1e-15)
    assert float(abar[1]) == pytest.approx((1 - b0) * (1 - b1), abs=1e-15)
    assert float(abar[-1]) < 0.01 and bool((abar[1:] < abar[:-1]).all())


def test_q_sample_and_ddim_step_by_hand():
    x0, noise, abar = torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.64)
    assert float(q_sample(x0, noise, abar)) == pytest.approx(0.8 * 1 + 0.6 * 2)  # 2.0
    x_t = torch.tensor(2.0)
    # eps_hat = (2 - 0.8 * 1) / 0.6 = 2; x_next = sqrt(0.36) * 1 + sqrt(0.64) * 2 = 2.2
    assert float(ddim_step(x_t, x0, abar, torch.tensor(0.36))) == pytest.approx(2.2)
    assert float(ddim_step(x_t, x0, abar, torch.tensor(1.0))) == pytest.approx(1.0)  # to t = 0: x0 itself


def test_ddim_posterior_by_hand():
    # abar_t 0.36 -> abar_next 0.64; x0 = 1, x_t = 0.6 * 1 + 0.8 * 2 = 2.2, so eps_hat = 2
    x0, x_t, a_t, a_n = torch.tensor(1.0), torch.tensor(2.2), torch.tensor(0.36), torch.tensor(0.64)
    mean, std = ddim_posterior(x_t, x0, a_t, a_n, eta=1.0)
    # std^2 = (0.36 / 0.64) (1 - 0.36 / 0.64) = 0.5625 * 0.4375; mean = 0.8 + sqrt(1 - 0.64 - std^2) * 2
    assert float(std) ** 2 == pytest.approx(0.5625 * 0.4375)
    assert float(mean) == pytest.approx(0.8 + 0.3375 * 2)
    mean0, std0 = ddim_posterior(x_t, x0, a_t, a_n, eta=0.0)  # eta 0: the deterministic DDIM step
    assert float(std0) == 0.0 and float(mean0) == pytest.approx(float(ddim_step(x_t, x0, a_t, a_n)))


def test_gaussian_log_prob_by_hand():
    # log N([1, 2]; 0, I) = -(1 + 4) / 2 - log(2 pi)
    lp = gaussian_log_prob(torch.tensor([1.0, 2.0]), torch.zeros(2), torch.tensor(1.0))
    assert float(lp) == pytest.approx(-2.5 - math.log(2 * math.pi))
    # std 2: each dimension -x^2 / 8 - log(2) - log(2 pi) / 2
    lp2 = gaussian_log_prob(torch.tensor([[2.0]]), torch.zeros(1, 1), torch.tensor(2.0))
    assert lp2.shape == (1,) and float(lp2) == pytest.approx(-0.5 - math.log(2) - 0.5 * math.log(2 * math.pi))


def test_sample_chain_is_seeded_and_its_log_prob_reaches_the_heads():
    torch.manual_seed(0)
    p = DiffusionGeneralist(torch.as_tensor(make_vocab(32)), SMALL).eval()
    obs = make_obs(3)
    a = p.sample_chain(obs, torch.Generator().manual_seed(5))
    b = p.sample_chain(obs, torch.Generator().manual_seed(5))
    c = p.sample_chain(obs, torch.Generator().manual_seed(6))
    assert a[0].shape == (3, 6, 8, 3) and a[1].shape == (3, 6) and a[2].shape == (3, 6)
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and not torch.equal(a[0], c[0])
    assert bool(torch.isfinite(a[2]).all())
    a[2].sum().backward()  # the score function of the plans flows into the denoiser's regression head
    assert p.reg_head[-1].weight.grad is not None and float(p.reg_head[-1].weight.grad.abs().sum()) > 0


def test_weighted_imitation_is_the_plain_loss_at_unit_weights():
    torch.manual_seed(0)
    p = DiffusionGeneralist(torch.as_tensor(make_vocab(32)), SMALL)
    obs = make_obs(4)
    expert = obs.privileged["expert"]
    tokens, ego, _ = p.encode(obs)
    plain = p.imitation_from(tokens, ego, expert, torch.Generator().manual_seed(1)).aux["imitation_loss"]
    ones = p.imitation_from(tokens, ego, expert, torch.Generator().manual_seed(1),
                            weights=torch.ones(4)).aux["imitation_loss"]
    zeros = p.imitation_from(tokens, ego, expert, torch.Generator().manual_seed(1),
                             weights=torch.zeros(4)).aux["imitation_loss"]
    assert float(ones.detach()) == pytest.approx(float(plain.detach()), rel=1e-5) and float(zeros.detach()) == 0.0


def test_ddim_timesteps():
    assert ddim_timesteps(8, 2) == [8, 4]
    assert ddim_timesteps(8, 1) == [8]
    assert ddim_timesteps(10, 3) == [10, 7, 3]


def test_focal_loss_by_hand():
    # p = 0.5 everywhere: positive alpha 0.25 * (0.5)^2 * ln 2, negative 0.75 * (0.5)^2 * ln 2; sum = 0.25 ln 2
    loss = sigmoid_focal_loss(torch.zeros(1, 2), torch.tensor([[1.0, 0.0]]))
    assert float(loss) == pytest.approx(0.25 * math.log(2))
    confident = sigmoid_focal_loss(torch.tensor([[6.0, -6.0]]), torch.tensor([[1.0, 0.0]]))
    assert float(confident) < 1e-6


def test_anchors_are_vocabulary_clusters():
    voc = make_vocab(32)
    a = anchors_from_vocabulary(voc, 6)
    assert a.shape == (6, 8, 3)
    lo, hi = voc.reshape(-1, 3).min(0), voc.reshape(-1, 3).max(0)
    assert np.all(a.reshape(-1, 3) >= lo - 1e-9) and np.all(a.reshape(-1, 3) <= hi + 1e-9)
    assert np.array_equal(a, anchors_from_vocabulary(voc, 6))  # deterministic


def test_contract_and_normalisation():
    p = DiffusionGeneralist(torch.as_tensor(make_vocab(32)), SMALL)
    obs = make_obs(4)
    rep = check_planner(p, obs)
    assert rep.ok, str(rep)
    out = p.eval()(obs)
    assert out.candidates.shape == (4, 6, 8, 3) and out.log_probs.shape == (4, 6)
    plans = p.anchors
    assert torch.allclose(p.denormalise(p.normalise(plans)), plans, atol=1e-5)
    assert float(p.normalise(plans).abs().max()) <= 1.0
    p.train()
    a, b = p(obs).candidates, p(obs).candidates
    assert not torch.equal(a, b)  # train mode draws fresh noise


def test_bad_diffusion_config_is_named():
    with pytest.raises(ConfigError, match="n_anchors"):
        DiffusionConfig(n_anchors=1)
    with pytest.raises(ConfigError, match="steps"):
        DiffusionConfig(start_t=2, steps=3)
    from r2se.run import RunConfig

    assert RunConfig(planner="diffusion").planner == "diffusion"  # r2se run refines it (online scoring)
    with pytest.raises(ConfigError, match="eta"):
        RunConfig(refine={"diffusion": {"eta": 0.0}})
    with pytest.raises(ConfigError, match="'dense' only"):
        RunConfig(planner="diffusion", refine={"objective": "sampled"})
    with pytest.raises(ConfigError, match="runs on the CPU"):
        RunConfig(planner="diffusion", refine={"device": "cuda"})


def test_imitation_loss_trains_towards_the_expert():
    torch.manual_seed(0)
    p = DiffusionGeneralist(torch.as_tensor(make_vocab(32)), SMALL)
    obs = make_obs(8)
    expert = obs.privileged["expert"]
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)

    pos = (p.anchors[None, :, :, :2] - expert[:, None, :, :2]).norm(dim=-1).mean(-1).argmin(1)  # positive modes

    def mode_error_m():  # mean (x, y) error [m] of the positive mode's eval-mode plan
        p.eval()
        with torch.no_grad():
            c = p(obs).candidates[torch.arange(len(pos)), pos]
        p.train()
        return float((c[..., :2] - expert[..., :2]).norm(dim=-1).mean())

    before = mode_error_m()
    losses = []
    for step in range(100):
        out = p(obs, expert=expert, generator=torch.Generator().manual_seed(step))
        loss = out.aux["imitation_loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses
    assert mode_error_m() < 0.4 * before, (before, mode_error_m())


def test_pretrain_loss_is_seeded_by_step(smoke_train):
    voc, fs, _ = smoke_train
    p = DiffusionGeneralist(torch.as_tensor(voc.poses, dtype=torch.float32), SMALL)
    idx = np.arange(8)
    a, pa = pretrain_loss(p, fs, idx, CFG, step=3)
    b, _ = pretrain_loss(p, fs, idx, CFG, step=3)
    c, _ = pretrain_loss(p, fs, idx, CFG, step=4)
    assert float(a.detach()) == float(b.detach()) != float(c.detach())
    assert {"kl", "focal", "l1", "det_cls", "seg", "loss"} <= set(pa)


def test_resume_equals_uninterrupted_and_reload(smoke_train, tmp_path):
    voc, fs, _ = smoke_train
    full = pretrain(CFG, fs, voc.poses, tmp_path / "full", kind="diffusion", progress=False, tensorboard=False, val=fs)
    pretrain(CFG, fs, voc.poses, tmp_path / "cut", kind="diffusion", progress=False, stop_after_epochs=1,
             tensorboard=False)
    resumed = pretrain(CFG, fs, voc.poses, tmp_path / "cut", kind="diffusion", progress=False, tensorboard=False)
    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from the uninterrupted run"
    loaded, meta = load_planner(tmp_path / "full" / "model.safetensors")
    assert meta["kind"] == "diffusion" and isinstance(loaded, DiffusionGeneralist) and loaded.m == 6
    assert {"val_kl", "val_l2_m"} <= set(meta["history"][-1])
    from r2se.planner.imitation import observation

    obs = observation(fs, np.arange(4))
    with torch.no_grad():
        assert torch.equal(loaded(obs).candidates, full.eval()(obs).candidates)


def test_cli_pretrain_then_evaluate(smoke_data, tmp_path, capsys):
    import json

    from r2se.cli import main

    sets = [f"--set=model.{k}={v}" for k, v in dataclasses.asdict(SMALL).items() if k in ("d_model", "d_ffn")]
    out = tmp_path / "diff"
    assert main(["pretrain", "--planner", "diffusion", "--data", str(smoke_data), "--out", str(out), "--no-progress",
                 "--set", "epochs=1", "--set", "vocab_size=32", "--set", "model.diffusion.n_anchors=8", *sets]) == 0
    ck = out / "model.safetensors"
    assert main(["check", "--data", str(smoke_data), str(ck)]) == 0
    assert main(["evaluate", "--data", str(smoke_data), "--split", "val", "--planners", "constant_velocity",
                 "--checkpoint", f"diffusion={ck}", "--out", str(tmp_path / "ev"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert "diffusion" in json.dumps(s)
