"""Tail fits recover known parameters; the gate's direction is the paper's Eq. 16."""

import numpy as np
import pytest
import torch
from scipy import stats

from r2se.config import GateConfig
from r2se.expansion.gate import (choose_margin_gate, choose_sigma, decide, forget_rate, gate_grid, pick_system,
                                 sigma_sweep)
from r2se.expansion.gpd import TAILS, TailModel, fit_tail
from r2se.expansion.uncertainty import ensemble_uncertainty


def test_gpd_recovers_known_parameters():
    x = stats.genpareto.rvs(0.2, loc=0.0, scale=1.0, size=4000, random_state=np.random.default_rng(0))
    t = fit_tail(x, "gpd", u0="zero")
    assert abs(t.params["xi"] - 0.2) < 0.06 and abs(t.params["beta"] - 1.0) < 0.06
    y = stats.genpareto.rvs(-0.3, loc=0.0, scale=0.5, size=4000, random_state=np.random.default_rng(1))
    t = fit_tail(y, "gpd")
    assert abs(t.params["xi"] + 0.3) < 0.05 and abs(t.params["beta"] - 0.5) < 0.05


@pytest.mark.parametrize("kind", TAILS)
def test_every_tail_is_a_monotone_cdf(kind, tmp_path):
    u = stats.lognorm.rvs(0.8, scale=0.02, size=200, random_state=np.random.default_rng(2))
    t = fit_tail(u, kind)
    grid = np.linspace(0, u.max() * 2, 50)
    c = t.cdf(grid)
    assert np.all(np.diff(c) >= -1e-12) and c[0] >= 0 and c[-1] <= 1 + 1e-12 and c[-1] > 0.9
    t.save(tmp_path / "t.json")
    assert np.allclose(TailModel.load(tmp_path / "t.json").cdf(grid), c)


def test_gate_direction():
    p = np.array([0.1, 0.75, 0.9])
    assert decide(p, 0.75, "cdf_above").tolist() == [False, False, True]  # Eq. 16: specialist iff P > sigma
    assert decide(p, 0.75, "cdf_below").tolist() == [True, True, False]
    assert decide(p, 0.0).sum() == 3 and decide(p, 1.0).sum() == 0  # sigma sweeps the share


def test_uncertainty_statistic_hand_values():
    same = torch.tensor([[[0.5, 0.5]], [[0.5, 0.5]]])  # K = 2 identical members
    assert float(ensemble_uncertainty(same)[0]) == 0.0
    apart = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])  # mean (0.5, 0.5); variance 0.25 per entry
    assert abs(float(ensemble_uncertainty(apart)[0]) - 0.5) < 1e-7  # = 1 - 1/K


def _random_ensemble_and_tail():
    """A small generalist with K = 3 rank-4 members whose adapters are random (so they disagree), and a GPD tail."""
    from r2se.adapters.ensemble import AdapterEnsemble
    from r2se.adapters.lora import lora_layers
    from r2se.config import AdapterConfig, ModelConfig
    from r2se.planner.model import Generalist
    from tests.planner.conftest import make_vocab

    torch.manual_seed(0)
    ens = AdapterEnsemble(Generalist(torch.tensor(make_vocab(16)), ModelConfig(d_model=32, d_ffn=64)),
                          AdapterConfig(k=3, rank=4))
    with torch.no_grad():
        for m in lora_layers(ens.generalist):
            m.B.normal_(0, 0.5)
    return ens, fit_tail(np.array([0.001, 0.002, 0.003, 0.01, 0.02]), "gpd")


def test_r2se_planner_passes_contract_and_gates_per_scene():
    from r2se.expansion.gate import R2SEPlanner
    from r2se.planner.base import check_planner
    from tests.planner.conftest import make_obs

    ens, tail = _random_ensemble_and_tail()
    obs = make_obs(4)
    for sigma, expect in ((0.0, 1.0), (1.0, 0.0)):  # sigma 0: always the specialist; sigma 1: never
        planner = R2SEPlanner(ens, tail, GateConfig(sigma=sigma))
        assert check_planner(planner, obs, raise_on_failure=True).ok
        with torch.no_grad():
            out = planner(obs)
            lp, _, _ = ens.members(obs)
        assert float(out.aux["use_specialist"].mean()) == expect
        if expect == 0.0:
            assert torch.equal(out.log_probs, lp[0])  # the generalist's policy, untouched


