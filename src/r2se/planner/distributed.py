"""Data-parallel training over several processes, started by ``torchrun`` (DDP).

    torchrun --nproc_per_node 2 -m r2se.cli pretrain --data data/default --out runs/pretrain-ddp

Every process builds the same model from the same seed and walks the same seeded data order; each
step's global batch of B scenes is split by rank (scenes ``rank::world``), each process computes
its part of the loss, and the gradients are summed across processes before the optimizer step
(torch's ``DistributedDataParallel`` for pretraining, an all-reduce of the adapter gradients for
refinement). Each process scales its loss by (its scenes / B), so the summed gradient is the
gradient of the global batch mean, the loss a single process computes at the same batch (the
detection L1 is the exception: it is normalised by the number of matched boxes per process; the
tolerance this leaves is measured in ``tests/planner/test_distributed.py``). Only rank 0 writes
checkpoints, TensorBoard scalars and the progress bar; every rank reads the same resume checkpoint,
so the run folder must be on a file system all processes see.

Backend: gloo on the CPU, nccl on CUDA (``$R2SE_DDP_BACKEND`` names another). With ``WORLD_SIZE``
unset or 1, nothing changes: :data:`SINGLE` is a one-process world. On CUDA, ``device: cuda`` puts
each process on its own GPU, ``cuda:$LOCAL_RANK`` (:func:`rank_device`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1

    @property
    def main(self) -> bool:
        """The process that writes files and logs (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def part(self, idx: np.ndarray) -> np.ndarray:
        """This process's scenes of a global batch (every ``size``-th, from ``rank``)."""
        return idx[self.rank::self.size]

    def loss_scale(self, n_part: int, n_global: int, averaged: bool = True) -> float:
        """What the part's mean loss is multiplied by so that the gradients, averaged over processes
        (DDP; ``averaged``) or summed (:meth:`sum_gradients`), give the gradient of the global mean."""
        return n_part / max(n_global, 1) * (self.size if self.distributed and averaged else 1)

    def sum_floats(self, values: dict[str, float]) -> dict[str, float]:
        """Each value summed over processes (the same keys on every rank)."""
        if not self.distributed:
            return dict(values)
        import torch.distributed as td

        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
        td.all_reduce(t)
        return dict(zip(keys, t.tolist()))

    def sum_gradients(self, params: list[torch.Tensor]) -> None:
        """All-reduce (sum) the gradients of ``params`` in place (params without a gradient count as 0)."""
        if not self.distributed:
            return
        import torch.distributed as td

        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            td.all_reduce(p.grad)

    def barrier(self) -> None:
        if self.distributed:
            import torch.distributed as td

            td.barrier()


SINGLE = World()


def world_from_env(device: torch.device | None = None) -> World:
    """The process group torchrun describes in the environment (initialised once), or :data:`SINGLE`.
    Backend: ``$R2SE_DDP_BACKEND``, else nccl for a CUDA ``device`` and gloo otherwise."""
    size = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if size <= 1:
        return SINGLE
    import torch.distributed as td

    if not td.is_initialized():
        cuda = device is not None and device.type == "cuda"
        td.init_process_group(os.environ.get("R2SE_DDP_BACKEND") or ("nccl" if cuda else "gloo"))
    return World(td.get_rank(), td.get_world_size())


def rank_device(device: torch.device, world: World) -> torch.device:
    """Under torchrun, a CUDA device without an index becomes this process's GPU, ``cuda:$LOCAL_RANK``."""
    if world.distributed and device.type == "cuda" and device.index is None:
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0') or 0)}")
    return device
