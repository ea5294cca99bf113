"""Typed, frozen configs: the only source of defaults. YAML files and ``key=value`` overrides only
override fields; every config validates itself on construction with a message that says the fix.

    cfg = load_config(RunConfig, "configs/default.yaml", ["pretrain.epochs=4", "gate.sigma=0.5"])
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message names the file, the field and the fix."""


def check_device_name(name: str, field: str = "device") -> None:
    """ConfigError unless ``name`` is cpu, auto, cuda or cuda:N (r2se.planner.device resolves it)."""
    base, _, idx = str(name).partition(":")
    if base not in ("cpu", "cuda", "auto") or (idx and (base != "cuda" or not idx.isdigit())):
        raise ConfigError(f"{field} = {name!r}: cpu, cuda, cuda:N or auto")


@dataclass(frozen=True)
class DiffusionConfig:
    """The diffusion generalist's head (``planner: diffusion``; DiffusionDrive's truncated diffusion)."""

    n_anchors: int = 20  # k-means anchors of the vocabulary (DiffusionDrive: 20)
    train_t_max: int = 50  # training noise levels t ~ U{0 .. train_t_max - 1} of 1000 (truncated: 5 %)
    start_t: int = 8  # inference: the anchors are noised to t = start_t ...
    steps: int = 2  # ... and denoised in this many DDIM steps (deterministic, eta = 0)
    w_cls: float = 10.0  # focal loss on the positive anchor (DiffusionDrive: 10)
    w_reg: float = 8.0  # L1 of the positive anchor's trajectory (DiffusionDrive: 8)

    def __post_init__(self) -> None:
        if self.n_anchors < 2:
            raise ConfigError(f"model.diffusion.n_anchors = {self.n_anchors}: at least 2 anchors")
        if not 1 <= self.start_t < 1000 or not 1 <= self.train_t_max <= 1000:
            raise ConfigError("model.diffusion: start_t in [1, 999] and train_t_max in [1, 1000] (of 1000 noise levels)")
        if not 1 <= self.steps <= self.start_t:
            raise ConfigError(f"model.diffusion.steps = {self.steps}: between 1 and start_t = {self.start_t}")
        if min(self.w_cls, self.w_reg) < 0:
            raise ConfigError("model.diffusion: w_cls and w_reg must be >= 0")


@dataclass(frozen=True)
class ModelConfig:
    """The generalist's sizes (small for CPU; the paper uses d = 256)."""

    d_model: int = 64  # token / query width
    n_heads: int = 4
    d_ffn: int = 128
    n_decoder_layers: int = 3  # planning decoder: vocabulary queries cross-attend to BEV tokens
    vocab_self_attention: bool = False  # Hydra-MDP's O(M^2) self-attention among the queries
    n_detection_queries: int = 16
    subscore_heads: bool = True  # Hydra-style NC, DAC, TTC, C, EP heads distilled from the score cache
    selection: str = "hydra"  # policy logits: "imi" (imitation head only) or "hydra" (weighted log-sum)
    # Hydra-MDP / WorldEngine NAVSIM v1 selection weights (their public inference code):
    # w_imi log softmax(imi) + w_nc log s(NC) + w_dac log s(DAC) + w_bundle log(5 TTC + 2 C + 5 EP)
    w_imi: float = 0.05
    w_nc: float = 0.5
    w_dac: float = 0.5
    w_bundle: float = 8.0
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)  # used by planner: diffusion only

    def __post_init__(self) -> None:
        if isinstance(self.diffusion, dict):
            object.__setattr__(self, "diffusion", from_dict(DiffusionConfig, self.diffusion))
        if self.d_model % 8:
            raise ConfigError(f"model.d_model = {self.d_model} must be a multiple of 8 (GroupNorm groups)")
        if self.d_model % self.n_heads:
            raise ConfigError(f"model.d_model = {self.d_model} must be a multiple of model.n_heads = {self.n_heads}")
        if min(self.d_model, self.d_ffn, self.n_heads, self.n_decoder_layers, self.n_detection_queries) < 1:
            raise ConfigError("model: d_model, d_ffn, n_heads, n_decoder_layers and n_detection_queries must be >= 1")
        if self.selection not in ("imi", "hydra"):
            raise ConfigError(f"model.selection = {self.selection!r}: use 'imi' or 'hydra'")
        if self.selection == "hydra" and not self.subscore_heads:
            raise ConfigError("model.selection = 'hydra' needs model.subscore_heads = true (or set selection = 'imi')")


