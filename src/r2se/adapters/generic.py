"""K LoRA members on any planner of the contract: the generic path of model-agnostic refinement.

The adapter API a planner (any :class:`r2se.planner.base.Planner`) implements:

* ``adapter_targets`` (class attribute, required): globs over the names of its ``nn.Linear``
  modules that the members adapt (as ``AdapterConfig.targets``).
* ``frozen_prefix(obs) -> Tensor [B, ...]`` and ``forward_from_prefix(prefix) -> PlannerOutput``
  (optional, for speed): the planner split where the first adapted layer begins. The prefix is
  computed once per scene (refinement precomputes it for the whole RL set) and only the suffix
  runs per member. Checked: no adapted layer may run inside ``frozen_prefix``, and the split
  must reproduce ``forward``.

Without the split the members run in one pass over the whole planner: the observation is repeated
K + 1 times along the batch (member-major; block 0 the frozen planner itself) and every adapted
layer adds its member's low-rank update to its block. That needs only that the planner keeps the
batch as the leading dimension of every adapted layer's input (true for MLPs and batch-first
attention). r2se's own generalist has its own split (:class:`r2se.adapters.ensemble.AdapterEnsemble`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from r2se.adapters.lora import (LoRAEnsembleLinear, adapter_parameters, adapter_state, inject, load_adapter_state,
                                stacked)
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

    @property
    def has_prefix(self) -> bool:
        return callable(getattr(self.planner, "frozen_prefix", None)) and \
            callable(getattr(self.planner, "forward_from_prefix", None))

    def prefix(self, obs: Observation) -> Tensor:
        """The frozen part of the planner on ``obs`` [B, ...], no grad; ValueError if an adapted layer runs in it."""
        fired: list[str] = []
        hooks = [m.register_forward_hook(lambda mod, i, o, n=n: fired.append(n))
                 for n, m in self.planner.named_modules() if isinstance(m, LoRAEnsembleLinear)]
        try:
            with torch.no_grad():
                p = self.planner.frozen_prefix(obs)
        finally:
            for h in hooks:
                h.remove()
        if fired:
            raise ValueError(f"{type(self.planner).__name__}.frozen_prefix runs the adapted layers {sorted(set(fired))}; "
                             "the prefix must end before the first adapter target")
        return p

    def check_prefix(self, obs: Observation) -> None:
        """The split (prefix, suffix) reproduces ``forward`` on ``obs`` (ValueError otherwise)."""
        with torch.no_grad():
            whole = self.planner(obs).log_probs
            split = self.planner.forward_from_prefix(self.prefix(obs)).log_probs
        if whole.shape != split.shape or not torch.allclose(whole, split, atol=1e-5, rtol=1e-4):
            raise ValueError(f"{type(self.planner).__name__}: forward_from_prefix(frozen_prefix(obs)) differs from "
                             "forward(obs); fix the split or remove it (the generic path then runs the whole planner)")

    def members_from_prefix(self, prefix: Tensor) -> tuple[Tensor, Tensor]:
        """(log_probs [K + 1, B, M], candidates [B, M, 8, 3]) from a prefix [B, ...] (gradient to the adapters)."""
        b = prefix.shape[0]
        with stacked(self.planner):
            out = self.planner.forward_from_prefix(prefix.repeat(self.k + 1, *([1] * (prefix.ndim - 1))))
        return out.log_probs.reshape(self.k + 1, b, -1), out.candidates[:b]

    def member_plans(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(log_probs [K + 1, B, A], candidates [K + 1, B, A, 8, 3]): every member's own candidates, for a
        planner whose candidates the adapters change (``own_plans``); row 0 is the frozen planner."""
        b = obs.batch_size
        with stacked(self.planner):
            out = self.planner(repeat_observation(obs, self.k + 1))
        return out.log_probs.reshape(self.k + 1, b, -1), out.candidates.reshape(self.k + 1, b, *out.candidates.shape[1:])

    def members(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(log_probs [K + 1, B, M], candidates [B, M, 8, 3]); row 0 is the frozen planner."""
        if self.has_prefix:
            return self.members_from_prefix(self.prefix(obs))
        lp, cand = self.member_plans(obs)
        return lp, cand[0]