def test_sigma_sweep_and_choice_hand_values():
    p = np.array([0.1, 0.5, 0.9])
    spec, gen = np.array([1.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    sweep = sigma_sweep(p, spec, gen, (0.0, 0.3, 0.6, 0.95))
    # sigma 0: all specialist (1, 0, 1); 0.3: scenes 1, 2 (0, 0, 1); 0.6: scene 2 (0, 1, 1); 0.95: none (0, 1, 0)
    assert [round(r["PDMS"], 6) for r in sweep] == [round(2 / 3, 6), round(1 / 3, 6), round(2 / 3, 6), round(1 / 3, 6)]
    assert [r["specialist_share"] for r in sweep] == [1.0, 2 / 3, 1 / 3, 0.0]
    assert choose_sigma(sweep) == 0.6  # best 2/3 at sigma 0 and 0.6: the larger wins
    assert choose_sigma([{"sigma": 0.2, "PDMS": 0.5}, {"sigma": 0.7, "PDMS": 0.5}]) == 0.7  # tie: fewer specialist


def test_forget_budget_hand_values():
    p = np.array([0.1, 0.5, 0.9, 0.95])
    gen = np.array([0.9, 0.9, 0.2, 0.5])
    spec = np.array([0.8, 1.0, 1.0, 0.4])  # gains on scenes 1, 2; drops on 0 and 3
    grid = gate_grid((0.0, 0.3, 0.6), 0.3)
    assert grid == (0.0, 0.3, 0.6, 1.0)  # the closed gate joins the grid under a budget
    assert gate_grid((0.0, 0.3), None) == (0.0, 0.3) and gate_grid((0.0,), 0.1, "cdf_below") == (0.0,)
    sweep = sigma_sweep(p, spec, gen, grid)
    # sigma 0: all specialist, forget 2/4; 0.3: scenes 1-3, forget 1/4; 0.6: scenes 2, 3, forget 1/4; 1.0: none, 0
    assert [r["forget"] for r in sweep] == [0.5, 0.25, 0.25, 0.0]
    pd = [r["PDMS"] for r in sweep]
    assert pd == pytest.approx([0.8, 0.825, 0.8, 0.625])
    assert choose_sigma(sweep) == 0.3  # no budget: the best PDMS
    assert choose_sigma(sweep, 0.25) == 0.3  # within budget
    assert choose_sigma(sweep, 0.1) == 1.0  # only the closed gate forgets <= 10 %
    no_closed = [r for r in sweep if r["sigma"] < 1.0]
    assert choose_sigma(no_closed, 0.1) == 0.3  # nothing within budget: the least forgetting (0.3, 0.6), best PDMS


def test_predicted_pdms_and_plan_doubt_hand_values():
    from r2se.expansion.uncertainty import plan_doubt, predicted_pdms

    big = 30.0  # sigmoid(30) = 1 to float precision; sigmoid(0) = 0.5
    # NC, DAC, TTC, C, EP: all 1 -> 1; EP 0.5 -> (5 + 2 + 2.5) / 12; NC 0.5 -> half of 1
    logits = torch.tensor([[big, big, big, big, big], [big, big, big, big, 0.0], [0.0, big, big, big, big]])
    assert torch.allclose(predicted_pdms(logits), torch.tensor([1.0, 9.5 / 12, 0.5]), atol=1e-6)
    # K = 2 members, B = 1 scene, M = 2 candidates; the generalist chose candidate 1:
    # member 0 predicts 9.5 / 12 for it, member 1 predicts 0.5 -> mean 0.6458, D = 0.3542
    m = torch.tensor([[[[big] * 5, [big, big, big, big, 0.0]]], [[[big] * 5, [0.0, big, big, big, big]]]])
    d = plan_doubt(m, torch.tensor([1]))
    assert d.shape == (1,) and abs(float(d[0]) - (1 - (9.5 / 12 + 0.5) / 2)) < 1e-6


def test_rank_under_and_top_margin_hand_values():
    from r2se.expansion.uncertainty import rank_under, top_margin

    lp = torch.log(torch.tensor([[0.5, 0.3, 0.2], [0.2, 0.2, 0.6]]))
    # row 0: candidate 2 is the third best; row 1: candidate 1 ties candidate 0 behind candidate 2 -> rank 2
    assert rank_under(lp, torch.tensor([2, 1])).tolist() == [3, 2]
    assert rank_under(lp, torch.tensor([0, 2])).tolist() == [1, 1]
    assert torch.allclose(top_margin(lp), torch.tensor([np.log(0.5 / 0.3), np.log(0.6 / 0.2)], dtype=torch.float32))
    assert top_margin(torch.log(torch.tensor([[0.4, 0.4, 0.2]]))).item() == 0.0


def test_doubt_condition_and_joint_choice_hand_values():
    from r2se.expansion.gate import choose_gate, choose_on_val

    p = np.array([0.9, 0.9, 0.9, 0.1])
    doubt = np.array([0.05, 0.4, 0.8, 0.9])
    assert decide(p, 0.5, doubt=doubt, doubt_min=0.3).tolist() == [False, True, True, False]
    assert decide(p, 0.5, doubt=doubt, doubt_min=0.0).tolist() == decide(p, 0.5).tolist()  # 0: the paper's gate
    with pytest.raises(ValueError, match="doubt"):
        decide(p, 0.5, doubt_min=0.3)
    # scene 0 is a small loss for the specialist (0.9 -> 0.8) where it barely doubts the generalist's plan;
    # scenes 1, 2 are fixes (0 -> 1) where it doubts; scene 3 has low U
    spec, gen = np.array([0.8, 1.0, 1.0, 0.5]), np.array([0.9, 0.0, 0.0, 0.5])
    sweep = sigma_sweep(p, spec, gen, (0.5, 1.0), doubt=doubt, doubt_grid=(0.0, 0.3, 0.6))
    by = {(r["sigma"], r["doubt_min"]): r for r in sweep}
    assert len(sweep) == 6
    assert abs(by[(0.5, 0.0)]["PDMS"] - (0.8 + 1 + 1 + 0.5) / 4) < 1e-12 and by[(0.5, 0.0)]["forget"] == 0.25
    assert abs(by[(0.5, 0.3)]["PDMS"] - (0.9 + 1 + 1 + 0.5) / 4) < 1e-12 and by[(0.5, 0.3)]["forget"] == 0.0
    assert abs(by[(0.5, 0.6)]["PDMS"] - (0.9 + 0 + 1 + 0.5) / 4) < 1e-12
    assert all(abs(by[(1.0, d)]["PDMS"] - 0.35) < 1e-12 for d in (0.0, 0.3, 0.6))  # the gate closed
    best = choose_gate(sweep)
    assert (best["sigma"], best["doubt_min"]) == (0.5, 0.3)
    assert choose_gate(sweep, forget_budget=0.0)["doubt_min"] == 0.3  # 0.0 forgets scene 0
    cfg = GateConfig(sigma_grid=(0.5,), forget_budget=None, doubt_grid=(0.3, 0.6))
    assert choose_on_val(p, spec, gen, cfg, doubt) == (0.5, 0.3, 0.0)
    assert choose_on_val(p, spec, gen, cfg, None) == (0.5, 0.0, 0.0)  # no doubt: U alone


def test_preference_margin_hand_values():
    from r2se.expansion.uncertainty import preference_margin

    lp = torch.log(torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.3, 0.6]]))
    # row 0: the specialist picks 0, the generalist 2: log(0.5 / 0.2); row 1: both pick 2: 0
    m = preference_margin(lp, torch.tensor([0, 2]), torch.tensor([2, 2]))
    assert torch.allclose(m, torch.tensor([np.log(0.5 / 0.2), 0.0], dtype=torch.float32))


