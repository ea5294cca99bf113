"""The GRPO objective against hand-computed values."""

import math

import pytest
import torch

from r2se.refine.grpo import (advantages, cost, dense_loss, group_advantages, grpo_loss, mixed_loss, reference_kl,
                             sharpen, target_loss)


def test_group_advantages_hand_values():
    adv = group_advantages(torch.tensor([[1.0, 0.0], [0.5, 0.5]]))
    s = 1 / math.sqrt(2)  # unbiased std of (1, 0)
    assert torch.allclose(adv[0], torch.tensor([0.5 / (s + 1e-4), -0.5 / (s + 1e-4)]))
    assert torch.equal(adv[1], torch.zeros(2))  # zero-variance group: no reward signal


def test_advantages_zero_mean_and_shift_invariant():
    r = torch.rand(5, 8, generator=torch.Generator().manual_seed(0))
    adv = group_advantages(r)
    assert torch.allclose(adv.mean(1), torch.zeros(5), atol=1e-6)
    assert torch.allclose(group_advantages(r + 3.0), adv, atol=1e-5)


def test_cost_is_sum_of_shortfalls():
    assert torch.allclose(cost(torch.tensor([[1.0, 1.0, 0.5, 1.0, 0.0]])), torch.tensor([1.5]))


def test_grpo_loss_value_and_gradient():
    logits = torch.zeros(1, 2, requires_grad=True)
    logp = torch.log_softmax(logits, 1)  # both candidates at log 0.5
    rewards = torch.tensor([[1.0, 0.0]])
    costs = torch.tensor([[0.0, 2.0]])
    loss, st = grpo_loss(logp, logp.detach(), rewards, costs, w_reward=1.0, lam=0.5)
    a = 0.5 / (1 / math.sqrt(2) + 1e-4)
    adv = torch.tensor([a + 0.5, -a - 0.5])  # reward advantage - lam * centred cost (-1, +1)
    assert abs(float(loss.detach()) - float(-adv.mean())) < 1e-6  # IS = 1 at the first step
    assert st["is_mean"] == 1.0 and st["zero_var_frac"] == 0.0
    loss.backward()
    # d/dz of -(1/2) sum_g adv_g log softmax(z)_g, with softmax = (0.5, 0.5)
    expected = -0.5 * (adv - adv.sum() * 0.5)
    assert torch.allclose(logits.grad[0], expected, atol=1e-6)


def test_importance_weight_and_clip():
    new = torch.log(torch.tensor([[0.8, 0.2]]))
    old = torch.log(torch.tensor([[0.4, 0.4]]))
    _, st = grpo_loss(new, old, torch.tensor([[1.0, 0.0]]), torch.zeros(1, 2), is_clip=1.5)
    assert abs(st["is_max"] - 1.5) < 1e-6 and abs(st["is_min"] - 0.5) < 1e-6  # 2.0 clipped to 1.5


def test_dense_loss_value_and_exact_policy_gradient():
    logits = torch.log(torch.tensor([[0.75, 0.25]])).requires_grad_(True)
    logp = torch.log_softmax(logits, 1)
    rewards, costs = torch.tensor([[1.0, 0.0]]), torch.zeros(1, 2)
    loss, st = dense_loss(logp, rewards, costs, w_reward=1.0, lam=0.5)
    a = 0.5 / (1 / math.sqrt(2) + 1e-4)  # standardised over the two candidates: (+a, -a)
    assert abs(float(loss.detach()) - -(0.75 * a - 0.25 * a)) < 1e-6
    assert abs(st["expected_reward"] - 0.75) < 1e-6 and st["zero_var_frac"] == 0.0
    loss.backward()
    # exact policy gradient of -sum_m pi_m A_m in the logits: -pi_j (A_j - sum_m pi_m A_m)
    mean_a = 0.75 * a - 0.25 * a
    expected = torch.tensor([-0.75 * (a - mean_a), -0.25 * (-a - mean_a)])
    assert torch.allclose(logits.grad[0], expected, atol=1e-6)


def test_dense_loss_temperature_hand_values():
    """pi = (0.8, 0.2) at T = 0.5 is (0.8^2, 0.2^2) / 0.68 = (16/17, 1/17); the logit gradient is
    -(1/T) pi_T,j (A_j - sum pi_T A)."""
    assert torch.allclose(sharpen(torch.log(torch.tensor([[0.8, 0.2]])), 0.5).exp(),
                          torch.tensor([[16 / 17, 1 / 17]]), atol=1e-6)
    logits = torch.log(torch.tensor([[0.8, 0.2]])).requires_grad_(True)
    rewards, costs = torch.tensor([[1.0, 0.0]]), torch.zeros(1, 2)
    loss, st = dense_loss(torch.log_softmax(logits, 1), rewards, costs, 1.0, 0.5, temperature=0.5)
    a = 0.5 / (1 / math.sqrt(2) + 1e-4)
    mean_a = (16 / 17) * a - (1 / 17) * a
    assert abs(float(loss.detach()) + mean_a) < 1e-6
    assert abs(st["expected_reward"] - 16 / 17) < 1e-6  # the reward of the sharpened policy
    loss.backward()
    expected = -2.0 * torch.tensor([(16 / 17) * (a - mean_a), (1 / 17) * (-a - mean_a)])
    assert torch.allclose(logits.grad[0], expected, atol=1e-5)
    lp = torch.log_softmax(torch.randn(2, 5), 1)
    assert torch.equal(sharpen(lp, 1.0), lp)  # T = 1 is the policy itself


