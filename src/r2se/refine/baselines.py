"""Refinement baselines on the same RL set and epochs as R2SE (the paper's comparison of adaptation methods).

* ``ft_imitation``: full fine-tuning, every parameter, with the pretraining objective (imitation KL,
  perception, sub-score BCE) on the RL set;
* ``ft_rl``: full fine-tuning with R2SE's refinement objective (dense GRPO reward and cost over every
  cached candidate + alpha x masked imitation KL), one model instead of K adapter members;
* ``ewc``: ``ft_rl`` + (lambda / 2) sum_i F_i (theta_i - theta0_i)^2, F the diagonal Fisher of the
  pretraining loss at the generalist, estimated on ``fisher_batches`` training batches and divided by
  its mean (so lambda is relative to an average parameter);
* ``dynamic`` (LoRD-like): the hard cases clustered (k-means on the generalist's pooled encoder
  tokens) into C clusters, one single-member LoRA adapter per cluster trained on the RL scenes nearest
  its centroid, and a nearest-centroid classifier (the C centroids and the centroid of the normal
  training scenes) choosing at test time: a hard cluster's adapter, or the generalist.

All use the generalist of a run and its score cache; the result is a planner (or a chooser) whose test
choices are scored from the test score cache. Not tuned on val beyond ``lr`` (a tenth of pretraining's);
the report says so.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch

from r2se.config import PretrainConfig, RefineConfig, from_dict
from r2se.planner.features import FeatureSet
from r2se.planner.imitation import load_planner, observation, pretrain_loss
from r2se.planner.losses import kl_divergence, soft_target
from r2se.refine.grpo import COST_COLS, PDMS_COL, cost, dense_loss
from r2se.refine.trainer import expert_target_pdms, imitation_weights

log = logging.getLogger("r2se.refine")
METHODS = ("ft_imitation", "ft_rl", "ewc", "dynamic")


def finetune_origin(generalist_path: str | Path, rl_index) -> dict:
    """What a kept fine-tuning started from: the generalist checkpoint's and the RL set's SHA-256 (recorded in its
    weights' metadata, ``finetuned.from``; a kept model whose origin differs is stale)."""
    import hashlib

    rl = np.ascontiguousarray(np.asarray(rl_index, dtype=np.int64))
    return {"generalist_sha256": hashlib.sha256(Path(generalist_path).read_bytes()).hexdigest(),
            "rl_index_sha256": hashlib.sha256(rl.tobytes()).hexdigest()}


def finetune_and_keep(path: str | Path, method: str, cfg: RefineConfig, generalist_path: str | Path, fs: FeatureSet,
                      rl_index: np.ndarray, scores: np.ndarray, hard_index: np.ndarray, lr: float,
                      ewc_lambda: float = 0.0, progress: bool = False):
    """:func:`finetune`, its weights kept at ``path`` with the generalist's metadata plus the fine-tuning's
    (``finetuned``: method, lr, ewc_lambda, history and :func:`finetune_origin`); (planner, history)."""
    from r2se.planner.checkpoint import read_checkpoint, save_checkpoint

    planner, hist = finetune(method, cfg, generalist_path, fs, rl_index, scores, hard_index, lr=lr,
                             ewc_lambda=ewc_lambda, progress=progress)
    meta = {k: v for k, v in read_checkpoint(generalist_path)[2].items() if k != "format"} | {
        "finetuned": {"method": method, "lr": lr, "ewc_lambda": ewc_lambda, "history": hist,
                      "from": finetune_origin(generalist_path, rl_index)}}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, planner, meta)
    return planner, hist


