"""Stage 1: imitation pretraining of a planner (the generalist or the ego-status MLP).

AdamW with linear warm-up and a cosine schedule (a pure function of the step), a seeded data order
per epoch ((seed, epoch) -> permutation), a checkpoint after every epoch with the optimizer state,
so an interrupted run resumes to bit-identical weights; TensorBoard scalars and a progress bar.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch

from r2se.config import ConfigError, PretrainConfig, from_dict, to_dict, to_json_dict
from r2se.planner.base import Observation, Planner
from r2se.planner.device import module_device
from r2se.planner.checkpoint import (compute_platform, git_commit, optimizer_state, read_checkpoint, same_kernels,
                                     save_checkpoint)
from r2se.planner.features import FeatureSet
from r2se.planner.losses import (CACHE_TO_HEADS, detection_loss, kl_divergence, segmentation_loss, soft_target,
                                 subscore_loss)
from r2se.planner.registry import BUILTIN, build_planner  # noqa: F401 (build_planner: re-exported)

log = logging.getLogger("r2se.pretrain")
KINDS = BUILTIN  # r2se's own planners; a user's is named module:Class (r2se.planner.registry)


def observation(fs: FeatureSet, idx: np.ndarray, privileged: bool = False) -> Observation:
    priv = {}
    if privileged:
        priv = {"expert": torch.from_numpy(fs.expert[idx]), "reference": torch.from_numpy(fs.reference[idx])}
    return Observation(torch.from_numpy(fs.bev[idx]), torch.from_numpy(fs.ego_status[idx]), priv)


def lr_at(step: int, total_steps: int, cfg: PretrainConfig) -> float:
    """Linear warm-up over ``warmup_steps`` to ``lr``, then cosine decay to ``lr_min`` at ``total_steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = min(1.0, (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps))
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * frac))


def pretrain_loss(planner: Planner, fs: FeatureSet, idx: np.ndarray, cfg: PretrainConfig,
                  scores: np.ndarray | None = None, vocab_idx: np.ndarray | None = None, forward=None,
                  step: int = 0) -> tuple[torch.Tensor, dict[str, float]]:
    """L_pretrain on the batch ``idx`` of ``fs``; ``scores`` [N, M, 7] is the score cache (or None).

    ``vocab_idx`` (vocabulary dropout, GTRS): the step sees only these entries; the soft target
    and the sub-score targets are taken on the same subset (the target renormalises over it).
    ``forward``: what runs the planner (its DistributedDataParallel wrapper under torchrun).
    A planner with ``trains_itself`` (the diffusion generalist) computes its own imitation loss from
    the expert plans, with noise drawn from a generator seeded by (cfg.seed, ``step``); it is
    reported as "kl" (the imitation term) beside its own parts."""
    dev = module_device(planner)  # the batch goes where the planner is (a no-op on the CPU)
    obs = observation(fs, idx).to(dev)
    run = forward if forward is not None else planner
    if getattr(planner, "trains_itself", False):
        g = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + int(step))
        out = run(obs, expert=torch.from_numpy(fs.expert[idx]).to(dev), generator=g)
        imi = out.aux.pop("imitation_loss")
        total = cfg.alpha * imi
        parts = {"kl": float(imi.detach()), **{k: float(out.aux.pop(k)) for k in ("focal", "l1") if k in out.aux}}
    else:
        vi = None if vocab_idx is None else torch.from_numpy(vocab_idx).to(dev)
        out = run(obs, vocab_idx=vi) if vi is not None else run(obs)
        voc = planner.vocabulary if vi is None else planner.vocabulary[vi]
        target = soft_target(voc, torch.from_numpy(fs.expert[idx]).to(dev), cfg.sigma)  # [B, M]
        imi_log_q = torch.log_softmax(out.aux["imi_logits"], dim=1)
        kl = kl_divergence(target, imi_log_q).mean()
        total = cfg.alpha * kl
        parts = {"kl": float(kl.detach())}
    if "det_boxes" in out.aux:
        cls, box = detection_loss(out.aux["det_boxes"], out.aux["det_logits"], torch.from_numpy(fs.boxes[idx]).to(dev),
                                  torch.from_numpy(fs.box_mask[idx]).to(dev), planner.box_scale)
        seg = segmentation_loss(out.aux["semantic_logits"], torch.from_numpy(fs.semantic[idx]).to(dev))
        total = total + cfg.w_det * (cls + box) + cfg.w_seg * seg
        parts.update(det_cls=float(cls.detach()), det_l1=float(box.detach()), seg=float(seg.detach()))
    if scores is not None and "subscore_logits" in out.aux:
        sc = scores[idx] if vocab_idx is None else scores[idx][:, vocab_idx]
        tgt = torch.from_numpy(sc[..., list(CACHE_TO_HEADS)]).float().to(dev)  # [B, M, 5]
        sc = subscore_loss(out.aux["subscore_logits"], tgt, torch.tensor(cfg.w_subscores, device=dev))
        total = total + sc
        parts["subscores"] = float(sc.detach())
    parts["loss"] = float(total.detach())
    return total, parts


