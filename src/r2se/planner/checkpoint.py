"""Checkpoints as safetensors (loading runs no code): weights, optimizer state and JSON metadata
(format, planner kind, config, git commit, data fingerprint, compute platform, epoch). Written atomically."""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save

FORMAT = "r2se.checkpoint/1"
log = logging.getLogger("r2se.checkpoint")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, damaged, foreign, or not matching the planner)."""


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """One SHA-256 over every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().contiguous().cpu()
        h.update(f"{k}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def git_commit() -> str:
    """HEAD of the repository holding this package (+"-dirty" with uncommitted changes), else "unknown".
    Asked once per process (``git status`` takes the index lock; a run saves many checkpoints)."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def compute_platform() -> dict[str, Any]:
    """What fixes a training run's floats besides the seed and the data: torch's version, the CPU
    instruction set its kernels dispatch to (``torch.backends.cpu.get_cpu_capability()``: AVX2 and
    AVX512 round differently, so the same seed trains a different network), its thread count and
    the CPU. Runs agree bit for bit only where these agree."""
    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "threads": torch.get_num_threads(), "cpu": _cpu_model(), "machine": platform.machine()}


def same_kernels(a: dict | None, b: dict | None) -> bool:
    """Whether two ``compute_platform`` records run the same float kernels (torch version, CPU
    capability, threads); a missing record (older checkpoints) matches nothing."""
    keys = ("torch", "cpu_capability", "threads")
    return bool(a) and bool(b) and all(a.get(k) == b.get(k) for k in keys)


def save_checkpoint(path: str | Path, model: torch.nn.Module, meta: dict[str, Any],
                    optimizer: torch.optim.Optimizer | None = None) -> None:
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}  # from any device
    if optimizer is not None:
        sd = optimizer.state_dict()
        for i, st in sd["state"].items():
            for k, v in st.items():
                tensors[f"optim.{i}.{k}"] = torch.as_tensor(v).detach().cpu().clone().contiguous()
        meta = {**meta, "optim_param_groups": sd["param_groups"]}
    from r2se.data.io import atomic_write_bytes

    data = save(tensors, metadata={"r2se": json.dumps({"format": FORMAT, **meta}),
                                   "sha256": tensors_sha256(tensors)})
    atomic_write_bytes(path, data)


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict]:
    """(model state, optimizer tensors, metadata) of a checkpoint, its checksum verified;
    :class:`CheckpointError` naming the file otherwise."""
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = f.metadata() or {}
            meta = json.loads(raw.get("r2se", "{}"))
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint not found") from None
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({type(exc).__name__}: "
                              f"{str(exc)[:200]}); the file is damaged or foreign: retrain or restore it") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise CheckpointError(f"{path}: metadata field 'format' is {got!r}, expected {FORMAT!r} "
                              f"(write checkpoints with r2se pretrain)")
    want = raw.get("sha256")
    if want is None:
        log.warning("%s: no checksum (written before checksums existed); its tensors are not verified", path)
    elif tensors_sha256(tensors) != want:
        raise CheckpointError(f"{path}: checksum mismatch: the tensors changed after the file was written (a damaged "
                              "copy?); retrain or restore it")
    model = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    optim = {k[len("optim."):]: v for k, v in tensors.items() if k.startswith("optim.")}
    return model, optim, meta


def check_finite(state: dict[str, torch.Tensor], path: str | Path) -> None:
    """CheckpointError if any floating tensor holds NaN or inf (a diverged training run)."""
    for k, v in state.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise CheckpointError(f"{path}: tensor {k!r} holds non-finite weights (NaN or inf): the training run "
                                  "diverged; retrain (e.g. with a lower lr) before evaluating it")


def optimizer_state(optim_tensors: dict[str, torch.Tensor], param_groups: list) -> dict:
    state: dict[int, dict] = {}
    for k, v in optim_tensors.items():
        i, name = k.split(".", 1)
        state.setdefault(int(i), {})[name] = v
    return {"state": state, "param_groups": param_groups}
