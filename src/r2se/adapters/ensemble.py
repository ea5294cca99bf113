"""The specialist: K LoRA adapter members over one frozen generalist, evaluated in one batched pass.

``AdapterEnsemble.members(obs)`` runs the (frozen) encoder once and the planning head once on a
member-stacked batch: log_probs [K + 1, B, M], row 0 the generalist, rows 1..K the members.
Planners under the contract:

* :class:`Specialist`: the ensemble mean policy pi_spec = (1/K) sum_k pi_{theta + dtheta_k} (Eq. 17);
* :class:`r2se.expansion.gate.R2SEPlanner`: the gated choice between specialist and generalist.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from r2se.adapters.lora import adapter_parameters, adapter_state, inject, load_adapter_state, stacked
from r2se.config import AdapterConfig
from r2se.planner.base import Observation, Planner, PlannerOutput
from r2se.planner.model import Generalist


class AdapterEnsemble(nn.Module):
    def __init__(self, generalist: Generalist, cfg: AdapterConfig = AdapterConfig()):
        super().__init__()
        for p in generalist.parameters():
            p.requires_grad_(False)
        self.generalist = generalist.eval()
        self.cfg = cfg
        self.targets = inject(generalist, cfg.targets, cfg.k, cfg.rank, cfg.seed)
        generalist.stack_from = stack_start(self.targets, len(generalist.layers))

    @property
    def k(self) -> int:
        return self.cfg.k

    def adapter_parameters(self) -> list[nn.Parameter]:
        return adapter_parameters(self.generalist)

    def adapter_state(self) -> dict[str, Tensor]:
        return adapter_state(self.generalist)

    def load_adapter_state(self, state: dict[str, Tensor]) -> None:
        load_adapter_state(self.generalist, state)

    def members(self, obs: Observation) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """(log_probs [K + 1, B, M], head outputs [K + 1, B, ...], perception aux of the generalist)."""
        b = obs.batch_size
        with torch.no_grad():  # the encoder is frozen and carries no adapters
            tokens, ego, aux = self.generalist.encode(obs)
        with stacked(self.generalist):
            log_probs, heads = self.generalist.plan(tokens, ego, members=self.k + 1)
        k1 = self.k + 1
        return (log_probs.reshape(k1, b, -1), {n: v.reshape(k1, b, *v.shape[1:]) for n, v in heads.items()}, aux)


def stack_start(targets: list[str], n_layers: int) -> int:
    """The first planning-head position an adapter touches (see ``Generalist.stack_from``)."""
    def pos(name: str) -> int:
        if name.startswith("layers."):
            return int(name.split(".")[1])
        if name.startswith(("imi_head", "score_head", "norm_out")):
            return n_layers
        if name.startswith("status_to_query"):
            return -1
        raise ValueError(f"adapter target {name!r} is not in the planning head (status_to_query, layers.*, "
                         f"imi_head, score_head)")
    return min(pos(n) for n in targets)


def ensemble_mean(member_log_probs: Tensor) -> Tensor:
    """log of the mean policy, log (1/K) sum_k pi_k, from member log_probs [K, B, M] -> [B, M]."""
    return torch.logsumexp(member_log_probs, dim=0) - math.log(member_log_probs.shape[0])


class Specialist(Planner):
    """The ensemble mean policy (no gate): R2SE's ID 4 row."""

    name = "specialist"

    def __init__(self, ensemble: AdapterEnsemble):
        super().__init__()
        self.ensemble = ensemble

    def forward(self, obs: Observation) -> PlannerOutput:
        lp, _, _ = self.ensemble.members(obs)
        mean = ensemble_mean(lp[1:])  # [B, M]
        cand = self.ensemble.generalist.vocabulary.expand(obs.batch_size, -1, -1, -1)
        return PlannerOutput(cand, mean, {"member_log_probs": lp[1:].transpose(0, 1)})  # [B, K, M]


def merged_member(ensemble: AdapterEnsemble, k: int) -> Generalist:
    """A standalone copy of the generalist with member k's adapters merged into its weights
    (W' = W + (1/r) (A_k B_k)^T), or the plain generalist for k = 0. For export and for checking
    the batched forward against a loop over members."""
    import copy

    from r2se.adapters.lora import LoRAEnsembleLinear

    model = copy.deepcopy(ensemble.generalist)
    for name, mod in list(model.named_modules()):
        if isinstance(mod, LoRAEnsembleLinear):
            lin = copy.deepcopy(mod.base)
            if k > 0:
                with torch.no_grad():
                    lin.weight += (mod.A[k - 1] @ mod.B[k - 1]).T / mod.r
            parent_name, _, child = name.rpartition(".")
            setattr(model.get_submodule(parent_name) if parent_name else model, child, lin)
    return model.eval()