def test_margin_condition_and_joint_choice_hand_values():
    from r2se.expansion.gate import choose_gate, choose_on_val

    p = np.array([0.9, 0.9, 0.9, 0.1])
    margin = np.array([0.01, 0.5, 2.0, 3.0])  # nats
    assert decide(p, 0.5, margin=margin, margin_min=0.1).tolist() == [False, True, True, False]
    assert decide(p, 0.5, margin=margin, margin_min=0.0).tolist() == decide(p, 0.5).tolist()  # 0: no condition
    assert decide(p, 0.0, doubt=np.array([0.9, 0.0, 0.9, 0.9]), doubt_min=0.5, margin=margin,
                  margin_min=0.1).tolist() == [False, False, True, True]  # all three conditions together
    with pytest.raises(ValueError, match="margin"):
        decide(p, 0.5, margin_min=0.1)
    # scene 0: a small loss (0.9 -> 0.8) where the specialist barely prefers its plan; scenes 1, 2: fixes (0 -> 1)
    spec, gen = np.array([0.8, 1.0, 1.0, 0.5]), np.array([0.9, 0.0, 0.0, 0.5])
    sweep = sigma_sweep(p, spec, gen, (0.5, 1.0), margin=margin, margin_grid=(0.0, 0.1, 1.0))
    by = {(r["sigma"], r["margin_min"]): r for r in sweep}
    assert len(sweep) == 6 and all(r["doubt_min"] == 0.0 for r in sweep)
    assert abs(by[(0.5, 0.0)]["PDMS"] - (0.8 + 1 + 1 + 0.5) / 4) < 1e-12 and by[(0.5, 0.0)]["forget"] == 0.25
    assert abs(by[(0.5, 0.1)]["PDMS"] - (0.9 + 1 + 1 + 0.5) / 4) < 1e-12 and by[(0.5, 0.1)]["forget"] == 0.0
    assert abs(by[(0.5, 1.0)]["PDMS"] - (0.9 + 0 + 1 + 0.5) / 4) < 1e-12
    best = choose_gate(sweep)
    assert (best["sigma"], best["margin_min"]) == (0.5, 0.1)
    cfg = GateConfig(sigma_grid=(0.5,), forget_budget=None, doubt_grid=(), margin_grid=(0.1, 1.0))
    assert choose_on_val(p, spec, gen, cfg, None, margin) == (0.5, 0.0, 0.1)
    assert choose_on_val(p, spec, gen, cfg, None, None) == (0.5, 0.0, 0.0)  # no margin given: without it
    # a tie between margins: the larger one (fewer specialist plans) wins
    tie = choose_gate(sigma_sweep(p, spec, gen, (0.5,), margin=margin, margin_grid=(0.1, 0.2)))
    assert tie["margin_min"] == 0.2


