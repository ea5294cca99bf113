"""The planner contract that every R2SE stage relies on, and a checker to run on one's own planner.

A planner is a ``torch.nn.Module`` that maps an :class:`Observation` (what it may see) to a
:class:`PlannerOutput`: candidates [B, M, 8, 3] in the ego rear-axle frame at t0 (x [m], y [m],
heading [rad] at t = 0.5 ... 4.0 s) and a normalised categorical distribution over them,
log_probs [B, M] (logsumexp over M = 0), plus optional auxiliary outputs (perception
predictions, sub-score predictions). From ``forward`` the base class derives

* ``sample(obs, n, generator)``: n draws per scene -> (plans [B, n, 8, 3], log_probs [B, n], index [B, n]);
* ``log_prob(obs, plans)``: log-probability [B, K] of given plans [B, K, 8, 3]; a plan scores as
  its nearest candidate (exact for the candidates themselves);
* ``mode(obs)``: the single chosen plan [B, 8, 3], the most probable candidate.

A continuous planner (regression, diffusion) fits by returning its samples as the candidates
with equal or learned weights. ``check_planner`` verifies all of this on a batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

PLAN_STEPS = 8  # poses at 0.5 s ... 4.0 s
POSE_DIM = 3  # x [m], y [m], heading [rad]


@dataclass
class Observation:
    """What a planner may see, batched. ``privileged`` holds ground truth for reference rows only
    (keys "expert", "reference": plans [B, 8, 3]); a learned planner must not read it."""

    bev: Tensor  # [B, C, H, W] float32 sensor raster
    ego_status: Tensor  # [B, 6] float32: speed [m/s], ax, ay [m/s^2], command one-hot (left, straight, right)
    privileged: dict[str, Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return int(self.ego_status.shape[0])

    def to(self, device: torch.device | str) -> "Observation":
        return Observation(self.bev.to(device), self.ego_status.to(device),
                           {k: v.to(device) for k, v in self.privileged.items()})


@dataclass
class PlannerOutput:
    candidates: Tensor  # [B, M, 8, 3] ego-frame plans
    log_probs: Tensor  # [B, M] normalised: logsumexp over M = 0
    aux: dict[str, Tensor] = field(default_factory=dict)  # e.g. "subscores" [B, M, 5], "semantic" [B, 3, H, W]


class Planner(nn.Module):
    """Base class: implement ``forward``; sampling, log-probabilities and the mode come from it."""

    name: str = "planner"
    privileged: bool = False  # reads Observation.privileged (a reference row, not a real planner)
    own_plans: bool = False  # its candidates are its own per scene (diffusion), not a fixed vocabulary

    def forward(self, obs: Observation) -> PlannerOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample(self, obs: Observation, n: int, generator: torch.Generator | None = None,
               out: PlannerOutput | None = None) -> tuple[Tensor, Tensor, Tensor]:
        out = out if out is not None else self(obs)
        idx = torch.multinomial(out.log_probs.exp(), n, replacement=True, generator=generator)  # [B, n]
        plans = torch.gather(out.candidates, 1, idx[..., None, None].expand(-1, -1, PLAN_STEPS, POSE_DIM))
        return plans, torch.gather(out.log_probs, 1, idx), idx

    def log_prob(self, obs: Observation, plans: Tensor, out: PlannerOutput | None = None) -> Tensor:
        out = out if out is not None else self(obs)
        idx = nearest_candidate(out.candidates, plans)  # [B, K]
        return torch.gather(out.log_probs, 1, idx)

    def mode(self, obs: Observation, out: PlannerOutput | None = None) -> Tensor:
        out = out if out is not None else self(obs)
        idx = out.log_probs.argmax(dim=1)  # [B]
        return out.candidates[torch.arange(len(idx)), idx]


def nearest_candidate(candidates: Tensor, plans: Tensor) -> Tensor:
    """Index [B, K] of the candidate [B, M, 8, 3] nearest (squared L2 over all poses) to each plan [B, K, 8, 3]."""
    c = candidates.flatten(2)  # [B, M, 24]
    p = plans.to(c.dtype).flatten(2)  # [B, K, 24]
    return torch.cdist(p, c).argmin(dim=2)


# ----------------------------------------------------------------------------------------- checker


class ContractError(AssertionError):
    """A planner broke the contract; the message lists every failed check."""


@dataclass
class ContractReport:
    planner: str
    passed: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed

    def __str__(self) -> str:
        lines = [f"contract check of {self.planner}: {'OK' if self.ok else 'FAILED'}"]
        lines += [f"  pass  {m}" for m in self.passed] + [f"  skip  {m}" for m in self.skipped]
        lines += [f"  FAIL  {m}" for m in self.failed]
        return "\n".join(lines)


def check_planner(planner: Planner, obs: Observation, atol: float = 1e-4, raise_on_failure: bool = False,
                  seed: int = 0) -> ContractReport:
    """Run the contract's checks on one batch; returns a report (or raises ContractError)."""
    rep = ContractReport(getattr(planner, "name", type(planner).__name__))
    b = obs.batch_size

    def check(cond: bool, ok: str, bad: str) -> bool:
        (rep.passed if cond else rep.failed).append(ok if cond else bad)
        return cond

    if not isinstance(planner, nn.Module):
        rep.failed.append(f"planner must be a torch.nn.Module (got {type(planner).__name__})")
        return _finish(rep, raise_on_failure)
    was_training = planner.training
    planner.eval()
    try:
        with torch.no_grad():
            out = planner(obs)
        if not check(isinstance(out, PlannerOutput), "forward returns PlannerOutput",
                     f"forward must return PlannerOutput, got {type(out).__name__}"):
            return _finish(rep, raise_on_failure)
        cand, lp = out.candidates, out.log_probs
        shape_ok = check(cand.ndim == 4 and cand.shape[0] == b and cand.shape[2:] == (PLAN_STEPS, POSE_DIM),
                         f"candidates shape [B, M, 8, 3] = {list(cand.shape)}",
                         f"candidates must be [B={b}, M, 8, 3], got {list(cand.shape)}")
        shape_ok &= check(lp.ndim == 2 and cand.ndim == 4 and lp.shape == cand.shape[:2],
                          f"log_probs shape [B, M] = {list(lp.shape)}",
                          f"log_probs must be [B, M] = {list(cand.shape[:2])}, got {list(lp.shape)}")
        if not shape_ok:
            return _finish(rep, raise_on_failure)
        finite = check(bool(torch.isfinite(cand).all()), "candidates finite", "candidates contain NaN or inf")
        finite &= check(bool(torch.isfinite(lp).all()), "log_probs finite",
                        "log_probs contain NaN or inf (use a large negative number for impossible candidates)")
        for k, v in out.aux.items():
            check(bool(torch.isfinite(v).all()), f"aux[{k!r}] finite", f"aux[{k!r}] contains NaN or inf")
        if finite:
            total = torch.logsumexp(lp.double(), dim=1)
            check(bool((total.abs() < atol).all()), "log_probs normalised (logsumexp = 0)",
                  f"log_probs not normalised: logsumexp over M ranges {float(total.min()):.4g} .. "
                  f"{float(total.max()):.4g} (apply log_softmax)")
        with torch.no_grad():
            out2 = planner(obs)
        check(torch.equal(out2.candidates, cand) and torch.equal(out2.log_probs, lp),
              "deterministic in eval mode", "two eval-mode forwards differ (dropout or unseeded noise in eval?)")
        if finite:
            with torch.no_grad():
                g = torch.Generator().manual_seed(seed)
                plans, slp, idx = planner.sample(obs, 4, generator=g)
                check(plans.shape == (b, 4, PLAN_STEPS, POSE_DIM) and slp.shape == (b, 4),
                      "sample(n=4) -> [B, 4, 8, 3], [B, 4]",
                      f"sample shapes {list(plans.shape)}, {list(slp.shape)}")
                own = planner.log_prob(obs, cand[:, : min(cand.shape[1], 16)])
                check(torch.allclose(own, lp[:, : own.shape[1]], atol=atol),
                      "log_prob(candidates) = log_probs", "log_prob of the planner's own candidates != log_probs")
                m = planner.mode(obs)
                check(m.shape == (b, PLAN_STEPS, POSE_DIM) and bool(torch.isfinite(m).all()),
                      "mode -> [B, 8, 3] finite", f"mode must be a finite [B, 8, 3], got {list(m.shape)}")
        params = [(n, p) for n, p in planner.named_parameters() if p.requires_grad]
        if not params:
            rep.skipped.append("gradients: no trainable parameters")
        else:
            planner.train()
            planner.zero_grad(set_to_none=True)
            out_t = planner(obs)
            # a probe loss that touches every output: log-prob of one candidate, the candidates, the aux outputs
            loss = -out_t.log_probs[:, 0].mean()
            if out_t.candidates.requires_grad:
                loss = loss + 1e-3 * out_t.candidates.square().mean()
            for v in out_t.aux.values():
                if v.requires_grad:
                    loss = loss + 1e-3 * v.float().square().mean()
            if loss.requires_grad:
                loss.backward()
            missing = [n for n, p in params if p.grad is None]
            bad = [n for n, p in params if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
            check(not missing, f"gradients reach all {len(params)} trainable tensors",
                  f"no gradient reaches {len(missing)} of {len(params)} trainable tensors, e.g. {missing[:3]} "
                  f"(detached, unused, or a non-differentiable path)")
            check(not bad, "gradients finite", f"non-finite gradients in {bad[:3]}")
            planner.zero_grad(set_to_none=True)
    except ContractError:
        raise
    except Exception as exc:  # a crash is a failed check, reported with its cause
        rep.failed.append(f"raised {type(exc).__name__}: {exc}")
    finally:
        planner.train(was_training)
    return _finish(rep, raise_on_failure)


def _finish(rep: ContractReport, raise_on_failure: bool) -> ContractReport:
    if raise_on_failure and not rep.ok:
        raise ContractError(str(rep))
    return rep


def log_uniform(b: int, m: int, device: torch.device | str = "cpu") -> Tensor:
    """log_probs [b, m] of the uniform distribution (for planners with equally weighted candidates)."""
    return torch.full((b, m), -math.log(m), device=device)
