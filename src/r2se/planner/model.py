r"""The generalist: a Hydra-MDP-style planner over a trajectory vocabulary, in one readable file.

    bev [B, C, H, W] --BEVEncoder--> tokens [B, T, d] (T = (H/8) * (W/8) + 1 ego-status token)
                                   \--> seg features [B, 64, H/4, W/4] --SegHead--> semantic logits [B, 3, H, W]
    tokens --DetectionHead (Q learned queries, one cross-attention layer)--> boxes [B, Q, 6], logits [B, Q]
    vocabulary [M, 8, 3] --MLP--> queries [M, d] (+ ego status) --N decoder layers, cross-attention
        to the tokens--> [B, M, d] --imi head--> imitation logits [B, M]
                                   --sub-score heads--> logits [B, M, 5] (NC, DAC, TTC, C, EP)
    policy log_probs [B, M] = log_softmax(imi)                                     (selection "imi")
                            = log_softmax(w_imi log_softmax(imi) + w_nc log s(NC) + w_dac log s(DAC)
                                          + w_bundle log(5 s(TTC) + 2 s(C) + 5 s(EP)))   (selection "hydra")

The vocabulary embedding does not depend on the input: it is computed once per forward and
broadcast over the batch (Hydra-MDP does the same). Candidates are the vocabulary itself.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from r2se.config import ModelConfig
from r2se.planner.base import Observation, Planner, PlannerOutput

SUBSCORE_HEADS = ("NC", "DAC", "TTC", "C", "EP")
BOX_SCALE = (32.0, 32.0, 1.0, 1.0, 5.0, 5.0)  # boxes (x, y [m], cos, sin, length, width [m]) / scale


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.GroupNorm(8, c_out), nn.ReLU())


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


class BEVEncoder(nn.Module):
    """Sensor raster + ego status -> BEV tokens [B, T, d] and mid-level features for segmentation."""

    def __init__(self, in_channels: int, size_px: int, ego_dim: int, d: int):
        super().__init__()
        self.stem = _conv(in_channels, 32, 2)  # [B, 32, H/2, W/2]
        self.down1 = _conv(32, 64, 2)  # [B, 64, H/4, W/4]
        self.down2 = nn.Sequential(_conv(64, d, 2), _conv(d, d, 1))  # [B, d, H/8, W/8]
        n_tokens = (size_px // 8) ** 2
        self.pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)  # learned positional embedding
        self.ego = _mlp(ego_dim, d, d)

    def forward(self, bev: Tensor, ego_status: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        f4 = self.down1(self.stem(bev))  # [B, 64, H/4, W/4]
        f8 = self.down2(f4)  # [B, d, H/8, W/8]
        tokens = f8.flatten(2).transpose(1, 2) + self.pos  # [B, T-1, d]
        ego = self.ego(ego_status)  # [B, d]
        return torch.cat([ego[:, None], tokens], dim=1), f4, ego  # [B, T, d], [B, 64, H/4, W/4], [B, d]


class DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer: (optional query self-attention), cross-attention, FFN."""

    def __init__(self, d: int, n_heads: int, d_ffn: int, self_attention: bool):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, n_heads, batch_first=True) if self_attention else None
        self.norm_sa = nn.LayerNorm(d) if self_attention else None
        self.cross = nn.MultiheadAttention(d, n_heads, batch_first=True)
        self.norm_q, self.norm_kv, self.norm_ff = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = _mlp(d, d_ffn, d)

    def forward(self, q: Tensor, memory: Tensor) -> Tensor:  # q [B, Q, d], memory [B, T, d]
        if self.self_attn is not None:
            h = self.norm_sa(q)
            q = q + self.self_attn(h, h, h, need_weights=False)[0]
        kv = self.norm_kv(memory)
        q = q + self.cross(self.norm_q(q), kv, kv, need_weights=False)[0]
        return q + self.ffn(self.norm_ff(q))


def add_perception(module: nn.Module, cfg: ModelConfig, in_channels: int, size_px: int, ego_dim: int,
                   n_semantic: int) -> None:
    """The BEV encoder and the perception heads (segmentation, detection), as attributes of ``module``
    (shared by the vocabulary and the diffusion generalist; :meth:`Generalist.encode` runs them)."""
    d = cfg.d_model
    module.register_buffer("box_scale", torch.tensor(BOX_SCALE))
    module.encoder = BEVEncoder(in_channels, size_px, ego_dim, d)
    module.seg_head = nn.Sequential(_conv(64, 32, 1), nn.Conv2d(32, n_semantic, 1))
    module.det_queries = nn.Parameter(torch.randn(cfg.n_detection_queries, d) * 0.02)
    module.det_layer = DecoderLayer(d, cfg.n_heads, cfg.d_ffn, self_attention=False)
    module.det_out = _mlp(d, d, 7)  # 6 box numbers + objectness logit