def test_r2se_planner_margin_gates_and_reports_margin():
    from r2se.adapters.ensemble import ensemble_mean
    from r2se.expansion.gate import R2SEPlanner
    from tests.planner.conftest import make_obs

    from r2se.adapters.lora import lora_layers

    ens, tail = _random_ensemble_and_tail()
    obs = make_obs(6)
    with torch.no_grad():
        for layer in lora_layers(ens.generalist):  # larger adapters: the members' plans differ from the generalist's
            layer.B.normal_(0, 4.0)
        lp, _, _ = ens.members(obs)
        mean = ensemble_mean(lp[1:])
        b = torch.arange(6)
        m = (mean[b, mean.argmax(-1)] - mean[b, lp[0].argmax(-1)]).numpy()
    assert (m >= 0).all() and (m > 0).any() and (m == 0).any()  # 0 where the two plans are the same
    thr = float(m.max()) / 2
    with torch.no_grad():
        out = R2SEPlanner(ens, tail, GateConfig(sigma=0.0, margin_min=thr))(obs)
    assert np.allclose(out.aux["margin"].numpy(), m, atol=1e-6)
    assert out.aux["use_specialist"].bool().numpy().tolist() == (m > thr).tolist()  # sigma 0: the margin decides


def test_r2se_planner_doubt_gates_and_reports_doubt():
    from r2se.expansion.gate import R2SEPlanner
    from r2se.expansion.uncertainty import plan_doubt, predicted_pdms
    from tests.planner.conftest import make_obs

    ens, tail = _random_ensemble_and_tail()
    obs = make_obs(6)
    with torch.no_grad():
        lp, heads, _ = ens.members(obs)
        d = plan_doubt(heads["subscore_logits"][1:], lp[0].argmax(-1)).numpy()
        every = 1 - predicted_pdms(heads["subscore_logits"][1:]).mean(0)  # [B, M] D of every candidate
        assert np.allclose(d, every[torch.arange(6), lp[0].argmax(-1)].numpy(), atol=1e-6)
    thr = float(np.median(d))
    with torch.no_grad():
        out = R2SEPlanner(ens, tail, GateConfig(sigma=0.0, doubt_min=thr))(obs)
    assert np.allclose(out.aux["doubt"].numpy(), d, atol=1e-6)
    assert out.aux["use_specialist"].bool().numpy().tolist() == (d > thr).tolist()  # sigma 0: doubt decides


def test_doubt_config_is_validated():
    from r2se.config import ConfigError

    with pytest.raises(ConfigError, match="doubt"):
        GateConfig(doubt_grid=(0.2, 1.0))
    with pytest.raises(ConfigError, match="doubt"):
        GateConfig(doubt_min=-0.1)
    with pytest.raises(ConfigError, match="margin"):
        GateConfig(margin_grid=(0.1, -0.5))
    with pytest.raises(ConfigError, match="margin"):
        GateConfig(margin_min=float("inf"))
    assert GateConfig(margin_grid=[1, 0.5]).margin_grid == (1.0, 0.5)