def perception_error(planner: Planner, fs: FeatureSet, idx: np.ndarray) -> np.ndarray:
    """Per-scene perception loss [B] (detection objectness + matched L1 + segmentation BCE), no grad.

    F_per of hard-case allocation; zeros for planners without perception heads."""
    dev = module_device(planner)
    with torch.no_grad():
        out = planner(observation(fs, idx).to(dev))
        if "det_boxes" not in out.aux:
            return np.zeros(len(idx))
        fs_boxes, fs_mask = torch.from_numpy(fs.boxes[idx]).to(dev), torch.from_numpy(fs.box_mask[idx]).to(dev)
        cls, box = detection_loss(out.aux["det_boxes"], out.aux["det_logits"], fs_boxes, fs_mask, planner.box_scale,
                                  per_sample=True)
        seg = segmentation_loss(out.aux["semantic_logits"], torch.from_numpy(fs.semantic[idx]).to(dev),
                                per_sample=True)
        res = (cls + box + seg).double().cpu().numpy()
    return np.asarray(res)


def _meta(cfg: PretrainConfig, kind: str, fs: FeatureSet, epoch: int, history: list) -> dict:
    return {"kind": kind, "config": to_dict(cfg), "git_commit": git_commit(), "data_fingerprint": fs.fingerprint,
            "platform": compute_platform(), "epoch": epoch, "epochs": cfg.epochs, "history": history}


