"""K LoRA members on any planner of the contract: the generic path of model-agnostic refinement.

A planner (any :class:`r2se.planner.base.Planner`) says which of its ``nn.Linear`` modules the
members adapt with a class attribute ``adapter_targets`` (globs over module names, as
``AdapterConfig.targets``). The members run in one pass: the observation is repeated K + 1 times
along the batch (member-major; block 0 the frozen planner itself) and every adapted layer adds its
member's low-rank update to its block. That needs only that the planner keeps the batch as the
leading dimension of every adapted layer's input (true for MLPs and batch-first attention).

r2se's own generalist has a faster path (:class:`r2se.adapters.ensemble.AdapterEnsemble`: the
frozen encoder runs once, not K + 1 times).
"""

from __future__ import annotations

from torch import Tensor, nn

from r2se.adapters.lora import adapter_parameters, adapter_state, inject, load_adapter_state, stacked
from r2se.planner.base import Observation, Planner


def repeat_observation(obs: Observation, n: int) -> Observation:
    """The batch repeated ``n`` times, block-major: rows [i * B, (i + 1) * B) are block i."""
    return Observation(obs.bev.repeat(n, *([1] * (obs.bev.ndim - 1))), obs.ego_status.repeat(n, 1),
                       {k: v.repeat(n, *([1] * (v.ndim - 1))) for k, v in obs.privileged.items()})


class GenericEnsemble(nn.Module):
    """The frozen ``planner`` with K LoRA members on its ``targets`` (default ``planner.adapter_targets``)."""

    def __init__(self, planner: Planner, k: int, rank: int, seed: int = 0, targets: tuple[str, ...] | None = None):
        super().__init__()
        targets = tuple(targets or getattr(planner, "adapter_targets", ()) or ())
        if not targets:
            raise ValueError(f"{type(planner).__name__}: no adapter targets; give the planner a class attribute "
                             "adapter_targets = ('head.*', ...) (globs over its nn.Linear module names)")
        for p in planner.parameters():
            p.requires_grad_(False)
        self.planner = planner.eval()
        self.k = k
        self.targets = inject(planner, targets, k, rank, seed)

    def adapter_parameters(self) -> list[nn.Parameter]:
        return adapter_parameters(self.planner)

    def adapter_state(self) -> dict[str, Tensor]:
        return adapter_state(self.planner)

    def load_adapter_state(self, state: dict[str, Tensor]) -> None:
        load_adapter_state(self.planner, state)

    def members(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(log_probs [K + 1, B, M], candidates [B, M, 8, 3]); row 0 is the frozen planner."""
        b = obs.batch_size
        with stacked(self.planner):
            out = self.planner(repeat_observation(obs, self.k + 1))
        return out.log_probs.reshape(self.k + 1, b, -1), out.candidates[:b]