def test_dense_loss_is_the_generalist_importance_weighted_expectation():
    """sum_m pi_gen,m (pi_m / pi_gen,m) A_m = sum_m pi_m A_m: the IS form of Eq. 11 taken exactly."""
    g = torch.Generator().manual_seed(1)
    lp = torch.log_softmax(torch.randn(3, 6, generator=g), 1)
    lp_gen = torch.log_softmax(torch.randn(3, 6, generator=g), 1)
    r, c = torch.rand(3, 6, generator=g), torch.rand(3, 6, generator=g)
    loss, _ = dense_loss(lp, r, c, 1.0, 0.5)
    adv = advantages(r, c, 1.0, 0.5)
    is_form = -(lp_gen.exp() * (lp.exp() / lp_gen.exp()) * adv).sum(1).mean()
    assert torch.allclose(loss, is_form, atol=1e-6)
    _, st = dense_loss(lp, torch.ones(3, 6), c, 1.0, 0.0)
    assert st["zero_var_frac"] == 1.0


def test_target_loss_hand_values():
    """pi_gen uniform, A = (+a, -a), tau = a / ln 3: pi* ∝ 0.5 (3, 1/3) = (0.9, 0.1); grad = pi - pi*."""
    logits = torch.zeros(1, 2, requires_grad=True)
    logp = torch.log_softmax(logits, 1)
    a = 0.5 / (1 / math.sqrt(2) + 1e-4)
    loss, st = target_loss(logp, torch.log(torch.tensor([[0.5, 0.5]])), torch.tensor([[1.0, 0.0]]),
                           torch.zeros(1, 2), w_reward=1.0, lam=0.0, tau=a / math.log(3))
    assert abs(float(loss.detach()) - math.log(2)) < 1e-6
    assert abs(st["target_reward"] - 0.9) < 1e-6 and abs(st["expected_reward"] - 0.5) < 1e-6
    loss.backward()
    assert torch.allclose(logits.grad[0], torch.tensor([0.5 - 0.9, 0.5 - 0.1]), atol=1e-6)


def test_mixed_loss_takes_each_scenes_term():
    """Scene 0 dense, scene 1 target: the mean of dense_loss on scene 0 and target_loss on scene 1, by hand.
    Both scenes: pi = (0.5, 0.5), rewards (1, 0): A = (+a, -a), a = 0.5 / (0.5 + eps) ~ 0.707."""
    logits = torch.zeros(2, 2, requires_grad=True)
    logp = torch.log_softmax(logits, 1)
    gen = torch.log(torch.full((2, 2), 0.5))
    r, c = torch.tensor([[1.0, 0.0], [1.0, 0.0]]), torch.zeros(2, 2)
    a = 0.5 / (1 / math.sqrt(2) + 1e-4)
    tau = a / math.log(3)  # pi* = (0.9, 0.1), as in test_target_loss_hand_values
    loss = mixed_loss(logp, gen, r, c, torch.tensor([False, True]), 1.0, 0.0, 1.0, tau)
    # dense on scene 0: -(0.5 a - 0.5 a) = 0; target on scene 1: -(0.9 + 0.1) log 0.5 = log 2; mean log 2 / 2
    assert abs(float(loss.detach()) - math.log(2) / 2) < 1e-6
    loss.backward()
    # logit gradients / 2 (the mean): dense -pi_j (A_j - E A) = (-a/2, +a/2); target pi - pi* = (-0.4, +0.4)
    assert torch.allclose(logits.grad, torch.tensor([[-a / 4, a / 4], [-0.2, 0.2]]), atol=1e-5)
    d, _ = dense_loss(logp, r, c, 1.0, 0.0, 1.0)
    assert torch.allclose(mixed_loss(logp, gen, r, c, torch.tensor([False, False]), 1.0, 0.0, 1.0, tau), d)
    t, _ = target_loss(logp, gen, r, c, 1.0, 0.0, tau)
    assert torch.allclose(mixed_loss(logp, gen, r, c, torch.tensor([True, True]), 1.0, 0.0, 1.0, tau), t)


def test_reference_kl_hand_values_and_gradient():
    # p = (1/2, 1/2), q = (1/4, 3/4): KL(p || q) = 1/2 ln 2 + 1/2 ln(2/3) = 0.143841...
    lp = torch.log(torch.tensor([[0.5, 0.5], [0.25, 0.75]])).requires_grad_(True)
    lq = torch.log(torch.tensor([[0.25, 0.75], [0.25, 0.75]]))
    kl = reference_kl(lp, lq)
    assert kl[0].item() == pytest.approx(0.5 * math.log(2) + 0.5 * math.log(2 / 3), abs=1e-6)
    assert kl[1].item() == pytest.approx(0.0, abs=1e-7)  # the reference itself: no divergence
    # d KL / d log p_m = p_m (log p_m - log q_m + 1); at p = q it is p_m (the normalisation's direction)
    kl.sum().backward()
    g = lp.grad
    assert g[0, 0].item() == pytest.approx(0.5 * (math.log(2) + 1), abs=1e-6)
    assert g[0, 1].item() == pytest.approx(0.5 * (math.log(2 / 3) + 1), abs=1e-6)
    assert g[1].tolist() == pytest.approx([0.25, 0.75], abs=1e-6)