def fisher_diagonal(planner, fs: FeatureSet, pcfg: PretrainConfig, scores: np.ndarray, batches: int = 8,
                    batch_size: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of the pretraining loss [per parameter], mean of squared batch gradients, /mean."""
    rng = np.random.default_rng([seed, 11])
    params = {n: p for n, p in planner.named_parameters() if p.requires_grad}
    fisher = {n: torch.zeros_like(p) for n, p in params.items()}
    planner.train()
    for _ in range(batches):
        idx = np.sort(rng.choice(len(fs), min(batch_size, len(fs)), replace=False))
        loss, _ = pretrain_loss(planner, fs, idx, pcfg, scores)
        grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
        for (n, _), g in zip(params.items(), grads):
            if g is not None:
                fisher[n] += g.detach() ** 2 / batches
    planner.eval()
    mean = torch.cat([f.flatten() for f in fisher.values()]).mean().clamp_min(1e-30)
    return {n: f / mean for n, f in fisher.items()}


def finetune(method: str, cfg: RefineConfig, generalist_path: str | Path, fs: FeatureSet, rl_index: np.ndarray,
             scores: np.ndarray, hard_index: np.ndarray, lr: float = 2e-4, ewc_lambda: float = 1.0,
             progress: bool = False):
    """(fine-tuned planner, history) for ``method`` in ft_imitation | ft_rl | ewc (see the module docstring)."""
    from tqdm import tqdm

    if method not in ("ft_imitation", "ft_rl", "ewc"):
        raise ValueError(f"method {method!r}: ft_imitation, ft_rl or ewc")
    torch.set_num_threads(cfg.threads)
    planner, meta = load_planner(generalist_path)
    pcfg = from_dict(PretrainConfig, meta["config"])
    theta0 = {n: p.detach().clone() for n, p in planner.named_parameters()}
    fisher = fisher_diagonal(planner, fs, pcfg, scores, seed=cfg.seed) if method == "ewc" else None
    torch.manual_seed(cfg.seed)
    params = [p for p in planner.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    vocab = planner.vocabulary
    is_hard = np.zeros(len(fs), dtype=bool)
    is_hard[np.asarray(hard_index, dtype=np.int64)] = True
    w_imi = imitation_weights(expert_target_pdms(vocab.numpy(), fs.expert, scores), is_hard, cfg)
    rl = np.asarray(rl_index, dtype=np.int64)
    steps = math.ceil(len(rl) / cfg.batch_size)
    history = []
    bar = tqdm(total=cfg.epochs * steps, desc=f"baseline {method}", unit="step", disable=not progress)
    for epoch in range(cfg.epochs):
        order = np.random.default_rng([cfg.seed, epoch, 5]).permutation(rl)
        planner.train()
        sums: dict[str, float] = {}
        for s in range(steps):
            idx = np.sort(order[s * cfg.batch_size:(s + 1) * cfg.batch_size])
            if method == "ft_imitation":
                loss, parts = pretrain_loss(planner, fs, idx, pcfg, scores)
            else:
                out = planner(observation(fs, idx))
                sub = torch.from_numpy(scores[idx]).float()
                l_rl, st = dense_loss(out.log_probs, sub[..., PDMS_COL], cost(sub[..., list(COST_COLS)]),
                                      cfg.w_reward, cfg.lam, cfg.rl_temperature)
                target = soft_target(vocab, torch.from_numpy(fs.expert[idx]), pcfg.sigma)
                imi = torch.log_softmax(out.aux["imi_logits"], dim=1)
                l_kl = (torch.from_numpy(w_imi[idx]) * kl_divergence(target, imi)).mean()
                loss = l_rl + cfg.alpha_pretrain * l_kl
                parts = {"rl": float(l_rl.detach()), "kl": float(l_kl.detach()), **st}
                if fisher is not None:
                    pen = sum((fisher[n] * (p - theta0[n]) ** 2).sum() for n, p in planner.named_parameters()
                              if n in fisher)
                    loss = loss + 0.5 * ewc_lambda * pen
                    parts["ewc"] = float(pen.detach())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for k, v in {"loss": float(loss.detach()), **parts}.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(1)
        history.append({"epoch": epoch + 1, **{k: round(v / steps, 5) for k, v in sums.items()}})
        log.info("baseline %s epoch %s", method, history[-1])
    bar.close()
    planner.eval()
    return planner, history


def trainable_parameters(module: torch.nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad))


def embeddings(planner, fs: FeatureSet, batch: int = 256) -> np.ndarray:
    """The generalist's pooled encoder tokens [N, d] (what the dynamic network's classifier sees)."""
    out = []
    with torch.no_grad():
        for s in range(0, len(fs), batch):
            tokens, ego, _ = planner.encode(observation(fs, np.arange(s, min(s + batch, len(fs)))))
            out.append(torch.cat([tokens.mean(1), ego], dim=1).double().numpy())
    return np.concatenate(out)


def dynamic_clusters(emb_train: np.ndarray, hard_index: np.ndarray, n_clusters: int = 4, seed: int = 0):
    """(centroids [C + 1, d]: C hard-case clusters then the normal scenes' centroid, scale [d]) by k-means."""
    from scipy.cluster.vq import kmeans2

    scale = emb_train.std(axis=0) + 1e-9
    z = emb_train / scale
    hard = np.asarray(hard_index, dtype=np.int64)
    c = min(n_clusters, len(hard))
    cent, _ = kmeans2(z[hard], c, seed=np.random.default_rng([seed, 3]), minit="++")
    normal = np.setdiff1d(np.arange(len(z)), hard)
    return np.vstack([cent, z[normal].mean(axis=0)]), scale


def nearest(z: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    return ((z[:, None] - centroids[None]) ** 2).sum(-1).argmin(1)

