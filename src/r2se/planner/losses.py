"""The pretraining losses as pure functions (each with a hand-computed test).

L_pretrain = w_det L_det + w_seg L_seg + alpha KL(pi_exp || pi_theta) + sum_k w_k BCE(sub-score k)

* soft target (GTRS ``hydra_kd_imi_agent_loss``): pi_exp,i = softmax_i(-sum_t sum_{x,y,h} (V_i,t - tau_t)^2 / sigma)
* KL(p || q) = sum_i p_i (log p_i - log q_i), with 0 log 0 = 0
* detection: DETR-style Hungarian matching (scipy) on L1 box cost + objectness, then BCE on
  objectness and L1 on the matched, scaled boxes
* segmentation: per-pixel BCE over the semantic channels
* sub-scores: BCE with soft labels (the score cache's NC, DAC, TTC, C, EP of every vocabulary entry)
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

# columns of the score cache (NC, DAC, DDC, TTC, EP, C, PDMS) feeding the heads NC, DAC, TTC, C, EP
CACHE_TO_HEADS = (0, 1, 3, 5, 4)


def soft_target(vocabulary: Tensor, expert: Tensor, sigma: float) -> Tensor:
    """pi_exp [B, M] from the vocabulary [M, 8, 3] and expert plans [B, 8, 3]; sigma in [m^2 + rad^2]."""
    d2 = ((vocabulary[None] - expert[:, None]) ** 2).sum(dim=(2, 3))  # [B, M]
    return torch.softmax(-d2 / sigma, dim=1)


def kl_divergence(p: Tensor, log_q: Tensor) -> Tensor:
    """KL(p || q) per row [B] for a target distribution p [B, M] and log-probabilities log_q [B, M]."""
    log_p = torch.where(p > 0, p.clamp_min(1e-30).log(), torch.zeros_like(p))
    return (p * (log_p - log_q)).sum(dim=1)


def match_detections(pred_boxes: np.ndarray, pred_logits: np.ndarray, gt_boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of Q predictions to G ground-truth boxes (all scaled): (pred_idx, gt_idx).

    Cost = L1 distance of the boxes - sigmoid(objectness) (DETR's class term)."""
    if len(gt_boxes) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    cost = np.abs(pred_boxes[:, None] - gt_boxes[None]).sum(-1) - 1.0 / (1.0 + np.exp(-pred_logits))[:, None]
    rows, cols = linear_sum_assignment(cost)
    return rows.astype(np.int64), cols.astype(np.int64)


def detection_loss(pred_boxes: Tensor, pred_logits: Tensor, gt_boxes: Tensor, gt_mask: Tensor,
                   box_scale: Tensor, per_sample: bool = False) -> tuple[Tensor, Tensor]:
    """(objectness BCE, matched L1) for predictions [B, Q, 6] / [B, Q] and targets [B, A, 6] / [B, A].

    Batch means (L1 over all matched boxes of the batch), or per-sample values [B] with ``per_sample``."""
    pb = pred_boxes / box_scale
    gb = gt_boxes / box_scale
    n_b = pb.shape[0]
    pb_np, pl_np = pb.detach().float().cpu().numpy(), pred_logits.detach().float().cpu().numpy()
    gb_np, mask_np = gb.detach().float().cpu().numpy(), gt_mask.cpu().numpy().astype(bool)
    # the matching runs per sample (scipy); the loss on all matched pairs of the batch at once:
    # (sample, prediction, ground truth) index triples [P]
    bi, qi, ai = [], [], []
    for b in range(n_b):
        gt_idx = np.flatnonzero(mask_np[b])
        r, c = match_detections(pb_np[b], pl_np[b], gb_np[b, gt_idx])
        bi.append(np.full(len(r), b, dtype=np.int64))
        qi.append(r)
        ai.append(gt_idx[c])
    b_t, q_t, a_t = (torch.from_numpy(np.concatenate(x)).to(pb.device) for x in (bi, qi, ai))
    target = torch.zeros_like(pred_logits)
    target[b_t, q_t] = 1.0
    diff = (pb[b_t, q_t] - gb[b_t, a_t]).abs()  # [P, 6], the rows of sample b contiguous
    counts = [len(x) for x in bi]
    ends = np.cumsum(counts)
    # each sample's sum over its own [n, 6] block, as a per-sample loop takes it (the same floats)
    l1 = torch.stack([diff[e - n:e].sum() if n else diff.new_zeros(()) for n, e in zip(counts, ends)])  # [B]
    n_gt = torch.as_tensor(counts, dtype=pred_logits.dtype, device=pb.device)  # [B] matched boxes per sample
    cls = F.binary_cross_entropy_with_logits(pred_logits, target, reduction="none").mean(dim=1)  # [B]
    if per_sample:
        return cls, l1 / n_gt.clamp_min(1)
    return cls.mean(), l1.sum() / n_gt.sum().clamp_min(1)


def segmentation_loss(logits: Tensor, target: Tensor, per_sample: bool = False) -> Tensor:
    """Per-pixel BCE of semantic logits [B, S, H, W] against a binary map [B, S, H, W] (mean, or [B])."""
    bce = F.binary_cross_entropy_with_logits(logits, target.float(), reduction="none")
    return bce.flatten(1).mean(1) if per_sample else bce.mean()


def subscore_loss(logits: Tensor, targets: Tensor, weights: Tensor) -> Tensor:
    """sum_k w_k mean BCE(logits[..., k], targets[..., k]) for logits / soft targets [B, M, 5]."""
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none").mean(dim=(0, 1))  # [5]
    return (bce * weights).sum()