def test_agreement_hand_values():
    from r2se.expansion.gate import agreement

    plan, other, gen = np.array([3, 3, 5, 7]), np.array([3, 4, 5, 7]), np.array([1, 1, 5, 2])
    doubt = np.array([0.5, 0.9, 0.9, 0.1])
    # scene 0: agree, differ from the generalist, doubt 0.5 > 0.2; 1: disagree; 2: same as the generalist;
    # 3: agree and differ, but doubt 0.1 <= 0.2
    assert agreement(plan, other, gen, doubt, 0.2).tolist() == [True, False, False, False]
    assert agreement(plan, other, gen, doubt, 0.0).tolist() == [True, False, False, True]


def test_choose_threshold_hand_values():
    from r2se.expansion.gate import choose_threshold

    g = np.array([0.5, 0.5, 1.0, 1.0])
    sp = np.array([1.0, 0.9, 0.0, 1.0])
    uses = {0.1: np.array([True, True, True, False]),  # mean (1 + .9 + 0 + 1) / 4 = 0.725, forgets 1 of 4
            0.3: np.array([True, True, False, False]),  # (1 + .9 + 1 + 1) / 4 = 0.975, forgets none
            0.5: np.array([True, False, False, False])}  # (1 + .5 + 1 + 1) / 4 = 0.875
    assert choose_threshold(uses, sp, g, None) == 0.3
    assert choose_threshold(uses, sp, g, 0.0) == 0.3
    # a tie between 0.3 and 0.5 goes to the larger t; a tie with the closed gate goes to the closed gate
    assert choose_threshold({0.3: uses[0.5], 0.5: uses[0.5]}, sp, g, None) == 0.5
    assert choose_threshold({0.1: np.array([False, False, False, True])}, sp, g, None) is None
    # nothing within the budget: the gate stays closed
    assert choose_threshold({0.1: uses[0.1]}, sp, g, 0.1) is None


def test_choose_fallback_hand_values():
    from r2se.expansion.gate import choose_fallback

    g = np.array([0.5, 0.5, 0.5, 0.5])
    first_use = np.array([True, False, False, False])
    first = np.array([0.9, 0.5, 0.5, 0.5])  # the first gate's chain: 0.6 mean, no forgetting
    b = (np.array([True, True, False, False]), np.array([0.0, 0.9, 0.5, 0.4]))  # +0.1 on scene 1 (scene 0 stays first's)
    c = (np.array([False, True, True, True]), np.array([0.0, 0.9, 0.9, 0.0]))  # +0.1 +0.1 -0.125: forgets scene 3
    # means: None 0.6, b 0.7, c 0.6875 -> b; with no budget too (b is still the best)
    assert choose_fallback(first, first_use, g, {"b": b, "c": c}, 0.0) == "b"
    assert choose_fallback(first, first_use, g, {"b": b, "c": c}, None) == "b"
    # c alone: forgets 1 of 4 = 25 % > 10 %: the first gate alone
    assert choose_fallback(first, first_use, g, {"c": c}, 0.1) is None
    assert choose_fallback(first, first_use, g, {"c": c}, 0.25) == "c"
    # a tie with the first gate alone: None wins; a tie between two keys: the fewer plays
    same = (np.array([False, True, False, False]), np.array([0.0, 0.5, 0.5, 0.5]))
    assert choose_fallback(first, first_use, g, {"same": same}, 0.0) is None
    b2 = (np.array([True, True, True, False]), np.array([0.0, 0.9, 0.5, 0.4]))  # b's gain with one more play
    assert choose_fallback(first, first_use, g, {"b2": b2, "b": b}, 0.0) == "b"
    # nothing within the budget (the first gate forgets on scene 0 already): the least forgetting, then the best
    bad_first, one = np.array([0.4, 0.5, 0.5, 0.5]), np.array([True, False, False, False])
    x = (np.array([False, True, False, False]), np.array([0.0, 0.4, 0.5, 0.5]))  # forgets 2 of 4
    y = (np.array([False, True, False, False]), np.array([0.0, 0.9, 0.5, 0.5]))  # forgets 1 of 4, as None, but better
    assert choose_fallback(bad_first, one, g, {"x": x, "y": y}, 0.0) == "y"
    assert choose_fallback(bad_first, one, g, {"x": x}, 0.0) is None


