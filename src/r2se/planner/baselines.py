"""Baseline planners under the same contract as the generalist.

* :class:`ConstantVelocity`: keeps the current speed and heading (from ego status); one candidate.
* :class:`EgoStatusMLP`: AD-MLP-style, ego status only (no BEV), categorical over the vocabulary,
  trained with the same imitation KL as the generalist (a floor: what the ego's own motion predicts).
* :class:`LogReplay` (``expert`` and ``pdm_closed``): privileged reference rows that replay the
  expert's future or the PDM-Closed reference from ``Observation.privileged``; one candidate.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from r2se.planner.base import Observation, Planner, PlannerOutput

PLAN_T_S = torch.arange(1, 9, dtype=torch.float32) * 0.5  # [8] s


class ConstantVelocity(Planner):
    name = "constant_velocity"

    def forward(self, obs: Observation) -> PlannerOutput:
        v = obs.ego_status[:, 0]  # [B] m/s
        plan = torch.zeros(obs.batch_size, 1, 8, 3, device=v.device)
        plan[:, 0, :, 0] = v[:, None] * PLAN_T_S.to(v.device)
        return PlannerOutput(plan, torch.zeros(obs.batch_size, 1, device=v.device))


class LogReplay(Planner):
    """Replays a privileged plan [B, 8, 3] (``obs.privileged[key]``) as its only candidate."""

    privileged = True

    def __init__(self, key: str):
        super().__init__()
        self.key = key
        self.name = {"expert": "expert", "reference": "pdm_closed"}.get(key, key)

    def forward(self, obs: Observation) -> PlannerOutput:
        if self.key not in obs.privileged:
            raise KeyError(f"{self.name}: Observation.privileged has no {self.key!r} plans (a privileged row)")
        plan = obs.privileged[self.key].float()[:, None]  # [B, 1, 8, 3]
        return PlannerOutput(plan, torch.zeros(obs.batch_size, 1, device=plan.device))


class EgoStatusMLP(Planner):
    """MLP over ego status [B, 6] -> logits over the vocabulary [B, M] (AD-MLP's input, categorical head)."""

    name = "ego_mlp"
    adapter_targets = ("net.2", "net.4")  # the last two linear layers (r2se.refine.generic)

    def __init__(self, vocabulary: Tensor, hidden: int = 256, ego_dim: int = 6):
        super().__init__()
        self.register_buffer("vocabulary", torch.as_tensor(vocabulary, dtype=torch.float32))  # [M, 8, 3]
        m = self.vocabulary.shape[0]
        self.net = nn.Sequential(nn.Linear(ego_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, m))

    def forward(self, obs: Observation) -> PlannerOutput:
        logits = self.net(obs.ego_status)  # [B, M]
        aux = {"imi_logits": logits}
        return PlannerOutput(self.vocabulary.expand(obs.batch_size, -1, -1, -1), F.log_softmax(logits, 1), aux)
