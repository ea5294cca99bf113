"""A planner written by a user, outside the r2se package, refined by r2se's generic path.

It pools the sensor raster to a 4 x 4 grid, appends the ego status and scores every entry of a
trajectory vocabulary with an MLP: a categorical planner of r2se's contract
(``r2se.planner.base.Planner``). ``adapter_targets`` names the nn.Linear modules that the LoRA
members adapt.

    # the whole pipeline (pretrain, mine, refine, calibrate, evaluate, report), from the repository root:
    r2se run --set planner=examples.my_planner:PooledBevPlanner --out runs/pooled-s0

    # or by hand, from Python:
    from examples.my_planner import PooledBevPlanner
    planner = PooledBevPlanner(vocabulary)           # vocabulary [M, 8, 3]
    # imitation-train it (any loop), then refine it:
    from r2se.refine.generic import refine_any
    ensemble, history = refine_any(cfg, planner, features, rl_index, scores, vocabulary)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from r2se.planner.base import Observation, Planner, PlannerOutput


class PooledBevPlanner(Planner):
    name = "pooled_bev"
    adapter_targets = ("head.*",)  # the LoRA members adapt the scoring head's linear layers

    def __init__(self, vocabulary, channels: int = 6, ego_dim: int = 6, hidden: int = 128):
        super().__init__()
        self.register_buffer("vocabulary", torch.as_tensor(vocabulary, dtype=torch.float32))  # [M, 8, 3]
        m = self.vocabulary.shape[0]
        self.trunk = nn.Sequential(nn.Linear(channels * 16 + ego_dim, hidden), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, m))

    def forward(self, obs: Observation) -> PlannerOutput:
        return self.forward_from_prefix(self.frozen_prefix(obs))

    # optional, for speed: the split where the first adapted layer (head.*) begins. Refinement computes
    # the prefix once per scene and runs only the head per LoRA member (r2se.adapters.generic).
    def frozen_prefix(self, obs: Observation) -> torch.Tensor:
        pooled = F.adaptive_avg_pool2d(obs.bev, 4).flatten(1)  # [B, C * 16]
        return self.trunk(torch.cat([pooled, obs.ego_status], dim=1))  # [B, hidden]

    def forward_from_prefix(self, prefix: torch.Tensor) -> PlannerOutput:
        logits = self.head(prefix)  # [B, M]
        cand = self.vocabulary.expand(prefix.shape[0], -1, -1, -1)  # [B, M, 8, 3]
        return PlannerOutput(cand, F.log_softmax(logits, dim=1), {"imi_logits": logits})