@dataclass(frozen=True)
class PretrainConfig:
    """Imitation pretraining: L = w_det L_det + w_seg L_seg + alpha KL(pi_exp || pi_theta) + sub-score BCE."""

    model: ModelConfig = field(default_factory=ModelConfig)
    vocab_size: int = 256  # M; 8192 is supported (slow on CPU)
    vocab_seed: int = 0
    epochs: int = 16
    batch_size: int = 64
    lr: float = 2e-3  # AdamW peak learning rate (linear warm-up, then cosine to lr_min)
    lr_min: float = 2e-5
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max global grad norm; 0 disables
    alpha: float = 1.0  # weight of the imitation KL
    vocab_dropout: float = 0.0  # share of vocabulary entries left out per step (GTRS "vocab dropout"), in [0, 1)
    sigma: float = 0.5  # soft-target temperature [m^2 + rad^2]: pi_exp = softmax(-sum sq. dist / sigma) (GTRS)
    w_det: float = 1.0
    w_seg: float = 1.0
    # BCE weights of the sub-score heads (WorldEngine: NC 3, DAC 3, TTC 2, C 1, EP 1)
    w_subscores: tuple[float, float, float, float, float] = (3.0, 3.0, 2.0, 1.0, 1.0)
    seed: int = 0
    threads: int = 2  # torch intra-op threads (fixed: the thread count changes float reduction order)
    sensor_seed: int = 0  # seed of the sensor degradations of the feature sets
    device: str = "cpu"  # cpu, cuda, cuda:N or auto (r2se.planner.device); another device, other floats
    amp: bool = False  # bfloat16 autocast of the forward passes, on CUDA only

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            object.__setattr__(self, "model", from_dict(ModelConfig, self.model))
        object.__setattr__(self, "w_subscores", tuple(float(w) for w in self.w_subscores))
        if self.vocab_size < 2:
            raise ConfigError(f"vocab_size = {self.vocab_size}: a categorical planner needs at least 2 entries")
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError("epochs and batch_size must be >= 1")
        if not 0 < self.lr_min <= self.lr:
            raise ConfigError(f"need 0 < lr_min <= lr (got lr = {self.lr}, lr_min = {self.lr_min})")
        if not 0 <= self.vocab_dropout < 1:
            raise ConfigError(f"vocab_dropout = {self.vocab_dropout}: a share in [0, 1)")
        if self.sigma <= 0:
            raise ConfigError(f"sigma = {self.sigma}: the soft-target temperature must be > 0")
        if len(self.w_subscores) != 5 or min(self.w_subscores) < 0:
            raise ConfigError("w_subscores: five weights >= 0 in the order NC, DAC, TTC, C, EP")
        if self.threads < 1:
            raise ConfigError("threads must be >= 1")
        check_device_name(self.device, "pretrain.device")


