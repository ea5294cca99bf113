"""Ensembles of low-rank adapters (LoRA) on frozen linear layers, evaluated in one batched pass.

For a frozen generalist layer W [d_out, d_in] and member k of K (R2SE Sec. III-B):

    W_spec,k = detach(W) + (1 / r) A_k B_k,   A_k [d_in, r], B_k [r, d_out]  (as x @ W^T + x A_k B_k / r)

The input of an ensemble layer is member-major: [(K + 1) * N, ..., d_in], row block 0 the
generalist (no adapter), blocks 1..K the members. B is initialised to zero (every member starts
as the generalist, exactly), A with a seeded Kaiming-uniform draw per member.
"""

from __future__ import annotations

import fnmatch
import math

import torch
from torch import Tensor, nn


class LoRAEnsembleLinear(nn.Module):
    def __init__(self, base: nn.Linear, k: int, r: int, generator: torch.Generator | None = None):
        super().__init__()
        if type(base) is not nn.Linear:
            raise TypeError(f"LoRA targets plain nn.Linear layers, got {type(base).__name__}")
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)
        self.k, self.r = k, r
        d_in, d_out = base.in_features, base.out_features
        bound = 1.0 / math.sqrt(d_in)
        self.A = nn.Parameter(torch.empty(k, d_in, r).uniform_(-bound, bound, generator=generator))  # [K, d_in, r]
        self.B = nn.Parameter(torch.zeros(k, r, d_out))  # [K, r, d_out]
        self.stacked = False  # True while the input is member-stacked [(K + 1) * N, ..., d_in]

    def forward(self, x: Tensor) -> Tensor:
        y = nn.functional.linear(x, self.base.weight.detach(),
                                 None if self.base.bias is None else self.base.bias.detach())
        if not self.stacked:
            return y  # the generalist alone
        lead = x.shape[:-1]
        xs = x.reshape(self.k + 1, -1, x.shape[-1])  # [K + 1, N', d_in]
        delta = torch.bmm(torch.bmm(xs[1:], self.A), self.B) / self.r  # [K, N', d_out]
        ys = y.reshape(self.k + 1, -1, y.shape[-1])
        return torch.cat([ys[:1], ys[1:] + delta], dim=0).reshape(*lead, -1)


def inject(model: nn.Module, patterns: tuple[str, ...], k: int, r: int, seed: int = 0) -> list[str]:
    """Replace the nn.Linear modules whose names match any glob of ``patterns`` by LoRA ensembles.

    Returns the replaced names; raises ValueError when nothing matches (naming the patterns and
    the candidates)."""
    g = torch.Generator().manual_seed(seed)
    n_layers = len(getattr(model, "layers", []))
    patterns = tuple(p.replace("layers.-1.", f"layers.{n_layers - 1}.") for p in patterns)  # -1: the last layer
    names = [n for n, m in model.named_modules() if type(m) is nn.Linear and any(fnmatch.fnmatch(n, p) for p in patterns)]
    if not names:
        linear = [n for n, m in model.named_modules() if type(m) is nn.Linear]
        raise ValueError(f"adapter targets {list(patterns)} match no nn.Linear module; candidates: {linear[:12]} ...")
    for n in names:
        parent_name, _, child = n.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, LoRAEnsembleLinear(getattr(parent, child), k, r, generator=g))
    return names


def lora_layers(model: nn.Module) -> list[LoRAEnsembleLinear]:
    return [m for m in model.modules() if isinstance(m, LoRAEnsembleLinear)]


class stacked:
    """Context: LoRA layers of ``model`` read member-stacked input while inside."""

    def __init__(self, model: nn.Module):
        self.layers = lora_layers(model)

    def __enter__(self):
        for m in self.layers:
            m.stacked = True
        return self

    def __exit__(self, *exc):
        for m in self.layers:
            m.stacked = False
        return False


def adapter_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The trainable A, B tensors of every LoRA ensemble layer of ``model``."""
    return [p for m in lora_layers(model) for p in (m.A, m.B)]


def adapter_state(model: nn.Module) -> dict[str, Tensor]:
    """A copy of the adapter tensors of ``model`` by parameter name."""
    return {n: p.detach().clone() for n, p in model.named_parameters() if n.endswith((".A", ".B"))}


def load_adapter_state(model: nn.Module, state: dict[str, Tensor]) -> None:
    """Copy ``state`` (from :func:`adapter_state`) into the adapters of ``model``; ValueError if one is missing."""
    own = dict(model.named_parameters())
    missing = [n for n in own if n.endswith((".A", ".B")) and n not in state]
    if missing:
        raise ValueError(f"adapter state lacks {missing[:3]} (other targets or K?)")
    with torch.no_grad():
        for n, v in state.items():
            own[n].copy_(v)


def adapter_view(model: nn.Module) -> nn.Module:
    """A module holding just the adapter tensors of ``model`` (shared, not copied), for checkpoints:
    its ``state_dict`` is the adapters, ``load_state_dict`` writes into ``model``'s adapters."""

    class _Adapters(nn.Module):
        def __init__(self, params: dict[str, nn.Parameter]):
            super().__init__()
            self.p = nn.ParameterDict({n.replace(".", "__"): p for n, p in params.items()})

    return _Adapters({n: p for n, p in model.named_parameters() if n.endswith((".A", ".B"))})