class _FixedPolicy(torch.nn.Module):
    """A planner whose policy over a 3-entry vocabulary is given per scene (for hand values)."""

    own_plans = False

    def __init__(self, probs):
        super().__init__()
        self.register_buffer("vocabulary", torch.arange(3 * 8 * 3, dtype=torch.float32).reshape(3, 8, 3))
        self.lp = torch.log(torch.tensor(probs, dtype=torch.float32))

    def forward(self, obs):
        from r2se.planner.base import PlannerOutput

        return PlannerOutput(self.vocabulary.expand(obs.batch_size, -1, -1, -1), self.lp, {})


def test_margin_gated_planner_hand_values():
    """M_s = log pi_s(a_s) - log pi_s(a_gen): scene 0 the specialist picks entry 1 over the generalist's 0,
    log 0.7 - log 0.2 = 1.2528 nats; scene 1 both pick 1 (M = 0); scene 2 it picks 0 over 2, log 0.5 - log 0.4 =
    0.2231. With margin_min 0.5 only scene 0 gets the specialist's policy."""
    from r2se.expansion.gate import MarginGatedPlanner
    from r2se.planner.base import Observation

    gen = _FixedPolicy([[0.6, 0.3, 0.1], [0.2, 0.5, 0.3], [0.1, 0.2, 0.7]])
    spec = _FixedPolicy([[0.2, 0.7, 0.1], [0.3, 0.6, 0.1], [0.5, 0.1, 0.4]])
    obs = Observation(torch.zeros(3, 1, 2, 2), torch.zeros(3, 6))
    out = MarginGatedPlanner(gen, spec, 0.5)(obs)
    assert np.allclose(out.aux["margin"].numpy(), [np.log(0.7 / 0.2), 0.0, np.log(0.5 / 0.4)], atol=1e-6)
    assert out.aux["use_specialist"].numpy().tolist() == [1.0, 0.0, 0.0]
    assert torch.equal(out.log_probs[0], spec.lp[0]) and torch.equal(out.log_probs[1:], gen.lp[1:])
    assert out.log_probs.argmax(-1).tolist() == [1, 1, 2]
    assert MarginGatedPlanner(gen, spec, 0.2)(obs).aux["use_specialist"].numpy().tolist() == [1.0, 0.0, 1.0]
    assert MarginGatedPlanner(gen, spec, float("inf"))(obs).aux["use_specialist"].sum() == 0  # the closed gate
    with pytest.raises(ValueError, match="margin_min"):
        MarginGatedPlanner(gen, spec, -1.0)
    other = _FixedPolicy([[1 / 3] * 3] * 3)
    other.vocabulary = other.vocabulary + 1
    with pytest.raises(ValueError, match="vocabularies differ"):
        MarginGatedPlanner(gen, other, 0.5)


def test_choose_margin_gate_hand_values():
    # four val scenes; the specialist fixes scene 0 (margin 2.0) and breaks scene 3 (margin 0.4)
    g = np.array([0.0, 1.0, 1.0, 1.0])
    ft = np.array([1.0, 1.0, 1.0, 0.0])
    m = np.array([2.0, 0.0, 0.0, 0.4])
    cfg = GateConfig(margin_grid=(0.3, 0.5, 1.0), forget_budget=0.0)
    # always on (m = 0): PDMS 0.75, forget 1/4 (over budget); m = 0.3: the same; m = 0.5: PDMS 1.0, forget 0;
    # m = 1.0: the same PDMS, fewer plays -> the larger margin wins the tie
    assert choose_margin_gate(ft, g, m, cfg) == 1.0
    # a specialist that only breaks: the closed gate (inf)
    assert choose_margin_gate(np.array([0.0, 1.0, 1.0, 0.0]), g, m, cfg) == float("inf")
    # no budget, and a tie between always on and the margins: the largest margin of the best PDMS
    assert choose_margin_gate(ft, g, m, GateConfig(margin_grid=(0.3,), forget_budget=None)) == 0.3


def test_pick_system_and_forget_rate_hand_values():
    g = np.array([0.5, 0.5, 0.5, 0.5])
    assert forget_rate(np.array([0.4, 0.5, 0.6, 0.5]), g) == 0.25
    a = np.array([0.5, 0.6, 0.5, 0.5])  # mean 0.525
    b = np.array([0.4, 0.9, 0.5, 0.5])  # mean 0.575, forgets 1 of 4
    assert pick_system(a, b, g, 0.25) and not pick_system(a, b, g, 0.2) and pick_system(a, b, g, None)
    assert not pick_system(a, a.copy(), g, None)  # a tie keeps the default
    assert not pick_system(b, a, g, None)  # lower