class Generalist(Planner):
    """BEV encoder + perception heads + vocabulary planning head (categorical over M entries)."""

    name = "generalist"

    def __init__(self, vocabulary: Tensor, cfg: ModelConfig = ModelConfig(), in_channels: int = 6,
                 size_px: int = 64, ego_dim: int = 6, n_semantic: int = 3):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.register_buffer("vocabulary", torch.as_tensor(vocabulary, dtype=torch.float32))  # [M, 8, 3]
        self.register_buffer("vocab_scale", self.vocabulary.reshape(-1, 3).std(0).clamp_min(0.05))  # [3]
        add_perception(self, cfg, in_channels, size_px, ego_dim, n_semantic)
        # planning head
        self.vocab_embed = _mlp(8 * 3, cfg.d_ffn, d)
        self.status_to_query = nn.Linear(d, d)
        self.layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.d_ffn, cfg.vocab_self_attention)
                                    for _ in range(cfg.n_decoder_layers))
        self.norm_out = nn.LayerNorm(d)
        self.imi_head = _mlp(d, d, 1)
        self.score_head = _mlp(d, d, len(SUBSCORE_HEADS)) if cfg.subscore_heads else None

    @property
    def m(self) -> int:
        return int(self.vocabulary.shape[0])

    def encode(self, obs: Observation) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """BEV tokens [B, T, d], ego embedding [B, d] and the perception predictions."""
        b = obs.batch_size
        tokens, f4, ego = self.encoder(obs.bev, obs.ego_status)  # [B, T, d], [B, 64, H/4, W/4], [B, d]
        semantic = F.interpolate(self.seg_head(f4), scale_factor=4, mode="bilinear", align_corners=False)
        det = self.det_out(self.det_layer(self.det_queries.expand(b, -1, -1), tokens))  # [B, Q, 7]
        aux = {"semantic_logits": semantic, "det_boxes": det[..., :6] * self.box_scale, "det_logits": det[..., 6]}
        return tokens, ego, aux

    # where member stacking starts in the planning head: -1 before the status projection, i in
    # [0, N] before decoder layer i (N: before the output heads). Set by r2se.adapters to the first
    # adapted module; everything before it is shared by all members and computed once.
    stack_from: int = 0

    def _vocab(self, vocab_idx: Tensor | None) -> Tensor:
        v = self.vocabulary if vocab_idx is None else self.vocabulary[vocab_idx]
        return (v / self.vocab_scale).flatten(1)  # [M, 24]

    def plan_prefix(self, tokens: Tensor, ego: Tensor, vocab_idx: Tensor | None = None) -> Tensor | None:
        """The member-independent part of the head: queries [B, M, d] before layer ``stack_from``."""
        if self.stack_from < 0:
            return None
        voc = self._vocab(vocab_idx)
        q = self.vocab_embed(voc)[None] + self.status_to_query(ego)[:, None]  # [B, M, d]
        for layer in self.layers[: self.stack_from]:
            q = layer(q, tokens)
        return q

    def plan_suffix(self, q: Tensor | None, tokens: Tensor, ego: Tensor, members: int = 1,
                    vocab_idx: Tensor | None = None) -> tuple[Tensor, dict]:
        """The rest of the head on a member-stacked batch ([members * B] rows, member-major)."""
        if members > 1:
            tokens = tokens.repeat(members, 1, 1)
            if q is None:
                ego = ego.repeat(members, 1)
            else:
                q = q.repeat(members, 1, 1)
        start = max(self.stack_from, 0)
        if q is None:
            voc = self._vocab(vocab_idx)
            q = self.vocab_embed(voc)[None] + self.status_to_query(ego)[:, None]  # [members * B, M, d]
        for layer in self.layers[start:]:
            q = layer(q, tokens)
        q = self.norm_out(q)
        imi = self.imi_head(q).squeeze(-1)  # [members * B, M]
        heads = {"imi_logits": imi}
        logits = F.log_softmax(imi, dim=1)
        if self.score_head is not None:
            s = self.score_head(q)  # [members * B, M, 5] logits of NC, DAC, TTC, C, EP
            heads["subscore_logits"] = s
            if self.cfg.selection == "hydra":
                logits = hydra_policy_logits(logits, s, self.cfg)
        return F.log_softmax(logits, dim=1), heads

    def plan(self, tokens: Tensor, ego: Tensor, members: int = 1,
             vocab_idx: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """Planning head: log_probs [members * B, M] (member-major rows) and its head outputs.

        ``members`` > 1 evaluates the head on a stacked batch (the generalist plus the K adapter
        members of :mod:`r2se.adapters`), from ``stack_from`` on; members = 1 is the generalist alone."""
        return self.plan_suffix(self.plan_prefix(tokens, ego, vocab_idx), tokens, ego, members, vocab_idx)

    def forward(self, obs: Observation, vocab_idx: Tensor | None = None) -> PlannerOutput:
        """``vocab_idx`` restricts the candidates to a subset of the vocabulary (vocabulary dropout)."""
        tokens, ego, aux = self.encode(obs)
        log_probs, heads = self.plan(tokens, ego, vocab_idx=vocab_idx)  # [B, M]
        voc = self.vocabulary if vocab_idx is None else self.vocabulary[vocab_idx]
        cand = voc.expand(obs.batch_size, -1, -1, -1)  # [B, M, 8, 3] (a view, no copy)
        return PlannerOutput(candidates=cand, log_probs=log_probs, aux={**heads, **aux})


def hydra_policy_logits(imi_log_probs: Tensor, subscore_logits: Tensor, cfg: ModelConfig) -> Tensor:
    """Weighted log-sum of the heads (Hydra-MDP / WorldEngine NAVSIM v1): [B, M] unnormalised."""
    ls = F.logsigmoid(subscore_logits)  # [B, M, 5]: NC, DAC, TTC, C, EP
    p = subscore_logits.sigmoid()
    bundle = torch.log(5 * p[..., 2] + 2 * p[..., 3] + 5 * p[..., 4] + 1e-6)
    return cfg.w_imi * imi_log_probs + cfg.w_nc * ls[..., 0] + cfg.w_dac * ls[..., 1] + cfg.w_bundle * bundle