def pretrain(cfg: PretrainConfig, train: FeatureSet, vocabulary: np.ndarray, out_dir: str | Path,
             kind: str = "generalist", scores: np.ndarray | None = None, val: FeatureSet | None = None,
             progress: bool = True, stop_after_epochs: int | None = None, tensorboard: bool = True) -> Planner:
    """Train ``kind`` on ``train``; checkpoints go to ``out_dir`` (``last.safetensors`` after every epoch,
    ``model.safetensors`` at the end). Resumes from ``last.safetensors`` when its config and data match.
    ``stop_after_epochs`` stops early (to test resumption). Under torchrun, every process takes its part
    of each global batch and the gradients are summed (:mod:`r2se.planner.distributed`)."""
    from tqdm import tqdm

    from r2se.planner.device import autocast, resolve_device
    from r2se.planner.distributed import rank_device, world_from_env

    dev = resolve_device(cfg.device)
    world = world_from_env(dev)
    out_dir = Path(out_dir)
    dev = rank_device(dev, world)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    planner = build_planner(kind, vocabulary, cfg.model, cfg.seed).to(dev)
    params = [p for p in planner.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    n = len(train)
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    if world.distributed and min(cfg.batch_size, n - (steps_per_epoch - 1) * cfg.batch_size) < world.size:
        raise ConfigError(f"pretrain: {world.size} processes need at least {world.size} scenes in every batch "
                          f"(batch_size {cfg.batch_size}, {n} scenes); use fewer processes or a larger batch_size")
    start_epoch, history = 0, []
    last = out_dir / "last.safetensors"
    meta = None
    if last.exists():
        try:
            model_sd, optim_t, meta = read_checkpoint(last)
        except ValueError as exc:  # a damaged resume checkpoint: start over rather than stop
            log.warning("cannot resume from %s (%s): starting from scratch", last, exc)
    if meta is not None:
        if meta.get("config") == to_json_dict(cfg) and meta.get("data_fingerprint") == train.fingerprint \
                and meta.get("kind") == kind:
            planner.load_state_dict(model_sd)
            opt.load_state_dict(optimizer_state(optim_t, meta["optim_param_groups"]))
            start_epoch, history = int(meta["epoch"]), list(meta.get("history", []))
            if world.main:
                log.info("resuming %s from %s at epoch %d/%d", kind, last, start_epoch, cfg.epochs)
            here = compute_platform()
            if not same_kernels(meta.get("platform"), here):
                log.warning("%s was written on another compute platform (%s, here %s): the resumed weights will "
                            "not be bit-identical to an uninterrupted run", last, meta.get("platform"), here)
        else:
            log.warning("%s: config or data differ from this run; starting from scratch", last)
    writer = None
    if tensorboard and world.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "tensorboard"), purge_step=start_epoch * steps_per_epoch)
    bar = tqdm(total=total, initial=start_epoch * steps_per_epoch, desc=f"pretrain {kind}", unit="step",
               disable=not progress or not world.main)
    model = planner
    if world.distributed:  # after any resume: every rank holds the same weights; DDP sums the gradients
        model = torch.nn.parallel.DistributedDataParallel(planner, device_ids=[dev.index or 0] if dev.type == "cuda"
                                                          else None)
        log.info("pretrain: rank %d of %d, %d scenes of each batch of %d", world.rank, world.size,
                 math.ceil(cfg.batch_size / world.size), cfg.batch_size)
    weights_sc = scores if (kind == "generalist" and cfg.model.subscore_heads) else None
    for epoch in range(start_epoch, cfg.epochs):
        if stop_after_epochs is not None and epoch >= stop_after_epochs:
            break
        planner.train()
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        t0, sums = time.perf_counter(), {}
        for s in range(steps_per_epoch):
            step = epoch * steps_per_epoch + s
            batch = np.sort(order[s * cfg.batch_size:(s + 1) * cfg.batch_size])
            idx = world.part(batch)  # all of it in one process
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, cfg)
            vocab_idx = None
            if cfg.vocab_dropout > 0 and kind == "generalist":
                m = planner.m
                keep = max(2, int(round(m * (1 - cfg.vocab_dropout))))
                vocab_idx = np.sort(np.random.default_rng([cfg.seed, epoch, s, 1]).choice(m, keep, replace=False))
            with autocast(dev, cfg.amp):
                loss, parts = pretrain_loss(planner, train, idx, cfg, weights_sc, vocab_idx, forward=model, step=step)
            if world.distributed:  # DDP averages over processes: scale so that the average is the batch mean
                share = len(idx) / len(batch)
                loss = loss * world.loss_scale(len(idx), len(batch))
                parts = world.sum_floats({k: v * share for k, v in parts.items()})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            if writer is not None:
                for k, v in parts.items():
                    writer.add_scalar(f"train/{k}", v, step)
                writer.add_scalar("train/lr", opt.param_groups[0]["lr"], step)
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{parts['loss']:.3f}", kl=f"{parts['kl']:.3f}")
        dt = time.perf_counter() - t0
        rec = {"epoch": epoch + 1, **{k: round(v / steps_per_epoch, 5) for k, v in sums.items()},
               "samples_per_s": round(n / dt, 1)}
        if val is not None:
            rec.update(validate(planner, val, cfg))
            if writer is not None:
                for k in ("val_kl", "val_l2_m"):
                    writer.add_scalar(f"val/{k[4:]}", rec[k], epoch + 1)
        history.append(rec)
        if world.main:
            log.info("epoch %s", json.dumps(rec))
            save_checkpoint(last, planner, _meta(cfg, kind, train, epoch + 1, history), opt)
        world.barrier()
    bar.close()
    if writer is not None:
        writer.close()
    if len(history) == cfg.epochs and world.main:
        save_checkpoint(out_dir / "model.safetensors", planner, _meta(cfg, kind, train, cfg.epochs, history))
    world.barrier()
    planner.eval()
    return planner.cpu()  # what leaves a stage is on the CPU (r2se.planner.device)


