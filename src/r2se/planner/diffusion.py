r"""The diffusion generalist: DiffusionDrive's truncated diffusion from anchor trajectories, in one file.

    bev, ego status --BEVEncoder (the vocabulary generalist's)--> tokens [B, T, d], perception heads
    anchors [A, 8, 3] (k-means of the vocabulary) --normalise to [-1, 1]--> a [A, 24]
    x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps                        (noised anchors, t <= start_t)
    denoiser(x_t, t | tokens, ego): embed(x_t) + embed(t) + ego --N decoder layers (self-attention
        among the A modes, cross-attention to the tokens)--> x0_hat [B, A, 24] = anchor + offset, logits [B, A]
    DDIM (eta = 0) from t = start_t in ``steps`` steps; the last step's x0_hat are the candidates,
    log_probs [B, A] = log_softmax(logits): a categorical policy over the planner's own modes.

Training (DiffusionDrive's ``LossComputer``): t ~ U{0 .. train_t_max - 1}, the anchors noised to t
and clamped to [-1, 1], one denoiser pass; the positive mode is the anchor nearest the expert (mean
(x, y) distance); loss = w_cls * sigmoid focal loss (alpha 0.25, gamma 2) on the one-hot positive +
w_reg * L1 of the positive mode's (x, y, heading) to the expert.

Simplifications against DiffusionDrive, for a CPU: anchors are k-means of the r2se vocabulary, not
of the raw expert futures; the decoder cross-attends to BEV tokens (no deformable grid sampling
along the trajectory, no agent queries) and the timestep is added to the queries (no FiLM); the
normalisation range is the vocabulary's (padded by 10 %), not navtrain's constants. Eval mode uses
a fixed noise draw, so a forward is deterministic (the planner contract); train mode draws fresh noise.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from r2se.config import ModelConfig
from r2se.planner.base import PLAN_STEPS, POSE_DIM, Observation, Planner, PlannerOutput
from r2se.planner.model import DecoderLayer, Generalist, _mlp, add_perception

T_TRAIN = 1000  # noise levels of the schedule (diffusers' num_train_timesteps)
PLAN_DIM = PLAN_STEPS * POSE_DIM  # 24 numbers per plan


# ------------------------------------------------------------------------------------ pure math


def scaled_linear_alphas_cumprod(t_train: int = T_TRAIN, beta_start: float = 1e-4, beta_end: float = 0.02) -> Tensor:
    """abar_t [t_train] of diffusers' "scaled_linear" schedule: beta_t = linspace(sqrt(b0), sqrt(b1))^2."""
    betas = torch.linspace(beta_start ** 0.5, beta_end ** 0.5, t_train, dtype=torch.float64) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def q_sample(x0: Tensor, noise: Tensor, abar_t: Tensor) -> Tensor:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise (``abar_t`` broadcasts against x0)."""
    return abar_t.sqrt() * x0 + (1.0 - abar_t).sqrt() * noise


def ddim_step(x_t: Tensor, x0_hat: Tensor, abar_t: Tensor, abar_next: Tensor) -> Tensor:
    """Deterministic DDIM (eta = 0) from x_t to the next, less noisy level, given the predicted x0."""
    eps_hat = (x_t - abar_t.sqrt() * x0_hat) / (1.0 - abar_t).sqrt()
    return abar_next.sqrt() * x0_hat + (1.0 - abar_next).sqrt() * eps_hat


def ddim_posterior(x_t: Tensor, x0_hat: Tensor, abar_t: Tensor, abar_next: Tensor, eta: float
                   ) -> tuple[Tensor, Tensor]:
    """Mean and std of the stochastic DDIM step x_next ~ N(mean, std^2 I) (Song et al., Eq. 12):
    std = eta sqrt((1 - abar_next) / (1 - abar_t)) sqrt(1 - abar_t / abar_next),
    mean = sqrt(abar_next) x0_hat + sqrt(1 - abar_next - std^2) eps_hat; eta = 0 is :func:`ddim_step`."""
    eps_hat = (x_t - abar_t.sqrt() * x0_hat) / (1.0 - abar_t).sqrt()
    std = eta * ((1.0 - abar_next) / (1.0 - abar_t) * (1.0 - abar_t / abar_next)).sqrt()
    mean = abar_next.sqrt() * x0_hat + (1.0 - abar_next - std ** 2).clamp_min(0.0).sqrt() * eps_hat
    return mean, std


def gaussian_log_prob(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """log N(x; mean, std^2 I) summed over the last axis: [..., D] -> [...]."""
    var = std ** 2
    return (-0.5 * (x - mean) ** 2 / var - 0.5 * torch.log(2 * math.pi * var)).sum(-1)


def ddim_timesteps(start_t: int, steps: int) -> list[int]:
    """The noise levels visited from ``start_t`` down in ``steps`` steps (e.g. 8, 2 -> [8, 4]); the
    last step predicts x0 directly."""
    return [int(round(start_t * (steps - i) / steps)) for i in range(steps)]


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float = 0.25, gamma: float = 2.0,
                       reduction: str = "mean") -> Tensor:
    """Mean over the batch of the summed per-mode focal loss (RetinaNet; DiffusionDrive's classification);
    ``reduction="none"``: the per-sample sums [B]."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    per = (a_t * (1 - p_t) ** gamma * ce).sum(-1)
    return per if reduction == "none" else per.mean()


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding [*, dim] of integer noise levels t [*] (DDPM / transformer style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    arg = t.float()[..., None] * freqs
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


def anchors_from_vocabulary(vocabulary: np.ndarray, n: int, seed: int = 0, heading_weight_m: float = 5.0) -> np.ndarray:
    """``n`` anchors [n, 8, 3]: k-means (k-means++) of the vocabulary's plans, heading weighted as there."""
    from r2se.data.vocabulary import kmeans

    v = np.asarray(vocabulary, dtype=np.float64)
    n = min(n, len(v))
    x = v.copy()
    x[..., 2] *= heading_weight_m
    c = kmeans(x.reshape(len(v), -1), n, seed=seed).reshape(n, PLAN_STEPS, POSE_DIM)
    c[..., 2] /= heading_weight_m
    return c


# ------------------------------------------------------------------------------------ the planner


class DiffusionGeneralist(Planner):
    """BEV encoder + perception heads (as the vocabulary generalist) + a truncated-diffusion planning head."""

    name = "diffusion"
    adapter_targets = ("cls_head.*", "reg_head.*")  # LoRA members of r2se.adapters.generic
    own_plans = True  # candidates [B, A, 8, 3] are the scene's own denoised modes (one per anchor)

    def __init__(self, vocabulary: Tensor, cfg: ModelConfig = ModelConfig(), in_channels: int = 6,
                 size_px: int = 64, ego_dim: int = 6, n_semantic: int = 3):
        super().__init__()
        self.cfg = cfg
        dc = cfg.diffusion
        d = cfg.d_model
        voc = torch.as_tensor(vocabulary, dtype=torch.float32)
        self.register_buffer("vocabulary", voc)  # [M, 8, 3]: what the anchors were fitted on
        anchors = anchors_from_vocabulary(voc.double().numpy(), dc.n_anchors)
        self.register_buffer("anchors", torch.as_tensor(anchors, dtype=torch.float32))  # [A, 8, 3]
        lo, hi = voc.reshape(-1, 3).min(0).values, voc.reshape(-1, 3).max(0).values
        pad = 0.1 * (hi - lo).clamp_min(0.1)
        self.register_buffer("norm_lo", lo - pad)  # [3]: x [m], y [m], heading [rad] mapped to -1
        self.register_buffer("norm_hi", hi + pad)  # [3]: ... and to +1
        self.register_buffer("abar", scaled_linear_alphas_cumprod().float())  # [1000]
        g = torch.Generator().manual_seed(0)
        self.register_buffer("eval_noise", torch.randn(len(anchors), PLAN_DIM, generator=g))  # [A, 24]
        add_perception(self, cfg, in_channels, size_px, ego_dim, n_semantic)
        self.traj_embed = _mlp(PLAN_DIM, cfg.d_ffn, d)
        self.time_embed = _mlp(d, d, d)
        self.status_to_query = nn.Linear(d, d)
        self.layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.d_ffn, self_attention=True)
                                    for _ in range(cfg.n_decoder_layers))
        self.norm_out = nn.LayerNorm(d)
        self.reg_head = _mlp(d, d, PLAN_DIM)
        self.cls_head = _mlp(d, d, 1)

    @property
    def m(self) -> int:
        return int(self.anchors.shape[0])

    # normalisation of plans [..., 8, 3] <-> [..., 24] in [-1, 1]
    def normalise(self, plans: Tensor) -> Tensor:
        return (2 * (plans - self.norm_lo) / (self.norm_hi - self.norm_lo) - 1).flatten(-2)

    def denormalise(self, x: Tensor) -> Tensor:
        x = x.unflatten(-1, (PLAN_STEPS, POSE_DIM))
        return (x + 1) / 2 * (self.norm_hi - self.norm_lo) + self.norm_lo

    encode = Generalist.encode  # BEV tokens [B, T, d], ego embedding [B, d], perception predictions

    def denoise(self, x_t: Tensor, t: Tensor, tokens: Tensor, ego: Tensor) -> tuple[Tensor, Tensor]:
        """x0_hat [B, A, 24] and logits [B, A] from noisy modes x_t [B, A, 24] at levels t [B].

        x0_hat is the mode's anchor plus a predicted offset (DiffusionDrive adds the offset to x_t;
        at this model size the network did not learn to cancel the noise, which cost 7 PDMS on val
        in comfort and drivable area: docs/diffusion.md)."""
        q = self.traj_embed(x_t) + self.time_embed(timestep_embedding(t, self.cfg.d_model))[:, None] \
            + self.status_to_query(ego)[:, None]
        for layer in self.layers:
            q = layer(q, tokens)
        q = self.norm_out(q)
        return self.normalise(self.anchors)[None] + self.reg_head(q), self.cls_head(q).squeeze(-1)

    def _chain(self, noise: Tensor, tokens: Tensor, ego: Tensor) -> tuple[Tensor, Tensor]:
        """Deterministic DDIM from the anchors noised by ``noise`` [B, A, 24]: (x0_hat, logits) of the last step."""
        dc = self.cfg.diffusion
        b = noise.shape[0]
        ts = ddim_timesteps(dc.start_t, dc.steps)
        x = q_sample(self.normalise(self.anchors)[None], noise, self.abar[ts[0]]).clamp(-1, 1)
        for i, t in enumerate(ts):
            x0, logits = self.denoise(x, torch.full((b,), t, device=x.device), tokens, ego)
            if i + 1 < len(ts):
                x = ddim_step(x, x0, self.abar[t], self.abar[ts[i + 1]])
        return x0, logits

    def sample_chain(self, obs: Observation, generator: torch.Generator, eta: float = 1.0
               ) -> tuple[Tensor, Tensor, Tensor]:
        """The policy of the RL term: the same chain with every step stochastic (DDIM with ``eta``),
        the last one to level 0 (abar_0 < 1, diffusers' ``set_alpha_to_one=False``), as DDPO.

        Returns plans [B, A, 8, 3] (the level-0 samples), logits [B, A] (of the last denoiser pass)
        and chain_log_prob [B, A] = sum over the steps of log N(x_next; mean_theta, std^2), whose
        gradient is the score function of the plans; the initial noise draw is not a parameter of the
        policy. ``generator`` draws the initial and the step noise (on the CPU)."""
        tokens, ego, _ = self.encode(obs)
        return self.sample_chain_from(tokens, ego, generator, eta)

    def sample_chain_from(self, tokens: Tensor, ego: Tensor, generator: torch.Generator, eta: float = 1.0
                    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`sample_chain` from the encoder's output (tokens [B, T, d], ego [B, d]), e.g. precomputed once
        per scene for refinement, where only the denoiser carries adapters."""
        dc = self.cfg.diffusion
        b, dev = tokens.shape[0], tokens.device
        ts = ddim_timesteps(dc.start_t, dc.steps) + [0]
        noise = torch.randn(b, self.m, PLAN_DIM, generator=generator).to(dev)
        x = q_sample(self.normalise(self.anchors)[None], noise, self.abar[ts[0]]).clamp(-1, 1)
        logp = torch.zeros(b, self.m, device=dev)
        for i, t in enumerate(ts[:-1]):
            x0, logits = self.denoise(x, torch.full((b,), t, device=dev), tokens, ego)
            mean, std = ddim_posterior(x, x0, self.abar[t], self.abar[ts[i + 1]], eta)
            nxt = (mean + std * torch.randn(mean.shape, generator=generator).to(dev)).detach()
            logp = logp + gaussian_log_prob(nxt, mean, std)
            x = nxt
        return self.denormalise(x), logits, logp

    def forward(self, obs: Observation, expert: Tensor | None = None,
                generator: torch.Generator | None = None) -> PlannerOutput:
        """The planner's output; with ``expert`` [B, 8, 3], the training step of :meth:`imitation_loss`
        instead (its loss in ``aux["imitation_loss"]``), so that a DistributedDataParallel wrapper sees it."""
        if expert is not None:
            return self.imitation_loss(obs, expert, generator)
        tokens, ego, aux = self.encode(obs)
        b = obs.batch_size
        if self.training:
            noise = torch.randn(b, self.m, PLAN_DIM, device=tokens.device)
        else:  # a fixed draw: the same observation gives the same plans (the planner contract)
            noise = self.eval_noise.expand(b, -1, -1)
        x0, logits = self._chain(noise, tokens, ego)
        return PlannerOutput(candidates=self.denormalise(x0), log_probs=F.log_softmax(logits, dim=1),
                             aux={"cls_logits": logits, **aux})

    trains_itself = True  # r2se.planner.imitation calls forward(obs, expert=..., generator=...) for the loss

    def imitation_loss(self, obs: Observation, expert: Tensor, generator: torch.Generator | None = None
                       ) -> PlannerOutput:
        """DiffusionDrive's training step on a batch: the output with the perception predictions and, in
        ``aux``, "imitation_loss" (the loss), "focal" and "l1" (its parts, detached).

        ``expert`` [B, 8, 3]; ``generator`` draws the noise levels and the noise (seeded per step by
        r2se.planner.imitation, so a resumed run is bit-identical)."""
        tokens, ego, aux = self.encode(obs)
        return self.imitation_from(tokens, ego, expert, generator, aux=aux)

    def imitation_from(self, tokens: Tensor, ego: Tensor, expert: Tensor, generator: torch.Generator | None = None,
                       weights: Tensor | None = None, aux: dict | None = None) -> PlannerOutput:
        """:meth:`imitation_loss` from the encoder's output; ``weights`` [B] (refinement's imitation
        masks): the loss is then mean_b weights_b (w_cls focal_b + w_reg L1_b)."""
        dc = self.cfg.diffusion
        aux = aux or {}
        b, dev = tokens.shape[0], tokens.device
        t = torch.randint(0, dc.train_t_max, (b,), generator=generator).to(dev)
        noise = torch.randn(b, self.m, PLAN_DIM, generator=generator).to(dev)
        x_t = q_sample(self.normalise(self.anchors)[None], noise, self.abar[t][:, None, None]).clamp(-1, 1)
        x0, logits = self.denoise(x_t, t, tokens, ego)
        pos = (self.anchors[None, :, :, :2] - expert[:, None, :, :2]).norm(dim=-1).mean(-1).argmin(1)  # [B]
        pred = self.denormalise(x0[torch.arange(b, device=dev), pos])  # [B, 8, 3]
        if weights is None:
            cls = sigmoid_focal_loss(logits, F.one_hot(pos, self.m).float())
            reg = (pred - expert).abs().mean()
            loss = dc.w_cls * cls + dc.w_reg * reg
        else:
            cls_b = sigmoid_focal_loss(logits, F.one_hot(pos, self.m).float(), reduction="none")  # [B]
            reg_b = (pred - expert).abs().mean(dim=(1, 2))  # [B]
            loss = (weights * (dc.w_cls * cls_b + dc.w_reg * reg_b)).mean()
            cls, reg = cls_b.mean(), reg_b.mean()
        return PlannerOutput(candidates=self.denormalise(x0), log_probs=F.log_softmax(logits, dim=1),
                             aux={"cls_logits": logits, **aux, "imitation_loss": loss, "focal": cls.detach(),
                                  "l1": reg.detach()})
