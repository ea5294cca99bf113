"""The contract checker accepts the generalist and the baselines and rejects broken planners."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from r2se.config import ModelConfig
from r2se.planner.base import ContractError, Observation, Planner, PlannerOutput, check_planner, nearest_candidate
from r2se.planner.baselines import ConstantVelocity, EgoStatusMLP, LogReplay
from r2se.planner.model import Generalist


@pytest.mark.parametrize("make", [
    lambda v: Generalist(torch.tensor(v), ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=1)),
    lambda v: Generalist(torch.tensor(v), ModelConfig(d_model=32, d_ffn=64, selection="imi", subscore_heads=False)),
    lambda v: EgoStatusMLP(torch.tensor(v), hidden=32),
    lambda v: ConstantVelocity(),
    lambda v: LogReplay("expert"),
    lambda v: LogReplay("reference"),
], ids=["generalist", "generalist-imi", "ego_mlp", "constant_velocity", "expert", "pdm_closed"])
def test_checker_accepts(make, vocab, obs):
    rep = check_planner(make(vocab), obs, raise_on_failure=True)
    assert rep.ok and rep.passed


class Broken(Planner):
    """A small categorical planner with one fault switched on."""

    def __init__(self, vocab, fault):
        super().__init__()
        self.register_buffer("vocab", torch.tensor(vocab, dtype=torch.float32))
        self.net = nn.Linear(6, len(vocab))
        self.fault = fault
        self.name = f"broken-{fault}"

    def forward(self, obs: Observation) -> PlannerOutput:
        b = obs.batch_size
        logits = self.net(obs.ego_status)
        cand = self.vocab.expand(b, -1, -1, -1)
        if self.fault == "shape":
            cand = cand[..., :2]
        if self.fault == "nan":
            logits = logits.clone()
            logits[0, 0] = float("nan")
        if self.fault == "unnormalised":
            return PlannerOutput(cand, logits)
        if self.fault == "random_in_eval":
            logits = logits + torch.randn_like(logits)
        if self.fault == "detached":
            logits = logits.detach()
        return PlannerOutput(cand, F.log_softmax(logits, 1))


@pytest.mark.parametrize("fault,message", [
    ("shape", "candidates must be [B=3, M, 8, 3]"),
    ("nan", "log_probs contain NaN"),
    ("unnormalised", "not normalised"),
    ("random_in_eval", "two eval-mode forwards differ"),
    ("detached", "no gradient reaches"),
], ids=["shape", "nan", "unnormalised", "nondeterministic", "detached"])
def test_checker_rejects(fault, message, vocab, obs):
    rep = check_planner(Broken(vocab, fault), obs)
    assert not rep.ok
    assert any(message in f for f in rep.failed), rep.failed
    with pytest.raises(ContractError):
        check_planner(Broken(vocab, fault), obs, raise_on_failure=True)
    assert check_planner(Broken(vocab, "none"), obs).ok  # the same planner without the fault passes


def test_sample_log_prob_mode_consistent(vocab, obs):
    p = EgoStatusMLP(torch.tensor(vocab), hidden=16).eval()
    out = p(obs)
    plans, lp, idx = p.sample(obs, 5, generator=torch.Generator().manual_seed(1))
    assert torch.equal(plans, out.candidates[torch.arange(3)[:, None], idx])
    assert torch.allclose(p.log_prob(obs, plans), lp)
    assert torch.equal(p.mode(obs), out.candidates[torch.arange(3), out.log_probs.argmax(1)])
    plans2, _, _ = p.sample(obs, 5, generator=torch.Generator().manual_seed(1))
    assert torch.equal(plans, plans2)  # seeded sampling is reproducible


def test_nearest_candidate():
    cand = torch.zeros(1, 3, 8, 3)
    cand[0, 1, :, 0] = 1.0
    cand[0, 2, :, 0] = 2.0
    plans = torch.zeros(1, 2, 8, 3)
    plans[0, 0, :, 0] = 1.9
    plans[0, 1, :, 0] = 0.6
    assert nearest_candidate(cand, plans).tolist() == [[2, 1]]


def test_constant_velocity_plan(obs):
    plan = ConstantVelocity().mode(obs)
    assert torch.allclose(plan[0, -1], torch.tensor([3.0 * 4.0, 0.0, 0.0]))  # 3 m/s for 4 s