def validate(planner: Planner, fs: FeatureSet, cfg: PretrainConfig, batch: int = 256) -> dict[str, float]:
    """Mean imitation KL and mean L2 [m] of the chosen plan to the expert (over the 8 poses)."""
    planner.eval()
    dev = module_device(planner)
    kls, l2s = [], []
    with torch.no_grad():
        for s in range(0, len(fs), batch):
            idx = np.arange(s, min(s + batch, len(fs)))
            out = planner(observation(fs, idx).to(dev))
            expert = torch.from_numpy(fs.expert[idx]).to(dev)
            if getattr(planner, "trains_itself", False):  # its own imitation loss, at fixed noise
                g = torch.Generator().manual_seed(s)
                loss = planner(observation(fs, idx).to(dev), expert=expert, generator=g).aux["imitation_loss"]
                kls.append(loss.detach().cpu().expand(len(idx)))
            else:
                tgt = soft_target(planner.vocabulary, expert, cfg.sigma)
                kls.append(kl_divergence(tgt, torch.log_softmax(out.aux["imi_logits"].float(), 1)).cpu())
            mode = planner.mode(None, out=out)
            l2s.append((mode[..., :2] - expert[..., :2]).norm(dim=-1).mean(1).cpu())
    planner.train()
    return {"val_kl": round(float(torch.cat(kls).mean()), 5), "val_l2_m": round(float(torch.cat(l2s).mean()), 4)}


def load_planner(path: str | Path, allow_nonfinite: bool = False) -> tuple[Planner, dict]:
    """A planner and its metadata from a ``r2se pretrain`` checkpoint (safetensors: the file runs no code;
    a user's planner, kind ``module:Class``, imports that module as a config naming it would).
    Refuses (CheckpointError) a checkpoint without its config, with other shapes or missing tensors,
    and, unless ``allow_nonfinite``, one with non-finite weights."""
    from r2se.planner.checkpoint import CheckpointError, check_finite

    model_sd, _, meta = read_checkpoint(path)
    for key in ("config", "kind"):
        if key not in meta:
            raise CheckpointError(f"{path}: metadata has no {key!r} (not written by r2se pretrain); retrain it")
    if "vocabulary" not in model_sd:
        raise CheckpointError(f"{path}: tensor 'model.vocabulary' missing; retrain it with r2se pretrain")
    if meta["kind"] not in BUILTIN:  # a user's planner: its module must import (errors name the module)
        from r2se.planner.registry import planner_class

        try:
            planner_class(meta["kind"])
        except ConfigError as exc:
            raise CheckpointError(f"{path}: written for the planner {meta['kind']!r}, which does not load here "
                                  f"({exc}); run from the folder it was trained in, or fix the module") from None
    try:
        cfg = from_dict(PretrainConfig, meta["config"], f"{path}: metadata config")
        planner = build_planner(meta["kind"], model_sd["vocabulary"].numpy(), cfg.model, cfg.seed)
        planner.load_state_dict(model_sd)
    except (ConfigError, ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: does not match the planner it names ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())[:300]}); retrain it with this version of r2se") from None
    if not allow_nonfinite:
        check_finite(model_sd, path)
    planner.eval()
    return planner, meta