def refine_key(cfg: "RefineConfig") -> dict:
    """``to_dict(cfg)`` as it enters a refinement's resume key: the diffusion settings, the trust
    region and the sub-score BCE's weight are left out at their defaults, so checkpoints made before they existed keep their keys."""
    d = to_dict(cfg)
    if d.get("diffusion") == to_dict(DiffusionRefineConfig()):
        d.pop("diffusion")
    if d.get("beta") == 0.0 and d.get("beta_on_hard") is True:  # no trust region: the keys of before it existed
        d.pop("beta")
        d.pop("beta_on_hard")
    if d.get("rl_temperature") == 1.0:  # the reward term under the policy itself (the key of before T existed)
        d.pop("rl_temperature")
    if d.get("w_subscore") == 1.0:  # the sub-score BCE at its full weight (the key of before the weight existed)
        d.pop("w_subscore")
    return d


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_json_dict(cfg: Any) -> dict:
    """A config (or a dict holding ``to_dict`` parts) as it reads back from JSON (tuples become
    lists): compare this, not ``to_dict``, with a config stored in a checkpoint or a JSON file."""
    return json.loads(json.dumps(to_dict(cfg) if dataclasses.is_dataclass(cfg) else cfg))


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against the field type ``hint`` (int, float, bool, str, X | None, tuple[...]);
    returns it normalised (ints accepted for floats, lists become tuples). Raises ConfigError naming
    ``where`` (the field) with what was expected."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return check_value(value, inner[0], where) if len(inner) == 1 else value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected a list, e.g. [{'0.5, 0.9' if float in args else '...'}]")
        elem = args[0] if args else Any
        if (len(args) == 2 and args[1] is Ellipsis) or len(args) == 1:
            return tuple(check_value(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(check_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}: expected an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r}: expected a number")
        try:
            x = float(value)  # an integer beyond the float range overflows
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            raise ConfigError(f"{where} = {str(value)[:40]}{'...' if len(str(value)) > 40 else ''}: expected a finite "
                              "number")
        return x
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        return value
    return value


def from_dict(cls: type[T], data: dict, source: str = "config", prefix: str = "") -> T:
    """Build ``cls`` from a (nested) dict; unknown keys and values of the wrong type are errors naming
    the source and the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        if k not in names:
            raise ConfigError(f"{source}: unknown field {prefix + k!r} of {cls.__name__}; known: "
                              f"{', '.join(sorted(names))}")
        sub = hints[k]
        if dataclasses.is_dataclass(sub):
            if isinstance(v, sub):
                kwargs[k] = v
                continue
            if not isinstance(v, dict):
                raise ConfigError(f"{source}: field {prefix + k!r} = {v!r}: expected a mapping of {sub.__name__} "
                                  f"fields (in YAML `{k}: {{FIELD: VALUE}}`, or --set {prefix + k}.FIELD=VALUE)")
            v = from_dict(sub, v, source, prefix=f"{prefix}{k}.")
        else:
            try:
                v = check_value(v, sub, f"field {prefix + k!r}")
            except ConfigError as exc:
                raise ConfigError(f"{source}: {exc}") from None
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _parse_value(text: str) -> Any:
    import yaml

    return yaml.safe_load(text)


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """``["epochs=4", "model.d_model=128"]`` applied to a nested dict (values parsed as YAML)."""
    data = dict(data)
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r}: write KEY=VALUE, e.g. epochs=4 or model.d_model=128")
        key, val = ov.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override {ov!r}: empty field name; write KEY=VALUE, e.g. refine.epochs=4")
        node = data
        for i, p in enumerate(parts[:-1]):
            if node.get(p) is not None and not isinstance(node.get(p), dict):
                raise ConfigError(f"override {ov!r}: {'.'.join(parts[:i + 1])} is not a section")
            node[p] = dict(node.get(p) or {})
            node = node[p]
        try:
            node[parts[-1]] = _parse_value(val)
        except Exception as exc:  # yaml errors
            raise ConfigError(f"override {ov!r}: the value is not valid YAML ({str(exc)[:120]})") from None
    return data


def load_config(cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = (),
                base: dict | None = None) -> T:
    """Defaults of ``cls`` <- ``base`` <- YAML file at ``path`` <- ``overrides``, validated."""
    import yaml

    data = dict(base or {})
    source = "overrides"
    if path is not None:
        source = str(path)
        try:
            loaded = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a folder; give a YAML file, e.g. configs/default.yaml") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read ({exc})") from None
        except (yaml.YAMLError, RecursionError) as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc)[:200]})") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of field: value at the top level")
        data = _merge(data, loaded)
    data = apply_overrides(data, overrides)
    if overrides:
        source = "--set overrides" if path is None else f"{path} + --set overrides"
    return from_dict(cls, data, source)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


@dataclass(frozen=True)
class MineConfig:
    """Hard-case allocation: F_X = (1 - PDMS) + beta_per F_per + beta_ent F_ent; D_hard = top eps percent."""

    beta_per: float = 0.1
    beta_ent: float = 0.01
    # D_hard = scenes with F_X at or above the (100 - eps) percentile; 10 chosen on the val splits of seeds
    # 0-2 with the trust region (5, 10, 20 tried; docs/refinement.md); 5 before it (1, 5, 10 tried)
    eps_percent: float = 10.0
    # a hard case must be fixable: some vocabulary plan scores >= min_ceiling (its best-of-M PDMS, the
    # "ceiling"); 0 keeps every scene eligible (the paper's rule, which on this benchmark mines ties at PDMS 0)
    min_ceiling: float = 0.8
    clip_halfwidth: int = 2  # a hard case's clip: its window +- this many windows of the same episode
    n_normal_clips: int = 2  # L retrieved normal clips per hard case
    retrieval: str = "same_log"  # "same_log" (AlgEngine) or "random" (anywhere in the training split)
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.eps_percent <= 100:
            raise ConfigError(f"mine.eps_percent = {self.eps_percent}: a percentage in (0, 100]")
        if self.beta_per < 0 or self.beta_ent < 0 or self.clip_halfwidth < 0 or self.n_normal_clips < 0:
            raise ConfigError("mine: beta_per, beta_ent, clip_halfwidth and n_normal_clips must be >= 0")
        if not 0 <= self.min_ceiling <= 1:
            raise ConfigError(f"mine.min_ceiling = {self.min_ceiling}: a PDMS in [0, 1] (0 disables the filter)")
        if self.retrieval not in ("same_log", "random"):
            raise ConfigError(f"mine.retrieval = {self.retrieval!r}: use 'same_log' or 'random'")


@dataclass(frozen=True)
class AdapterConfig:
    """K ensembles of rank-r LoRA adapters on the frozen generalist's planning head."""

    k: int = 6
    rank: int = 16
    # glob patterns over module names (plain nn.Linear only; "layers.-1." = the last decoder layer).
    # Default: the planning head's per-candidate output heads (imitation and sub-score MLPs). Everything
    # before the first adapted module is shared by all members and computed once, so earlier targets
    # (e.g. "layers.-1.ffn.*", "status_to_query") cost more: refinement took 6.3x as long with the last layer
    # FFN, and lowered val PDMS (docs/refinement.md).
    targets: tuple[str, ...] = ("imi_head.*", "score_head.*")
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets", tuple(self.targets))
        if self.k < 1 or self.rank < 1:
            raise ConfigError(f"adapters: k = {self.k} and rank = {self.rank} must be >= 1")
        if not self.targets:
            raise ConfigError("adapters.targets: name at least one module pattern, e.g. 'imi_head.*'")


@dataclass(frozen=True)
class DiffusionRefineConfig:
    """Refinement of the diffusion generalist (``planner: diffusion``; r2se.refine.diffusion)."""

    eta: float = 1.0  # DDIM eta of the sampling chain (the policy's step noise; 0 would be deterministic)
    w_plan: float = 1.0  # weight of the chain (plan) policy gradient beside the dense mode term
    samples: int = 4  # G: chains drawn per member and RL scene; the plan term's group is a mode's G samples
    plan_modes: int = 4  # T: the member's T likeliest modes get all G draws scored (the plan term); the rest one

    def __post_init__(self) -> None:
        if self.samples < 2:
            raise ConfigError(f"refine.diffusion.samples = {self.samples}: the plan term compares a mode's samples "
                              "with each other (intra-anchor GRPO); use >= 2")
        if not 0 < self.eta <= 1:
            raise ConfigError(f"refine.diffusion.eta = {self.eta}: in (0, 1] (the step noise of DDIM; 1 is DDPM's)")
        if self.plan_modes < 1:
            raise ConfigError(f"refine.diffusion.plan_modes = {self.plan_modes}: the plan term needs >= 1 mode per scene")
        if self.w_plan < 0:
            raise ConfigError(f"refine.diffusion.w_plan = {self.w_plan}: must be >= 0")


@dataclass(frozen=True)
class RefineConfig:
    """Reinforced fine-tuning (Eq. 11, Algorithm 1): GRPO over G sampled candidates per RL scene."""

    adapters: AdapterConfig = field(default_factory=AdapterConfig)
    # "dense": the exact expectation over all M cached candidates (r2se.refine.grpo.dense_loss);
    # "sampled": GRPO over group_size candidates sampled per scene, IS against the sampling policy
    # "dense_target": the KL-regularised optimum over all M candidates, fitted by cross-entropy (tau)
    objective: str = "dense"
    tau: float = 1.0  # dense_target: temperature of pi* = softmax(log pi_gen + A / tau)
    # dense: the reward and cost terms are taken under softmax(log pi / rl_temperature). The planner acts
    # by argmax, so T < 1 makes E_pi[A] track the advantage of the plan it picks (T -> 0: the argmax).
    # Chosen on the val splits of seeds 0-2 (1, 0.5, 0.25; 0.1 on seed 0; docs/refinement.md). Vocabulary planners
    # only (the generalist and generic planners); the diffusion planner's mode objective ignores it.
    rl_temperature: float = 0.25
    epochs: int = 12
    batch_size: int = 32  # scenes per step
    group_size: int = 16  # G candidates sampled per scene and member
    inner_steps: int = 2  # gradient steps per sampled group (importance weights != 1 after the first)
    lr: float = 2e-2  # chosen on the val split of seed 0 (docs/refinement.md, benchmarks/refine_sweep.py)
    w_reward: float = 1.0  # GRPO-RL: reward (PDMS) advantage
    lam: float = 0.5  # GRPO-Cost: lambda of the cost C = sum over NC, DAC, EP, TTC, C of (1 - sub-score)
    alpha_pretrain: float = 2.0  # imitation (KL + w_subscore x sub-score BCE) kept on the RL set (val: 0.5, 1, 2 tried)
    # the sub-score BCE's weight inside that kept objective (LoRA refinement only). 0 since 2026-12-24: without
    # it the specialist was stronger and the reward drove it, on fresh seeds 27-36 (pre-registered; 1 is the
    # setting of before, benchmarks/rl_factorial.py, docs/refinement.md)
    w_subscore: float = 0.0
    is_clip: float = 5.0  # importance weights are clipped to [0, is_clip] (a safety bound; logged)
    # imitation masks (AlgEngine): no imitation KL on the hard cases themselves, nor on scenes whose
    # imitation target (the vocabulary entry nearest the expert) scores <= imitation_min_pdms
    imitation_on_hard: bool = False
    imitation_min_pdms: float = 0.8
    # GRPO's KL to the reference policy, here the frozen generalist: beta * KL(pi_k || pi_gen) on the
    # RL scenes (a trust region against forgetting); beta_on_hard: false keeps it off the hard cases.
    # Chosen on the val splits of seeds 0-2 (0, 0.3, 1, 3; on / off the hard cases; docs/refinement.md).
    # The diffusion planner's refinement has none (it warns and runs without).
    beta: float = 1.0
    beta_on_hard: bool = False
    bootstrap: bool = True  # each member trains on its own bootstrap resample of the RL set
    seed: int = 0
    threads: int = 2
    device: str = "cpu"  # cpu, cuda, cuda:N or auto (r2se.planner.device)
    amp: bool = False  # bfloat16 autocast of the forward passes, on CUDA only
    diffusion: DiffusionRefineConfig = field(default_factory=DiffusionRefineConfig)

    def __post_init__(self) -> None:
        check_device_name(self.device, "refine.device")
        if isinstance(self.adapters, dict):
            object.__setattr__(self, "adapters", from_dict(AdapterConfig, self.adapters))
        if isinstance(self.diffusion, dict):
            object.__setattr__(self, "diffusion", from_dict(DiffusionRefineConfig, self.diffusion))
        if self.group_size < 2:
            raise ConfigError(f"refine.group_size = {self.group_size}: group-relative advantages need G >= 2")
        if self.epochs < 1 or self.batch_size < 1 or self.inner_steps < 1:
            raise ConfigError("refine: epochs, batch_size and inner_steps must be >= 1")
        if self.objective not in ("dense", "dense_target", "sampled"):
            raise ConfigError(f"refine.objective = {self.objective!r}: 'dense', 'dense_target' or 'sampled'")
        if self.tau <= 0:
            raise ConfigError(f"refine.tau = {self.tau}: the target temperature must be > 0")
        if not self.rl_temperature > 0:
            raise ConfigError(f"refine.rl_temperature = {self.rl_temperature}: the temperature must be > 0 "
                              "(1 is the policy itself; 0.25 is sharper)")
        if not 0 <= self.imitation_min_pdms <= 1:
            raise ConfigError(f"refine.imitation_min_pdms = {self.imitation_min_pdms}: a PDMS in [0, 1]")
        if min(self.w_reward, self.lam, self.alpha_pretrain, self.beta, self.w_subscore) < 0:
            raise ConfigError("refine: w_reward, lam, alpha_pretrain, beta and w_subscore must be >= 0")


@dataclass(frozen=True)
class FinetuneConfig:
    """The second specialist (not in the paper): the whole generalist fine-tuned with R2SE's own RL objective
    on the RL set, behind its preference margin M_ft (docs/refinement.md). The calibrate stage chooses its
    margin on val, then picks between it and the gated LoRA ensemble (ID0) on a held-out sample."""

    enabled: bool = True
    # full fine-tuning's lr: 5e-5 was val's choice on 9 of the 10 seeds that tried 5e-5, 2e-4 and 1e-3
    lr: float = 5e-5
    # where the pick between ID0 and FT_M is made: "heldout" (a second held-out benchmark's val split:
    # ``heldout``, or when empty the preset's own ``<preset>-heldout``, built on demand) or "val"
    pick_on: str = "heldout"
    heldout: str = ""  # a benchmark folder whose val split is the held-out sample; empty: data/<preset>-heldout

    def __post_init__(self) -> None:
        if not 0 < self.lr < 1:
            raise ConfigError(f"finetune.lr = {self.lr}: a learning rate in (0, 1), e.g. 5e-5")
        if self.pick_on not in ("heldout", "val"):
            raise ConfigError(f"finetune.pick_on = {self.pick_on!r}: 'heldout' (a larger sample than val) or 'val'")
        if self.heldout and self.pick_on != "heldout":
            raise ConfigError(f"finetune.heldout = {self.heldout!r} is read only with finetune.pick_on = 'heldout'")


@dataclass(frozen=True)
class AgentConfig:
    """The CARLA leaderboard agent (``r2se.closedloop.leaderboard.agent``): which planner drives."""

    run: str | None = None  # a finished r2se run folder ...
    planner: str = "r2se"  # ... and which of its planners: generalist | r2se | r2se_online | ft_margin | pick | ego_mlp
    #   | specialist | specialist_online (ID4, no gate)
    checkpoint: str | None = None  # or one planner checkpoint (.safetensors) instead of run + planner
    sensor_seed: int = 0  # seed of the sensor model's noise

    def __post_init__(self) -> None:
        if (self.run is None) == (self.checkpoint is None):
            raise ConfigError("give either 'run' (with 'planner') or 'checkpoint', not both or neither")
        if self.planner not in ("generalist", "r2se", "r2se_online", "ft_margin", "pick", "ego_mlp", "specialist",
                                "specialist_online"):
            raise ConfigError(f"field 'planner' = {self.planner!r}: generalist, r2se, r2se_online, ft_margin, pick, "
                              "ego_mlp, specialist or specialist_online")
        if not isinstance(self.sensor_seed, int) or isinstance(self.sensor_seed, bool):
            raise ConfigError(f"field 'sensor_seed' = {self.sensor_seed!r}: an integer")


# the refined variants a gate can open onto (r2se.run.VARIANTS)
GATED_ENSEMBLES = ("ID4", "ID3", "ID2")


@dataclass(frozen=True)
class GateConfig:
    """Self-aware expansion (Eq. 16 / Algorithm 2): specialist iff P_tail(U) > sigma (as the paper writes)."""

    sigma: float = 0.75
    tail: str = "gpd"  # gpd | power_law | lognormal | percentile | kde
    specialist_when: str = "cdf_above"  # "cdf_above": specialist iff P(U) > sigma (Eq. 16); "cdf_below": reversed
    u0: str = "zero"  # GPD location: "zero" (U >= 0) or "min" (just below the smallest hard-case U)
    # which hard cases the tail is fitted on: "val" (the validation scenes the mining rule selects, held
    # out from refinement) or "train" (the mined training hard cases themselves, in-sample)
    fit_on: str = "val"
    # choose sigma on the validation split (the grid value with the best val PDMS; ties: the larger
    # sigma, i.e. fewer specialist plans); false: use ``sigma`` as given
    choose_sigma: bool = True
    # with choose_sigma: only the sigmas whose val forget rate (share of val scenes whose PDMS drops against
    # the generalist) is <= forget_budget compete, 1.0 (the gate closed) among them; None: no budget.
    # 0.02 is the forgetting target itself; cross-fitted on val (seeds 0-2) it cost 0.06 PDMS (docs/refinement.md)
    forget_budget: float | None = 0.02
    sigma_grid: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 0.9, 0.95)
    # r2se's second condition (not in the paper): the specialist plays only where also D > doubt_min, D = 1 -
    # the specialist's predicted PDMS of the generalist's own plan (r2se.expansion.uncertainty.plan_doubt).
    # With choose_sigma, (sigma, doubt_min) are chosen together on val over sigma_grid x doubt_grid; an empty
    # doubt_grid keeps doubt_min as given. doubt_min = 0 is the paper's gate (always in the choice). Needs a
    # sub-score head (else the gate warns and uses U alone). Cross-fitted on the val splits of seeds 0-4 under the
    # 2 % budget: 89.80 against 89.46 for U alone (benchmarks/gate_signals.py, docs/refinement.md)
    doubt_grid: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
    doubt_min: float = 0.0
    # r2se's third condition (not in the paper): the specialist plays only where also M > margin_min, M = log
    # pi_spec(a_spec) - log pi_spec(a_gen) [nats], how much more the members' mean policy prefers its own plan
    # over the generalist's (r2se.expansion.uncertainty.preference_margin). With choose_sigma, (sigma, doubt_min,
    # margin_min) are chosen together on val over sigma_grid x (0, *doubt_grid) x (0, *margin_grid); an empty
    # margin_grid keeps margin_min as given. margin_min = 0 leaves the gate without it (always in the choice).
    # Needs the members' log-probabilities over shared candidates (not a planner's own plans). Cross-fitted on the
    # val splits of seeds 0-4 under the 2 % budget: 89.95 against 89.48 without it (benchmarks/margin_gate.py)
    margin_grid: tuple[float, ...] = (0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.2,
                                      0.3, 0.5, 0.75, 1.0, 1.5, 2.0)
    margin_min: float = 0.0
    # the refined ensemble the gate opens onto (ID0 is it behind the gate): "ID4" (the paper's: imitation kept,
    # cost and reward), "ID3" (no imitation kept) or "ID2" (no reward). Without the ablations only this one is
    # refined. ID3 behind the gate on fresh seeds 22-24: -0.10 [-0.32, +0.11] test PDMS against ID4, so ID4 stays
    # (docs/refinement.md, "The gate on the no-imitation ensemble?")
    ensemble: str = "ID4"

    def __post_init__(self) -> None:
        if self.ensemble not in GATED_ENSEMBLES:
            raise ConfigError(f"gate.ensemble = {self.ensemble!r}: one of {', '.join(GATED_ENSEMBLES)} (the refined "
                              "variant the gate opens onto)")
        if not 0 <= self.sigma <= 1:
            raise ConfigError(f"gate.sigma = {self.sigma}: a probability in [0, 1]")
        object.__setattr__(self, "doubt_grid", tuple(float(x) for x in self.doubt_grid))
        if not all(0 <= x < 1 for x in (*self.doubt_grid, self.doubt_min)):
            raise ConfigError(f"gate.doubt_grid = {list(self.doubt_grid)}, gate.doubt_min = {self.doubt_min}: doubts "
                              "in [0, 1) (1 - a predicted PDMS); 0 is the paper's gate")
        object.__setattr__(self, "margin_grid", tuple(float(x) for x in self.margin_grid))
        if not all(0 <= x < float("inf") for x in (*self.margin_grid, self.margin_min)):
            raise ConfigError(f"gate.margin_grid = {list(self.margin_grid)}, gate.margin_min = {self.margin_min}: "
                              "margins in nats, finite and >= 0; 0 turns the condition off")
        if self.tail not in ("gpd", "power_law", "lognormal", "percentile", "kde"):
            raise ConfigError(f"gate.tail = {self.tail!r}: gpd, power_law, lognormal, percentile or kde")
        if self.specialist_when not in ("cdf_above", "cdf_below"):
            raise ConfigError(f"gate.specialist_when = {self.specialist_when!r}: 'cdf_above' or 'cdf_below'")
        object.__setattr__(self, "sigma_grid", tuple(float(x) for x in self.sigma_grid))
        if self.fit_on not in ("val", "train"):
            raise ConfigError(f"gate.fit_on = {self.fit_on!r}: 'val' (held-out hard cases) or 'train'")
        if not self.sigma_grid or not all(0 <= x <= 1 for x in self.sigma_grid):
            raise ConfigError("gate.sigma_grid: one or more probabilities in [0, 1]")
        if self.u0 not in ("zero", "min"):
            raise ConfigError(f"gate.u0 = {self.u0!r}: 'zero' or 'min'")
        if self.forget_budget is not None and not 0 <= self.forget_budget <= 1:
            raise ConfigError(f"gate.forget_budget = {self.forget_budget}: a share of scenes in [0, 1], or null "
                              "for no budget")
