"""Where the networks run: ``cpu``, ``cuda`` (``cuda:N``) or ``auto``, and mixed precision where it is safe.

``device`` is a field of the pretraining and refinement configs (so a resumable checkpoint records
it: another device computes other floats) and an option of ``r2se run``, ``pretrain`` and
``evaluate`` (``--device``). Features and score caches stay NumPy arrays on the host; each batch is
moved to the device as it is used, and everything that leaves a stage (checkpoints, plans, scores)
is on the CPU again.

Mixed precision (``amp: true``) runs the forward passes under ``torch.autocast`` in bfloat16 on CUDA
only; the losses, the optimizer and the weights stay float32. On the CPU it is off: the CPU has no
bfloat16 speed-up for these layers here, and the float32 path is the one every number of the
embedded default was measured with.
"""

from __future__ import annotations

import contextlib

import torch

from r2se.config import ConfigError, check_device_name

def resolve_device(name: str = "cpu") -> torch.device:
    """The torch device for a name; ``auto`` is the first CUDA device if there is one, else the CPU.
    ConfigError naming the fix when CUDA is asked for and not there."""
    check_device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r}: this torch ({torch.__version__}) sees no CUDA device; use "
                              "--device cpu (or auto), or install a CUDA build of torch on a machine with a GPU")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) here")
        return dev
    return torch.device("cpu")


def autocast(device: torch.device, amp: bool):
    """bfloat16 autocast on CUDA when ``amp``; a no-op context otherwise."""
    if amp and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (the CPU for a module without tensors)."""
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return torch.device("cpu")