def plan_all(planner: Planner, fs: FeatureSet, batch: int = 256) -> np.ndarray:
    """The chosen plan [N, 8, 3] of every scene of ``fs`` (eval mode, no grad)."""
    planner.eval()
    dev = module_device(planner)  # where the caller put it
    plans = []
    with torch.no_grad():
        for s in range(0, len(fs), batch):
            idx = np.arange(s, min(s + batch, len(fs)))
            obs = observation(fs, idx, privileged=planner.privileged).to(dev)
            plans.append(planner.mode(obs).double().cpu().numpy())
    return np.concatenate(plans)


# ------------------------------------------------------------------ the mining forward pass as engine tasks
_FORWARD_PLANNERS: dict = {}  # (checkpoint, mtime, size, device) -> planner, filled in each worker by its first task


def _forward_chunk(span: tuple[int, int]) -> tuple:
    """One task: (start, log_probs [n, M] float64, perception loss [n], candidates [n, M, 8, 3] float64
    or None) of scenes start .. stop."""
    from r2se.parallel import shared
    from r2se.planner.device import resolve_device

    st = shared()
    stat = Path(st["checkpoint"]).stat()  # a checkpoint rewritten in place is loaded again
    key = (st["checkpoint"], stat.st_mtime_ns, stat.st_size, st["device"])
    if key not in _FORWARD_PLANNERS:
        _FORWARD_PLANNERS.clear()
        planner, _ = load_planner(st["checkpoint"])
        _FORWARD_PLANNERS[key] = planner.to(resolve_device(st["device"])).eval()
    planner = _FORWARD_PLANNERS[key]
    saved = torch.get_num_threads()
    torch.set_num_threads(st["threads"])  # the caller's kernels, so every engine computes the same floats
    try:
        fs, idx = st["features"], np.arange(*span)
        with torch.no_grad():
            out = planner(observation(fs, idx).to(module_device(planner)))
        cand = out.candidates.double().cpu().numpy() if st["candidates"] else None
        return span[0], out.log_probs.double().cpu().numpy(), perception_error(planner, fs, idx), cand
    finally:
        torch.set_num_threads(saved)


def planner_forward(checkpoint: str | Path, fs: FeatureSet, device: str = "cpu", batch: int = 256,
                    workers: int | None = None, progress: bool = False, engine: str | None = None,
                    candidates: bool = False) -> tuple[np.ndarray, ...]:
    """(log_probs [N, M], perception loss [N]) of a checkpoint on every scene of ``fs``: mining's
    forward pass, one task per ``batch`` scenes; with ``candidates``, the candidates [N, M, 8, 3] as
    a third item (a planner with its own plans per scene).

    On the local engine the tasks run in this process (one forward pass at a time; a GPU is the way
    to speed it up: ``device``). On Ray (``engine``, or r2se.parallel.configure) they spread over
    the cluster's workers, each loading the checkpoint once and computing with this process's torch
    thread count, so the arrays are the same as the local engine's (tested)."""
    from r2se.parallel import engine_choice, run_tasks

    eng, _ = engine_choice(engine)
    spans = [(s, min(s + batch, len(fs))) for s in range(0, len(fs), batch)]
    state = {"checkpoint": str(checkpoint), "device": device, "features": fs, "threads": torch.get_num_threads(),
             "candidates": candidates}
    parts = run_tasks(_forward_chunk, spans, workers=workers if eng == "ray" else 1, desc="planner forward",
                      unit="batch", progress=progress, shared=state, engine=eng)
    parts.sort(key=lambda p: p[0])
    out = (np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))
    return out + (np.concatenate([p[3] for p in parts]),) if candidates else out
