"""The pretraining math against hand-computed values."""

import math

import numpy as np
import torch

from r2se.config import PretrainConfig
from r2se.planner.imitation import lr_at
from r2se.planner.losses import (detection_loss, kl_divergence, match_detections, segmentation_loss, soft_target,
                                 subscore_loss)


def test_soft_target_hand_values():
    vocab = torch.zeros(2, 8, 3)
    vocab[1, 0, 0] = 1.0  # entry 1 is 1 m off at one pose: squared distance 1
    expert = torch.zeros(1, 8, 3)
    p = soft_target(vocab, expert, sigma=0.5)  # softmax([0, -2])
    assert torch.allclose(p, torch.tensor([[0.8807971, 0.1192029]]), atol=1e-6)
    vocab[1, 3, 2] = 1.0  # heading counts too (GTRS): squared distance 2 -> softmax([0, -4])
    p = soft_target(vocab, expert, sigma=0.5)
    assert torch.allclose(p[0, 1], torch.tensor(math.exp(-4) / (1 + math.exp(-4))), atol=1e-7)


def test_kl_hand_values():
    p = torch.tensor([[0.5, 0.5], [1.0, 0.0]])
    log_q = torch.log(torch.tensor([[0.25, 0.75], [0.5, 0.5]]))
    kl = kl_divergence(p, log_q)
    # 0.5 ln 2 + 0.5 ln(2/3) = 0.1438410; ln 2 with 0 log 0 = 0
    assert torch.allclose(kl, torch.tensor([0.1438410, 0.6931472]), atol=1e-6)
    assert float(kl_divergence(p, p.clamp_min(1e-30).log())[0]) == 0.0


def test_kl_gradient_is_q_minus_p():
    logits = torch.tensor([[0.0, 1.0, -1.0]], requires_grad=True)
    p = torch.tensor([[0.2, 0.3, 0.5]])
    kl_divergence(p, torch.log_softmax(logits, 1)).sum().backward()
    assert torch.allclose(logits.grad, torch.softmax(logits, 1).detach() - p, atol=1e-6)


def test_hungarian_matching_and_detection_loss():
    preds = np.array([[0.0, 0.0], [5.0, 5.0]])
    r, c = match_detections(preds, np.zeros(2), np.array([[5.0, 4.5]]))
    assert r.tolist() == [1] and c.tolist() == [0]
    scale = torch.ones(6)
    gt = torch.zeros(1, 2, 6)
    gt[0, 0] = torch.tensor([4.0, 1.0, 1.0, 0.0, 4.5, 2.0])
    mask = torch.tensor([[True, False]])
    pred = torch.zeros(1, 2, 6)
    pred[0, 1] = gt[0, 0] + torch.tensor([0.5, 0, 0, 0, 0, 0])  # query 1 is 0.5 off
    cls, l1 = detection_loss(pred, torch.zeros(1, 2), gt, mask, scale)
    assert abs(float(cls) - math.log(2)) < 1e-6  # logits 0: BCE = ln 2 for both targets
    assert abs(float(l1) - 0.5) < 1e-6


def test_segmentation_and_subscore_bce():
    assert abs(float(segmentation_loss(torch.zeros(1, 3, 4, 4), torch.ones(1, 3, 4, 4))) - math.log(2)) < 1e-6
    w = torch.tensor([3.0, 3.0, 2.0, 1.0, 1.0])
    sc = subscore_loss(torch.zeros(2, 4, 5), torch.ones(2, 4, 5), w)
    assert abs(float(sc) - 10 * math.log(2)) < 1e-5


def test_lr_schedule():
    cfg = PretrainConfig(lr=1e-3, lr_min=1e-5, warmup_steps=10)
    assert lr_at(0, 110, cfg) == 1e-4  # (0 + 1) / 10 of the peak
    assert lr_at(10, 110, cfg) == 1e-3
    assert abs(lr_at(60, 110, cfg) - (1e-5 + 0.5 * (1e-3 - 1e-5))) < 1e-12  # halfway: cosine = 0
    assert abs(lr_at(110, 110, cfg) - 1e-5) < 1e-12
