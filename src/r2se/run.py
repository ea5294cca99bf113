"""``r2se run``: the whole R2SE pipeline on an embedded benchmark preset, stage by stage.

    data -> pretrain -> mine -> refine -> finetune -> calibrate -> evaluate -> report

Each stage writes ``<out>/<stage>/`` with its artifact, its ``config.json`` and a ``done.json``
marker carrying a key of its config and inputs. A rerun skips stages whose marker matches;
``force`` redoes a stage and every stage after it. Pretraining and refinement checkpoint every
epoch and resume, the other stages are deterministic recomputations, so a run killed anywhere and
rerun reaches the same final numbers.

Roadmap variants (the paper's Table "Roadmap from Hydra-MDP to R2SE-MDP"):
  ID1 IL (the generalist) | ID2 IL + GRPO-cost (no reward term) | ID3 GRPO-cost + GRPO-RL (no IL)
  ID4 IL + cost + RL (specialist always on) | ID0 = ID4 + self-aware expansion (the gate)
and, not in the paper (``finetune``; docs/refinement.md): FT the whole generalist fine-tuned with the same
RL objective | FT_M = FT behind its preference margin | pick = ID0 or FT_M, whichever a held-out sample picks
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from r2se import pipeline
from r2se.config import (ConfigError, FinetuneConfig, GateConfig, MineConfig, PretrainConfig, RefineConfig, from_dict,
                         load_config, to_dict)
from r2se.data.io import atomic_save_npy, atomic_write_bytes
from r2se.planner.registry import check_spec

log = logging.getLogger("r2se.run")
STAGES = ("data", "pretrain", "mine", "refine", "finetune", "calibrate", "evaluate", "report")
VARIANTS = {"ID4": {}, "ID2": {"w_reward": 0.0}, "ID3": {"alpha_pretrain": 0.0}}
# stages recomputed from scratch when redone (pretrain and refine resume from their checkpoints instead; finetune
# trains again from the generalist, about 2.5 min on the default preset)
STATELESS_STAGES = ("mine", "finetune", "calibrate", "evaluate", "report")


@dataclass(frozen=True)
class RunConfig:
    preset: str = "default"
    seed: int = 0
    # benchmark folder. Empty: data/<preset>, built (or completed) by the data stage with data_seed.
    # A folder given here that already holds a benchmark is used as it is and never written to: its
    # manifest is verified and recorded, and the derived caches go to <out>/derived.
    data: str = ""
    data_seed: int = 0  # seed of the benchmark the data stage builds itself
    # the planner that is pretrained, mined, refined and gated: generalist, ego_mlp, diffusion (its own plans,
    # scored online: r2se.eval.online), or a user's class as module:Class categorical over the vocabulary
    # (e.g. examples.my_planner:PooledBevPlanner; see r2se.planner.registry)
    planner: str = "generalist"
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    mine: MineConfig = field(default_factory=MineConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)  # the second specialist and the held-out pick
    ablations: bool = True  # also refine ID2 and ID3
    sigma_sweep: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.9, 0.95)
    workers: int = 0  # 0: one per core

    def __post_init__(self) -> None:
        for name, cls in (("pretrain", PretrainConfig), ("mine", MineConfig), ("refine", RefineConfig),
                          ("gate", GateConfig), ("finetune", FinetuneConfig)):
            if isinstance(getattr(self, name), dict):
                object.__setattr__(self, name, from_dict(cls, getattr(self, name), name))
        object.__setattr__(self, "sigma_sweep", tuple(float(s) for s in self.sigma_sweep))
        check_spec(self.planner, "planner")
        if self.planner == "diffusion" and self.refine.objective != "dense":  # before any stage runs
            raise ConfigError(f"refine.objective = {self.refine.objective!r}: the diffusion planner's refinement "
                              "implements 'dense' only (a mode term over every mode, a plan term over its own chains)")
        if self.planner == "diffusion" and self.refine.device != "cpu":
            raise ConfigError(f"refine.device = {self.refine.device!r}: the diffusion planner's refinement runs on the "
                              "CPU (its plans are scored there at every step); for a GPU elsewhere set pretrain.device "
                              "alone (--set pretrain.device=cuda, not --device)")
        if self.preset not in ("smoke", "default", "large"):
            raise ConfigError(f"preset = {self.preset!r}: smoke, default or large")
        if not all(0 <= s <= 1 for s in self.sigma_sweep):
            raise ConfigError(f"sigma_sweep = {list(self.sigma_sweep)}: probabilities in [0, 1]")
        if self.workers < 0:
            raise ConfigError(f"workers = {self.workers}: 0 (one per core) or a positive number of processes")
        if self.data_seed < 0:
            raise ConfigError(f"data_seed = {self.data_seed}: a seed >= 0")

    @property
    def data_dir(self) -> Path:
        return Path(self.data or Path("data") / self.preset)

    def seeded(self) -> "RunConfig":
        """Every stage's seed follows the run seed (the data and the vocabulary stay fixed)."""
        s = self.seed
        ad = replace(self.refine.adapters, seed=s)
        return replace(self, pretrain=replace(self.pretrain, seed=s), mine=replace(self.mine, seed=s),
                       refine=replace(self.refine, seed=s, adapters=ad))


def _keyed(cfg) -> dict:
    """A training config as it enters a stage key: the device fields are left out at their CPU defaults,
    and the diffusion head's at theirs, so the runs made before these fields existed keep their keys. A
    refinement config is keyed as its resume key is (``refine_key``: the fields added later, at their
    old behaviour, are left out)."""
    from r2se.config import DiffusionConfig, refine_key

    d = refine_key(cfg) if isinstance(cfg, RefineConfig) else to_dict(cfg)
    if d.get("device") == "auto" and _auto_is_cpu():  # `--device auto` on a machine without a GPU: the CPU's key
        d["device"] = "cpu"
    for name, default in (("device", "cpu"), ("amp", False)):
        if d.get(name) == default:
            d.pop(name, None)
    if isinstance(d.get("model"), dict) and d["model"].get("diffusion") == to_dict(DiffusionConfig()):
        d["model"].pop("diffusion")  # nor the diffusion head's settings at their defaults (added later)
    return d


def _auto_is_cpu() -> bool:
    """Whether device ``auto`` is the CPU here (no CUDA device): a run started with ``--device auto`` then
    trains exactly as on ``cpu`` and keeps the stages it finished there."""
    from r2se.planner.device import resolve_device

    return resolve_device("auto").type == "cpu"


def _gate_keyed(gate) -> dict:
    """The gate config as it enters a stage key: no forgetting budget is left out (added later)."""
    d = to_dict(gate)
    if d.get("forget_budget") is None:
        d.pop("forget_budget", None)
    if not d.get("doubt_grid") and not d.get("doubt_min"):  # the paper's gate (doubt added later)
        d.pop("doubt_grid", None)
        d.pop("doubt_min", None)
    if not d.get("margin_grid") and not d.get("margin_min"):  # no margin condition (added later)
        d.pop("margin_grid", None)
        d.pop("margin_min", None)
    if d.get("ensemble") == "ID4":  # the gate on ID4, as before the choice existed
        d.pop("ensemble", None)
    return d


def _condition_grid(values, grid: tuple, given: float, choose: bool, name: str, needs: str, lacks: str) -> tuple:
    """The thresholds the calibrate stage tries for one of the gate's extra conditions (D or M): (0, *grid) when
    it chooses on val, else the configured one; (0,) with a warning when the planner does not give ``values``."""
    if values is not None:
        return (0.0, *grid) if choose else (given,)
    if given > 0:
        raise ConfigError(f"gate.{name} = {given} needs {needs}; set gate.{name}=0")
    if grid:
        log.warning("gate: this planner %s: the gate goes without it", lacks)
    return (0.0,)


def _key(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=2, default=float).encode())


def file_record(path: Path) -> dict:
    """{sha256, size, mtime_ns} of a file (its content hash, and what tells cheaply that it changed)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    st = path.stat()
    return {"sha256": h.hexdigest(), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def changed(path: Path, rec: dict) -> str:
    """Why ``path`` no longer matches its record ("" if it does). Size and mtime unchanged: trusted;
    otherwise the content hash decides (a copy or a touch with the same bytes is not a change)."""
    try:
        st = path.stat()
    except OSError:
        return "missing"
    if st.st_size != rec.get("size"):
        return f"size {st.st_size} B, was {rec.get('size')} B (truncated or rewritten)"
    if st.st_mtime_ns == rec.get("mtime_ns"):
        return ""
    return "" if file_record(path)["sha256"] == rec.get("sha256") else "content changed (sha256 differs)"


# files of a stage folder that are not its artifact: its own bookkeeping, TensorBoard event files
# (they carry wall-clock times) and temporary files of an interrupted write
_NOT_ARTIFACTS = ("done.json", "config.json")


def stage_artifacts(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name not in _NOT_ARTIFACTS
                  and "tensorboard" not in p.relative_to(folder).parts and not p.name.endswith(".tmp")
                  and not p.name.startswith("."))


class RunLocked(RuntimeError):
    """Another r2se run holds the lock on this --out."""


class Run:
    """One run folder. Each stage's ``done.json`` records its key (its config and the content hashes of
    the artifacts of every earlier stage, so a redone stage redoes what depends on it) and the hashes of
    its own artifacts, which a rerun verifies (a truncated or changed artifact is redone, with a log
    line saying why)."""

    def __init__(self, cfg: RunConfig, out: str | Path, progress: bool = True):
        self.cfg = cfg.seeded()
        self.out = Path(out)
        self.progress = progress
        self.workers = cfg.workers or None
        self.seconds: dict[str, float] = {}
        self.speed: dict | None = None  # this invocation's speed probe (r2se.machine), measured when it starts
        self._cache: dict = {}
        self._lock_fh = None
        self._prebuild = None  # (process, its stderr) of the held-out sample's background build

    # ------------------------------------------------------------------ bookkeeping
    def uses_foreign_data(self) -> bool:
        """A ``data`` folder given in the config that held a benchmark before this run: it is used as it
        is and never written to (decided once: a folder this run built stays its own)."""
        if "foreign" not in self._cache:
            m = self._marker("data")
            if m is not None and "foreign_data" in m:
                self._cache["foreign"] = bool(m["foreign_data"])
            else:
                self._cache["foreign"] = bool(self.cfg.data) and (self.cfg.data_dir / "manifest.json").exists()
        return self._cache["foreign"]

    @property
    def derived_dir(self) -> Path:
        """Where the data-derived caches (vocabulary, features, score caches) live: under the benchmark
        when r2se built it, under the run folder for a benchmark it uses as it is."""
        return self.out / "derived" if self.uses_foreign_data() else self.cfg.data_dir / "derived"

    def _config_parts(self, stage: str) -> list:
        c = self.cfg
        parts = {"data": [c.preset, c.data_dir.as_posix(), c.data_seed], "pretrain": [_keyed(c.pretrain), c.planner],
                 "mine": [to_dict(c.mine)],
                 "refine": [_keyed(c.refine), c.ablations] + ([] if c.ablations or c.gate.ensemble == "ID4"
                                                              else [c.gate.ensemble]),
                 "finetune": [c.finetune.enabled, c.finetune.lr],
                 "calibrate": [_gate_keyed(c.gate), c.finetune.pick_on, c.finetune.heldout],
                 "evaluate": [_gate_keyed(c.gate), c.sigma_sweep], "report": [1]}
        return parts[stage]

    def _marker(self, stage: str) -> dict | None:
        try:
            m = json.loads((self.out / stage / "done.json").read_text())
            return m if isinstance(m, dict) else None
        except (OSError, ValueError):
            return None

    def stage_key(self, stage: str) -> str | None:
        """The stage's config and the output digests of every earlier stage; None if one is not done."""
        i = STAGES.index(stage)
        inputs = []
        for s in STAGES[:i]:
            m = self._marker(s)
            if m is None or "outputs_digest" not in m:
                return None
            inputs.append(m["outputs_digest"])
        return _key([self._config_parts(s) for s in STAGES[: i + 1]] + inputs)

    def check_done(self, stage: str) -> tuple[bool, str]:
        """(done, why not): the marker's key matches and every recorded artifact is unchanged."""
        m = self._marker(stage)
        if m is None:
            return False, "not run yet" if not (self.out / stage).exists() else "no valid done.json"
        key = self.stage_key(stage)
        if m.get("key") != key:
            return False, "its config or an earlier stage's output changed"
        base = self.cfg.data_dir if stage == "data" else self.out / stage
        for rel, rec in (m.get("outputs") or {}).items():
            why = changed(base / rel, rec)
            if why:
                return False, f"{rel}: {why}"
        return True, ""

    def done(self, stage: str) -> bool:
        return self.check_done(stage)[0]

    def _outputs(self, stage: str) -> dict[str, dict]:
        if stage == "data":  # the benchmark's manifest and shards (not the shared derived caches)
            d = self.cfg.data_dir
            man = json.loads((d / "manifest.json").read_text())
            rels = ["manifest.json"] + [sh["path"] for sh in man["shards"]]
            return {rel: file_record(d / rel) for rel in rels}
        folder = self.out / stage
        return {p.relative_to(folder).as_posix(): file_record(p) for p in stage_artifacts(folder)}

    def finish(self, stage: str, seconds: float, extra: dict | None = None) -> None:
        _write_json(self.out / stage / "config.json", to_dict(self.cfg))
        from r2se.planner.checkpoint import compute_platform

        outputs = self._outputs(stage)
        digest = _key(sorted((k, v["sha256"]) for k, v in outputs.items()))
        _write_json(self.out / stage / "done.json", {"key": self.stage_key(stage), "seconds": round(seconds, 2),
                                                     "platform": compute_platform(), "speed_probe": self.speed,
                                                     "outputs_digest": digest, "outputs": outputs, **(extra or {})})

    def lock(self) -> None:
        """An exclusive lock on ``<out>/run.lock`` for the whole run (released when the process ends, even
        by kill -9). A second run on the same folder raises :class:`RunLocked` naming the holder."""
        import fcntl
        import os
        import socket

        self.out.mkdir(parents=True, exist_ok=True)
        fh = open(self.out / "run.lock", "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise RunLocked(f"{self.out}: another r2se run is using this folder ({holder}); wait for it to finish, "
                            "or choose another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        fh.flush()
        self._lock_fh = fh

    def unlock(self) -> None:
        if self._lock_fh is not None:
            self._lock_fh.close()  # closing releases the flock
            self._lock_fh = None

    def run(self, force: tuple[str, ...] = ()) -> dict:
        self.lock()
        try:
            return self._run(force)
        finally:
            self._stop_prebuild()
            self.unlock()

    def _run(self, force: tuple[str, ...]) -> dict:
        from r2se.machine import describe, speed_probe
        from r2se.planner.checkpoint import compute_platform

        log.info("compute platform: %s (the same seed gives the same numbers only on the same kernels)",
                 compute_platform())
        first_forced = min((STAGES.index(f) for f in force), default=len(STAGES))
        for i, stage in enumerate(STAGES):
            ok, why = self.check_done(stage) if i < first_forced else (False, "--force")
            if ok:
                self.seconds[stage] = float(self._marker(stage).get("seconds", 0.0))
                log.info("stage %s: done (skipped)", stage)
                continue
            if self.speed is None:  # measured once, before the first stage this invocation runs
                self.speed = speed_probe()
                log.info("speed probe: %s (larger is slower; stage times of runs on the same CPU compare only at "
                         "similar probes)", describe(self.speed))
            log.info("stage %s: running (%s)", stage, why)
            marker = self.out / stage / "done.json"
            if marker.exists():
                marker.unlink()  # from here on the stage is not done until it finishes again
            if stage in STATELESS_STAGES:
                self._clear(stage)
            t0 = time.perf_counter()
            extra = getattr(self, f"stage_{stage}")() or {}
            self.seconds[stage] = time.perf_counter() - t0
            self.finish(stage, self.seconds[stage], extra)
            log.info("stage %s: finished in %.1f s", stage, self.seconds[stage])
        return json.loads((self.out / "report" / "summary.json").read_text())

    def _clear(self, stage: str) -> None:
        """Remove a recomputed stage's old artifacts (e.g. pictures of an earlier config)."""
        import shutil

        folder = self.out / stage
        if folder.is_dir():
            shutil.rmtree(folder)

    # ------------------------------------------------------------------ shared inputs
    def features(self, split: str):
        if split not in self._cache:
            self._cache[split] = pipeline.features(self.cfg.data_dir, split, self.cfg.pretrain.sensor_seed,
                                                   workers=self.workers, progress=self.progress,
                                                   derived=self.derived_dir)
        return self._cache[split]

    def vocab(self):
        return pipeline.vocabulary(self.cfg.data_dir, self.cfg.pretrain.vocab_size, self.cfg.pretrain.vocab_seed,
                                   derived=self.derived_dir)

    def train_scores(self) -> np.ndarray:
        if "scores" not in self._cache:
            self._cache["scores"] = pipeline.score_cache(self.cfg.data_dir, self.vocab(), "train",
                                                         self.features("train").tokens, workers=self.workers,
                                                         progress=self.progress, derived=self.derived_dir)
        return self._cache["scores"]

    @property
    def device(self) -> torch.device:
        """Where mining, calibration and evaluation run the networks: the pretraining config's device."""
        from r2se.planner.device import resolve_device

        return resolve_device(self.cfg.pretrain.device)

    @property
    def planner_folder(self) -> str:
        """``pretrain/<folder>``: ``generalist``, ``ego_mlp``, ``diffusion``, or ``planner`` for a user's
        ``module:Class``."""
        return self.cfg.planner if self.cfg.planner in ("generalist", "ego_mlp", "diffusion") else "planner"

    @property
    def own_plans(self) -> bool:
        """The planner proposes its own plans per scene (diffusion): mining, refinement, the gate and the
        evaluation score them online instead of reading the vocabulary score cache."""
        return self.cfg.planner == "diffusion"

    @property
    def generalist_path(self) -> Path:
        """The checkpoint of the planner that is mined, refined and gated (``cfg.planner``: r2se's
        generalist by default; the ID1 row of the roadmap)."""
        return self.out / "pretrain" / self.planner_folder / "model.safetensors"

    # ------------------------------------------------------------------ stages
    def stage_data(self) -> dict:
        from r2se.bench.build import build, verify_benchmark

        d = self.cfg.data_dir
        if self.uses_foreign_data():  # the user's (or converted) benchmark: verified, recorded, never written
            man = verify_benchmark(d)
            log.info("data: using the benchmark in %s as it is (preset %s, seed %s, %s scenes); derived caches in %s",
                     d, man.get("preset"), man.get("seed"), sum(man["scenes"].values()), self.derived_dir)
        else:
            mp = d / "manifest.json"
            if mp.exists():
                old = json.loads(mp.read_text())
                if old.get("seed") != self.cfg.data_seed and old.get("preset") == self.cfg.preset:
                    raise ConfigError(f"{mp}: this benchmark was built with seed {old.get('seed')}, the run asks for "
                                      f"data_seed {self.cfg.data_seed}; use it with --set data_seed={old.get('seed')}, "
                                      f"or build seed {self.cfg.data_seed} elsewhere with --set data=OTHER_FOLDER")
            man = build(self.cfg.preset, d, seed=self.cfg.data_seed, workers=self.workers, progress=self.progress)
        for split in ("train", "val", "test"):
            if man["scenes"].get(split, 0) < 1:
                raise ConfigError(f"{d}/manifest.json: split {split!r} is empty; the pipeline needs scenes in train, "
                                  "val and test (build a larger preset)")
            self.features(split)
        self.train_scores()
        self.split_scores("val")  # the gate's sigma is chosen on val from every candidate's score
        return {"scenes": man["scenes"], "foreign_data": self.uses_foreign_data(),
                "benchmark": {"preset": man.get("preset"), "seed": man.get("seed"),
                              "config_hash": man.get("config_hash")}}

    def stage_pretrain(self) -> dict:
        from r2se.planner.imitation import pretrain

        voc = self.vocab()
        train, val = self.features("train"), self.features("val")
        self._start_prebuild()
        # the planner to refine, and the ego-status MLP (a baseline row of every report)
        kinds = [self.cfg.planner] + (["ego_mlp"] if self.cfg.planner != "ego_mlp" else [])
        for kind in kinds:
            scores = self.train_scores() if kind == "generalist" and self.cfg.pretrain.model.subscore_heads else None
            folder = self.planner_folder if kind == self.cfg.planner else kind
            pretrain(self.cfg.pretrain, train, voc.poses, self.out / "pretrain" / folder, kind=kind, scores=scores,
                     val=val, progress=self.progress)
        return {"planner": self.cfg.planner}

    def split_scores(self, split: str) -> np.ndarray:
        """The score cache [N, M, 7] of a split (train and val are built by the data stage, once per benchmark)."""
        if split == "train":
            return self.train_scores()
        key = f"scores_{split}"
        if key not in self._cache:
            self._cache[key] = pipeline.score_cache(self.cfg.data_dir, self.vocab(), split, self.features(split).tokens,
                                                    workers=self.workers, progress=self.progress,
                                                    derived=self.derived_dir)
        return self._cache[key]

    def planner_candidates(self, split: str) -> dict[str, np.ndarray]:
        """The planner's own plans of a split (``own_plans``): candidates [N, A, 8, 3], log_probs [N, A],
        perception loss [N] (one forward pass, :func:`r2se.planner.imitation.planner_forward`) and the
        plans' PDM scores [N, A, 7], scored online (r2se.eval.online); kept for the run's lifetime."""
        from r2se.eval.online import score_candidates
        from r2se.planner.imitation import planner_forward

        key = f"own_{split}"
        if key not in self._cache:
            fs = self.features(split)
            lp, per, cand = planner_forward(self.generalist_path, fs, self.cfg.pretrain.device, workers=self.workers,
                                            progress=self.progress, candidates=True)
            tokens = [str(t) for t in fs.tokens]
            sc = score_candidates(self.cfg.data_dir, split, dict(zip(tokens, cand)), self.workers, self.progress)
            self._cache[key] = {"candidates": cand, "log_probs": lp, "perception": per,
                                "scores": np.stack([sc[t] for t in tokens])}
        return self._cache[key]

    def pair_pdms(self, split: str, o: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """PDMS [N] of the generalist's and the specialist's plans of :meth:`members_outputs` ``o`` on a
        split: read from the vocabulary score cache, or scored online for a planner with its own plans."""
        if not self.own_plans:
            sv, n = self.split_scores(split), np.arange(len(o["generalist_choice"]))
            return sv[n, o["generalist_choice"], 6], sv[n, o["specialist_choice"], 6]
        from r2se.eval.online import score_candidates

        tokens = [str(t) for t in self.features(split).tokens]
        plans = {t: np.stack([o["generalist_plan"][i], o["specialist_plan"][i]]) for i, t in enumerate(tokens)}
        sc = score_candidates(self.cfg.data_dir, split, plans, self.workers, self.progress)
        pd = np.stack([sc[t][:, 6] for t in tokens])  # [N, 2]
        return pd[:, 0].astype(np.float64), pd[:, 1].astype(np.float64)

    def difficulty(self, split: str) -> dict[str, np.ndarray]:
        """The generalist's F_X on a split and what it is made of: F, F_per, F_ent, PDMS (of its
        chosen plan), ceiling (best-of-M PDMS), log_probs [N, M] and the hard cases by the mining rule."""
        from r2se.mining.hard_cases import case_difficulty, ceiling, normalized_entropy, select_hard
        from r2se.planner.imitation import planner_forward

        fs, scores = self.features(split), self.split_scores(split)
        # the forward pass: in this process on the local engine, as tasks over the cluster on Ray
        if self.own_plans:  # the planner's own modes, scored online; the ceiling stays the vocabulary's (the scene's)
            own = self.planner_candidates(split)
            lp, per = own["log_probs"], own["perception"]
            pdms = own["scores"][np.arange(len(fs)), lp.argmax(1), 6].astype(np.float64)
        else:
            lp, per = planner_forward(self.generalist_path, fs, self.cfg.pretrain.device, workers=self.workers,
                                      progress=self.progress)
            pdms = scores[np.arange(len(fs)), lp.argmax(1), 6]
        mc = self.cfg.mine
        d = case_difficulty(pdms, per, normalized_entropy(lp), mc.beta_per, mc.beta_ent)
        d["ceiling"] = ceiling(scores[..., 6])
        d["hard"] = select_hard(d["F"], mc.eps_percent, d["ceiling"] >= mc.min_ceiling)
        d["log_probs"] = lp
        return d

    def stage_mine(self) -> dict:
        from r2se.mining.hard_cases import rl_set

        fs, scores = self.features("train"), self.train_scores()
        mc = self.cfg.mine
        d = self.difficulty("train")
        hard, pdms = d["hard"], d["F_plan"]
        if len(hard) == 0:
            raise ConfigError(f"mine: no training scene is a hard case (eps {mc.eps_percent} % of {len(fs)} scenes with a "
                              f"ceiling >= {mc.min_ceiling}); raise mine.eps_percent or lower mine.min_ceiling "
                              "(e.g. --set mine.eps_percent=10), or use a larger preset")
        rl = rl_set(hard, fs.episode, fs.frame, fs.family, mc.clip_halfwidth, mc.n_normal_clips, mc.retrieval, mc.seed)
        role = dict(zip(rl["index"].tolist(), rl["role"].tolist()))
        rank = np.empty(len(fs), dtype=np.int64)
        rank[np.lexsort((np.arange(len(fs)), -d["F"]))] = np.arange(len(fs))
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["token", "family", "episode", "frame", "PDMS", "ceiling", "F_per", "F_ent", "F", "rank", "hard",
                    "rl_role"])
        for i in range(len(fs)):
            w.writerow([fs.tokens[i], fs.family[i], int(fs.episode[i]), int(fs.frame[i]), f"{pdms[i]:.6f}",
                        f"{d['ceiling'][i]:.6f}", f"{d['F_per'][i]:.6f}", f"{d['F_ent'][i]:.6f}", f"{d['F'][i]:.6f}", int(rank[i]),
                        int(i in set(hard.tolist())), role.get(i, "")])
        atomic_write_bytes(self.out / "mine" / "hard_cases.csv", buf.getvalue().encode())
        man = {"format": "r2se.hard_cases/1", "split": "train", "n_scenes": len(fs),
               "hard_index": hard.tolist(), "hard_tokens": [str(fs.tokens[i]) for i in hard],
               "rl_index": rl["index"].tolist(), "rl_role": rl["role"].tolist(),
               "counts": {"hard": int(len(hard)), "rl": int(len(rl["index"])),
                          **{r: int((rl["role"] == r).sum()) for r in ("hard", "clip", "normal")}},
               "generalist_train_pdms": float(pdms.mean()), "hard_pdms": float(pdms[hard].mean()),
               "hard_ceiling": float(d["ceiling"][hard].mean()),
               "failures": {"generalist_failures": int((pdms < 0.5).sum()),
                            "fixable_failures": int(((pdms < 0.5) & (d["ceiling"] >= 0.8)).sum()),
                            "eligible": int((d["ceiling"] >= mc.min_ceiling).sum()),
                            "hard_failures": int((pdms[hard] < 0.5).sum()),
                            "hard_ceiling_below_0.5": int((d["ceiling"][hard] < 0.5).sum())},
               "sign_convention": "F_ent = H(pi) / log M (more entropy = harder); F_per = L_per / max L_per"}
        _write_json(self.out / "mine" / "manifest.json", man)
        log.info("mined %d hard cases (eps %.1f %%, ceiling >= %.2f): generalist PDMS %.3f, ceiling %.3f; "
                 "RL set %d scenes", len(hard), mc.eps_percent, mc.min_ceiling, man["hard_pdms"], man["hard_ceiling"],
                 len(rl["index"]))
        return man["counts"]

    def manifest(self) -> dict:
        return json.loads((self.out / "mine" / "manifest.json").read_text())

    def stage_refine(self) -> dict:
        from r2se.refine.trainer import refine

        man = self.manifest()
        fs, scores = self.features("train"), self.train_scores()
        gv = self.cfg.gate.ensemble
        variants = VARIANTS if self.cfg.ablations else {gv: VARIANTS[gv]}
        rl, hard = np.asarray(man["rl_index"]), np.asarray(man["hard_index"])
        if self.own_plans:  # the diffusion planner: its sampled plans scored online (r2se.refine.diffusion)
            import os

            from r2se.eval.online import OnlineScorer
            from r2se.planner.imitation import load_planner
            from r2se.refine.diffusion import refine_diffusion

            voc = self.vocab().poses
            with OnlineScorer.for_tokens(self.cfg.data_dir, "train", [str(fs.tokens[i]) for i in np.unique(rl)],
                                         workers=self.workers or os.cpu_count() or 1) as scorer:
                for name, over in variants.items():
                    planner, _ = load_planner(self.generalist_path)
                    refine_diffusion(replace(self.cfg.refine, **over), planner, fs, rl, scorer, voc, scores, hard,
                                     progress=self.progress, out_dir=self.out / "refine" / name,
                                     planner_path=self.generalist_path)
            return {"plans_scored_online": scorer.plans_scored}
        for name, over in variants.items():
            cfg = replace(self.cfg.refine, **over)
            refine(cfg, self.generalist_path, fs, rl, scores, self.out / "refine" / name,
                   progress=self.progress, hard_index=hard)
        return {}

    def stage_finetune(self) -> dict:
        """The second specialist: every weight of the generalist fine-tuned with R2SE's own RL objective on the
        RL set (``r2se.refine.baselines.finetune``, method ``ft_rl``, at ``finetune.lr``), kept as
        ``finetune/model.safetensors`` with the SHA-256 of the generalist and RL set it started from."""
        from r2se.refine import baselines as B

        fc = self.cfg.finetune
        if not fc.enabled:
            log.info("finetune: off (finetune.enabled = false): ID0 is the only specialist")
            return {"enabled": False}
        if self.own_plans:
            log.warning("finetune: skipped: the %s planner samples its own plans, and the fine-tuned specialist's "
                        "objective and margin need a shared vocabulary; ID0 is the only specialist", self.cfg.planner)
            return {"enabled": False, "skipped": "a planner with its own plans"}
        man = self.manifest()
        rl, hard = np.asarray(man["rl_index"]), np.asarray(man["hard_index"])
        _, hist = B.finetune_and_keep(self.out / "finetune" / "model.safetensors", "ft_rl", self.cfg.refine,
                                      self.generalist_path, self.features("train"), rl, self.train_scores(), hard,
                                      fc.lr, progress=self.progress)
        log.info("finetune: the whole planner fine-tuned on %d RL scenes at lr %g (%d epochs)", len(rl), fc.lr,
                 len(hist))
        return {"enabled": True, "lr": fc.lr, "rl_scenes": int(len(rl)), "last_epoch": hist[-1] if hist else {}}

    def finetuned(self):
        """The fine-tuned specialist of the finetune stage (``finetune/model.safetensors``), or None when it is off."""
        from r2se.planner.imitation import load_planner

        path = self.out / "finetune" / "model.safetensors"
        if not path.exists():
            return None
        return load_planner(path)[0].eval()

    def heldout_dir(self) -> tuple[Path | None, Path | None, str]:
        """(benchmark folder, derived-cache folder, why) of the held-out sample the calibrate stage picks on:
        ``finetune.heldout`` as given (verified, never written to), else ``<data>-heldout`` built on demand from
        the preset's held-out preset (``default-heldout``) with the run's data seed; (None, None, why) when
        there is none (a benchmark the run did not build, or a preset without one): the pick falls back to val."""
        from r2se.bench.build import build

        d, derived, why, name = self._heldout_target()
        if name is not None:
            self._wait_prebuild()
            log.info("held-out sample: %s (preset %s, built when missing)", d, name)
            build(name, d, seed=self.cfg.data_seed, workers=self.workers, progress=self.progress)
        elif d is not None:
            log.info("held-out sample: %s (%s; derived caches in %s)", d, why, derived)
        return d, derived, why

    def _heldout_target(self) -> tuple[Path | None, Path | None, str, str | None]:
        """:meth:`heldout_dir` without building: (folder, derived folder, why, the preset to build there or None)."""
        from r2se.bench.build import PRESETS, verify_benchmark

        fc = self.cfg.finetune
        if fc.pick_on == "val":
            return None, None, "finetune.pick_on = 'val'", None
        if fc.heldout:
            d = Path(fc.heldout)
            if not (d / "manifest.json").exists():
                raise ConfigError(f"finetune.heldout = {fc.heldout!r}: no benchmark there ({d / 'manifest.json'} is "
                                  "missing); give a folder built by `r2se data build` (its val split is the held-out "
                                  "sample), or leave it empty for the preset's own held-out sample")
            man = verify_benchmark(d)
            if man["scenes"].get("val", 0) < 1:
                raise ConfigError(f"{d}/manifest.json: split 'val' is empty; finetune.heldout needs a benchmark with "
                                  "val scenes (the held-out sample)")
            return d, self.out / "derived-heldout", f"finetune.heldout = {fc.heldout}", None
        name = f"{self.cfg.preset}-heldout"
        if name not in PRESETS:
            return None, None, f"preset {self.cfg.preset} has no held-out preset and finetune.heldout is empty", None
        d = self.cfg.data_dir.with_name(self.cfg.data_dir.name + "-heldout")
        mp = d / "manifest.json"
        if self.uses_foreign_data():  # a benchmark the run did not build: its held-out sibling is used if it is there
            if not mp.exists():
                return None, None, (f"the run uses a benchmark it did not build and there is no {d} beside it "
                                    f"(`r2se data build --preset {name} --out {d}`), and finetune.heldout is empty"), None
            man, main_seed = verify_benchmark(d), json.loads((self.cfg.data_dir / "manifest.json").read_text()).get("seed")
            if man.get("preset") != name or man.get("seed") != main_seed:
                raise ConfigError(f"{mp}: preset {man.get('preset')!r}, seed {man.get('seed')}; the held-out sample "
                                  f"beside {self.cfg.data_dir} must be preset {name!r} with its seed {main_seed}; "
                                  "rebuild it, or set finetune.heldout (or finetune.pick_on=val)")
            return d, self.out / "derived-heldout", f"{name} beside the given benchmark", None
        if mp.exists() and json.loads(mp.read_text()).get("seed") != self.cfg.data_seed:
            raise ConfigError(f"{mp}: this held-out sample was built with another seed than data_seed "
                              f"{self.cfg.data_seed}; remove {d} to rebuild it, or set finetune.heldout")
        return d, d / "derived", f"preset {name}", name

    def _start_prebuild(self) -> None:
        """Start building the held-out sample the calibrate stage will need (:meth:`heldout_dir`: the run's own
        ``<data>-heldout``, when it is missing) in a background process at the lowest CPU priority, with one
        worker (``python -m r2se.pipeline``, :func:`r2se.pipeline.prebuild_benchmark`). Called as pretraining
        starts: its two torch threads leave part of a core idle (they scale 1.4-1.6x from one thread to two,
        docs/scale.md), which the build takes without changing a float of the training."""
        import subprocess
        import sys
        import tempfile

        from r2se.bench.build import PRESETS
        from r2se.parallel import engine_choice

        fc = self.cfg.finetune
        if not fc.enabled or self.own_plans or self._prebuild is not None:
            return
        try:
            d, derived, _, name = self._heldout_target()
        except ConfigError:  # the calibrate stage raises it, with its fix
            return
        ss = self.cfg.pretrain.sensor_seed
        if name is None or ((d / "manifest.json").exists() and (derived / "features" / f"val-s{ss}.npz").exists()):
            return
        if engine_choice(None, None)[0] == "ray":  # the cluster builds it in calibrate, as every other split
            return
        err = tempfile.TemporaryFile()
        cmd = [sys.executable, "-m", "r2se.pipeline", name, str(d), str(self.cfg.data_seed), "val", str(ss),
               json.dumps(PRESETS[name].as_dict())]  # the preset as this process defines it
        self._prebuild = (subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err), err)
        log.info("held-out sample: building %s in the background (nice 19, 1 worker) while the planner trains", d)

    def _wait_prebuild(self) -> None:
        """End the background build of :meth:`_start_prebuild` before the foreground build: one still running is
        stopped (at nice 19 it had only the cores' idle time; the shards it finished are kept, the rest are built
        here with every worker), and a failed one is logged with its message."""
        pre = self._prebuild
        if pre is None:
            return
        proc, err = pre
        rc = proc.poll()
        if rc is None:
            log.info("held-out sample: stopping its background build; what it finished is kept, the rest is built here")
        elif rc:
            err.seek(0)
            tail = err.read().decode(errors="replace").strip().splitlines()[-5:]
            log.warning("held-out sample: the background build exited with %s (%s); building it here",
                        rc, " | ".join(tail) or "no message")
        self._stop_prebuild()  # stops a running one, closes its stderr

    def _stop_prebuild(self) -> None:
        pre = self._prebuild
        if pre is not None:
            proc, err = pre
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except Exception:
                    proc.kill()
                    proc.wait()
            err.close()
            self._prebuild = None

    def choose_specialist(self, ov: dict, g: np.ndarray, use_val: np.ndarray, sp: np.ndarray, tail, gate_params
                          ) -> dict | None:
        """FT_M's margin chosen on val, then the pick between ID0 and FT_M on the held-out sample (or val).
        ``ov``: the ensemble's val outputs; ``g`` / ``sp``: val PDMS [N] of the generalist's / ID4's plan;
        ``use_val``: the chosen gate on val; ``tail``: its tail model; ``gate_params``: (sigma, doubt_min,
        margin_min). None when there is no fine-tuned specialist."""
        from r2se.expansion.gate import choose_margin_gate, decide, forget_rate, pick_system, specialist_plans

        ft = self.finetuned()
        if ft is None:
            return None
        gc = self.cfg.gate
        g, sp = np.asarray(g, dtype=np.float64), np.asarray(sp, dtype=np.float64)
        val = self.features("val")
        n = np.arange(len(val))
        fv = specialist_plans(ft, val, ov["generalist_choice"])
        ft_val = self.split_scores("val")[n, fv["choice"], 6].astype(np.float64)
        mmin = choose_margin_gate(ft_val, g, fv["margin"], gc)
        ftm_val = np.where(fv["margin"] > mmin, ft_val, g)
        r2se_val = np.where(use_val, sp, g)
        rec = {"format": "r2se.specialist/1", "method": "ft_rl", "lr": self.cfg.finetune.lr, "weights": "model.safetensors",
               "closed": bool(np.isinf(mmin)), "margin_min": None if np.isinf(mmin) else mmin,
               "forget_budget": gc.forget_budget,
               "val": {"scenes": int(len(n)), "PDMS_ID1": float(g.mean()), "PDMS_ID0": float(r2se_val.mean()),
                       "PDMS_FT": float(ft_val.mean()), "PDMS_FT_M": float(ftm_val.mean()),
                       "forget_ID0": forget_rate(r2se_val, g), "forget_FT_M": forget_rate(ftm_val, g),
                       "share_FT_M": float(np.mean(fv["margin"] > mmin))}}
        d, derived, why = self.heldout_dir()
        if d is None:
            log.warning("pick: no held-out sample (%s): ID0 and FT_M are compared on val, where their settings were "
                        "chosen (optimistic; see docs/refinement.md)", why)
            rec.update(picked_on="val", why=why)
            a, b, base = r2se_val, ftm_val, g
        else:
            from r2se.eval.online import score_choices

            fs = pipeline.features(d, "val", self.cfg.pretrain.sensor_seed, workers=self.workers, progress=self.progress,
                                   derived=derived)
            oh = self.members_outputs(self.ensemble(gc.ensemble), fs)
            fh = specialist_plans(ft, fs, oh["generalist_choice"])
            # only the three plans the pick compares are scored (the rows of an M-wide score cache, exactly)
            sc = score_choices(d, "val", fs.tokens, self.vocab().poses,
                               np.stack([oh["generalist_choice"], oh["specialist_choice"], fh["choice"]], 1),
                               workers=self.workers, progress=self.progress)[..., 6]  # [N, 3] PDMS
            gh = sc[:, 0].astype(np.float64)
            use_h = decide(tail.cdf(oh["uncertainty"]), gate_params[0], gc.specialist_when, oh.get("doubt"),
                           gate_params[1], oh.get("margin"), gate_params[2])
            a = np.where(use_h, sc[:, 1], gh)
            b = np.where(fh["margin"] > mmin, sc[:, 2], gh)
            base = gh
            rec.update(picked_on="heldout", why=why, heldout={
                "data": d.as_posix(), "scenes": len(fs), "PDMS_ID1": float(gh.mean()), "PDMS_ID0": float(a.mean()),
                "PDMS_FT_M": float(b.mean()), "forget_ID0": forget_rate(a, gh), "forget_FT_M": forget_rate(b, gh),
                "share_ID0": float(use_h.mean()), "share_FT_M": float(np.mean(fh["margin"] > mmin))})
        rec["picked"] = "FT_M" if pick_system(a, b, base, gc.forget_budget) else "ID0"
        log.info("pick on %s (%d scenes): ID0 %.4f (forget %.1f %%), FT_M %.4f (forget %.1f %%, margin_min %s): %s",
                 rec["picked_on"], len(a), a.mean(), 100 * forget_rate(a, base), b.mean(), 100 * forget_rate(b, base),
                 "closed" if rec["closed"] else f"{mmin:g}", rec["picked"])
        return rec

    def specialist(self) -> dict | None:
        """The calibrate stage's choice of the second specialist (``calibrate/specialist.json``), or None."""
        p = self.out / "calibrate" / "specialist.json"
        return json.loads(p.read_text()) if p.exists() else None

    def ensemble(self, variant: str):
        from r2se.refine.trainer import load_ensemble

        return load_ensemble(self.generalist_path, self.out / "refine" / variant / "adapters.safetensors")[0]

    def members_outputs(self, ens, fs) -> dict[str, np.ndarray]:
        from r2se.adapters.ensemble import ensemble_mean
        from r2se.expansion.uncertainty import (ensemble_uncertainty, plan_doubt, preference_margin, rank_under,
                                                top_margin)
        from r2se.planner.imitation import observation

        if self.own_plans:  # plans, not vocabulary choices (r2se.refine.diffusion.members_plans)
            from r2se.refine.diffusion import members_plans

            return members_plans(ens.to(self.device), fs)
        gen, spec, u, doubt, gen_doubt, rank, margin, pref = [], [], [], [], [], [], [], []
        dev = self.device
        ens.to(dev)
        with torch.no_grad():
            for s in range(0, len(fs), 128):
                idx = np.arange(s, min(s + 128, len(fs)))
                out = ens.members(observation(fs, idx).to(dev))
                lp = out[0].cpu()  # [K + 1, B, M]
                gen.append(lp[0].argmax(1).numpy())
                mean = ensemble_mean(lp[1:])
                sc = mean.argmax(1)
                spec.append(sc.numpy())
                pref.append(preference_margin(mean, sc, lp[0].argmax(1)).double().numpy())  # M [nats], the 3rd condition
                rank.append(rank_under(lp[0], sc).numpy())  # where the specialist's plan sits in the generalist's ranking
                margin.append(top_margin(lp[0]).double().numpy())  # [nats] how sure the generalist is of its top plan
                u.append(ensemble_uncertainty(lp[1:].exp()).double().numpy())
                heads = out[1] if isinstance(out[1], dict) else {}  # a generic planner's ensemble gives no heads
                if "subscore_logits" in heads:  # the plan doubt D of the gate's second condition
                    doubt.append(plan_doubt(heads["subscore_logits"][1:].cpu(), lp[0].argmax(1)).double().numpy())
                    gen_doubt.append(plan_doubt(heads["subscore_logits"][:1].cpu(), lp[0].argmax(1)).double().numpy())
        o = {"generalist_choice": np.concatenate(gen), "specialist_choice": np.concatenate(spec),
             "uncertainty": np.concatenate(u), "specialist_rank": np.concatenate(rank),
             "generalist_margin": np.concatenate(margin), "margin": np.concatenate(pref)}
        if len(doubt) == len(gen):
            o["doubt"] = np.concatenate(doubt)
            o["generalist_doubt"] = np.concatenate(gen_doubt)  # the generalist's own head on its own plan
        return o

    def stage_calibrate(self) -> dict:
        """Fit the gate's tail on hard cases' U and (``gate.choose_sigma``) choose sigma on the val split.

        ``gate.fit_on = "val"``: the hard cases are the validation scenes that the mining rule (same F,
        eps and ceiling filter) selects for the generalist, held out from refinement; "train": the mined
        training hard cases themselves (in-sample: the adapters were fitted on them)."""
        from r2se.expansion.gate import choose_gate, decide, gate_grid, sigma_sweep
        from r2se.expansion.gpd import TAILS, fit_tail
        from r2se.report import plot_gpd

        gc = self.cfg.gate
        out = self.out / "calibrate"
        out.mkdir(parents=True, exist_ok=True)
        ens = self.ensemble(gc.ensemble)
        val = self.features("val")
        ov = self.members_outputs(ens, val)
        if gc.fit_on == "val":
            dv = self.difficulty("val")
            hard_val = dv["hard"]
            if len(hard_val) < 3:  # a tiny val split (smoke): the three hardest, fixable or not
                log.warning("only %d val hard cases by the mining rule: fitting the tail on the 3 hardest val scenes",
                            len(hard_val))
                hard_val = np.lexsort((np.arange(len(dv["F"])), -dv["F"]))[:3]
            u = ov["uncertainty"][hard_val]
        else:
            man = self.manifest()
            u = self.members_outputs(ens, self.features("train").subset(np.asarray(man["hard_index"])))["uncertainty"]
            if len(u) < 3:
                raise ConfigError(f"calibrate: the tail fit needs >= 3 hard cases, mine found {len(u)}; raise "
                                  "mine.eps_percent (e.g. --set mine.eps_percent=10), use gate.fit_on=val, or a larger "
                                  "preset")
        atomic_save_npy(out / "u_hard.npy", u)
        atomic_save_npy(out / "u_val.npy", ov["uncertainty"])
        fits, tails = {}, {}
        if len(u) < 3 or not np.isfinite(u).all():
            raise ConfigError(f"calibrate: the tail fit needs >= 3 finite hard-case uncertainties, got {len(u)}; raise "
                              "mine.eps_percent (e.g. --set mine.eps_percent=10) or use a larger preset")
        for kind in TAILS:
            tails[kind] = t = fit_tail(u, kind, gc.u0)
            t.save(out / f"tail_{kind}.json")
            fits[kind] = t.params if kind not in ("percentile", "kde") else {"n": t.n}
        # sigma on the validation split: PDMS of the gated plan per grid value (the val score cache, or online)
        g, sp = self.pair_pdms("val", ov)
        p = tails[gc.tail].cdf(ov["uncertainty"])  # the gate's tail, fitted above
        grid = gate_grid(gc.sigma_grid, gc.forget_budget, gc.specialist_when)
        doubt, margin = ov.get("doubt"), ov.get("margin")
        doubt_grid = _condition_grid(doubt, gc.doubt_grid, gc.doubt_min, gc.choose_sigma, "doubt_min",
                                     "a planner with a sub-score head", "has no sub-score head, so no plan doubt")
        margin_grid = _condition_grid(margin, gc.margin_grid, gc.margin_min, gc.choose_sigma, "margin_min",
                                      "the members' log-probabilities over shared candidates",
                                      "samples its own plans, so no preference margin")
        sweep = sigma_sweep(p, sp, g, tuple(sorted(set(grid) | {gc.sigma})), gc.specialist_when, doubt, doubt_grid,
                            margin, margin_grid)
        if gc.choose_sigma:
            row = choose_gate([r for r in sweep if r["sigma"] in grid], gc.forget_budget)
            chosen, doubt_min, margin_min = row["sigma"], row["doubt_min"], row["margin_min"]
        else:
            chosen, doubt_min, margin_min = gc.sigma, gc.doubt_min, gc.margin_min
        gate = {"format": "r2se.gate/1", "sigma": chosen, "doubt_min": doubt_min, "margin_min": margin_min,
                "chosen_on": "val" if gc.choose_sigma else "config",
                "tail": gc.tail, "fit_on": gc.fit_on, "forget_budget": gc.forget_budget, "n_hard": int(len(u)),
                "val_ID1": float(g.mean()),
                "val_ID4": float(sp.mean()), "val_oracle": float(np.maximum(g, sp).mean()), "val_sweep": sweep,
                "hard_val_index": hard_val.tolist() if gc.fit_on == "val" else None}
        _write_json(out / "gate.json", gate)
        use_val = decide(p, chosen, gc.specialist_when, doubt, doubt_min, margin, margin_min)
        spec = self.choose_specialist(ov, g, use_val, sp, tails[gc.tail], (chosen, doubt_min, margin_min))
        if spec is not None:
            _write_json(out / "specialist.json", spec)
        log.info("gate: tail %s on %d %s hard cases, sigma = %.2f, doubt_min = %.2f, margin_min = %.4g (%s); val PDMS "
                 "ID1 %.4f, ID4 %.4f, gated %.4f", gc.tail, len(u), gc.fit_on, chosen, doubt_min, margin_min,
                 gate["chosen_on"], g.mean(), sp.mean(),
                 next(r["PDMS"] for r in sweep if (r["sigma"], r["doubt_min"], r["margin_min"]) ==
                      (chosen, doubt_min, margin_min)))
        plot_gpd(u, out / "tail_gpd.json", chosen, out / "gpd_fit.png")
        return {"n_hard": int(len(u)), "u_hard_mean": float(u.mean()), "gpd": fits["gpd"], "sigma": chosen,
                **({"picked": spec["picked"], "picked_on": spec["picked_on"]} if spec else {})}

    def gate_sigma(self) -> float:
        return self.gate_params()[0]

    def gate_params(self) -> tuple[float, float, float]:
        """(sigma, doubt_min, margin_min) as the calibrate stage chose them on val (``calibrate/gate.json``), or
        the config's."""
        try:
            g = json.loads((self.out / "calibrate" / "gate.json").read_text())
            return float(g["sigma"]), float(g.get("doubt_min", 0.0)), float(g.get("margin_min", 0.0))
        except (OSError, KeyError, ValueError):
            return self.cfg.gate.sigma, self.cfg.gate.doubt_min, self.cfg.gate.margin_min

    def stage_evaluate(self) -> dict:
        from r2se.eval.benchmark import evaluate_baselines, summarize, write_results
        from r2se.expansion.gate import decide
        from r2se.expansion.gpd import TailModel
        from r2se.planner.imitation import load_planner, plan_all

        fs = self.features("test")
        voc = self.vocab().poses
        tokens = [str(t) for t in fs.tokens]
        learned, per_scene = {}, {}
        ego, _ = load_planner(self.out / "pretrain" / "ego_mlp" / "model.safetensors")
        learned["ego_mlp"] = dict(zip(tokens, plan_all(ego, fs)))
        gv = self.cfg.gate.ensemble  # the ensemble behind the gate
        variants = list(VARIANTS) if self.cfg.ablations else [gv]
        for v in variants:
            o = self.members_outputs(self.ensemble(v), fs)  # row 0: the refined planner itself (ID1)
            per_scene[v] = o
            learned[v] = dict(zip(tokens, o["specialist_plan"] if self.own_plans else voc[o["specialist_choice"]]))
        og = per_scene[gv]  # the gated ensemble's outputs (row 0 of its members: the generalist, ID1)
        g_plans = og["generalist_plan"] if self.own_plans else voc[og["generalist_choice"]]
        learned["ID1"] = dict(zip(tokens, g_plans))
        tail = TailModel.load(self.out / "calibrate" / f"tail_{self.cfg.gate.tail}.json")
        p = tail.cdf(og["uncertainty"])
        sigma, doubt_min, margin_min = self.gate_params()
        use = decide(p, sigma, self.cfg.gate.specialist_when, og.get("doubt"), doubt_min, og.get("margin"), margin_min)
        learned["ID0"] = {t: (learned[gv][t] if use[i] else learned["ID1"][t]) for i, t in enumerate(tokens)}
        spec, ft = self.specialist(), self.finetuned()
        if spec is not None and ft is not None:  # the second specialist (FT, FT_M) and the held-out pick
            from r2se.expansion.gate import specialist_plans

            fp = specialist_plans(ft, fs, og["generalist_choice"])
            use_ft = np.zeros(len(tokens), dtype=bool) if spec["closed"] else fp["margin"] > float(spec["margin_min"])
            learned["FT"] = dict(zip(tokens, voc[fp["choice"]]))
            learned["FT_M"] = {t: (learned["FT"][t] if use_ft[i] else learned["ID1"][t]) for i, t in enumerate(tokens)}
            learned["pick"] = learned[spec["picked"]]
            buf = io.StringIO()
            w = csv.writer(buf)
            w.writerow(["token", "ft_choice", "ft_margin", "use_ft"])
            for i, t in enumerate(tokens):
                w.writerow([t, int(fp["choice"][i]), f"{fp['margin'][i]:.6f}", int(use_ft[i])])
            atomic_write_bytes(self.out / "evaluate" / "ft_gate.csv", buf.getvalue().encode())
        rows = evaluate_baselines(self.cfg.data_dir, ["constant_velocity", "expert", "pdm_closed"], "test",
                                  self.workers, learned=learned)
        summary = summarize(rows)
        out = self.out / "evaluate"
        write_results(rows, summary, out)
        buf = io.StringIO()
        w = csv.writer(buf)
        doubt = og.get("doubt", np.full(len(tokens), np.nan))
        w.writerow(["token", "uncertainty", "p_tail", "doubt", "use_specialist", "generalist_choice", "specialist_choice",
                    "specialist_rank", "generalist_margin", "margin"])
        rank = og.get("specialist_rank", np.zeros(len(tokens), dtype=np.int64))  # 0: not known (a planner's own plans)
        margin = og.get("generalist_margin", np.full(len(tokens), np.nan))
        pref = og.get("margin", np.full(len(tokens), np.nan))  # the specialist's preference margin M
        for i, t in enumerate(tokens):
            w.writerow([t, f"{og['uncertainty'][i]:.8g}", f"{p[i]:.6f}", f"{doubt[i]:.6f}", int(use[i]),
                        int(og["generalist_choice"][i]), int(og["specialist_choice"][i]), int(rank[i]), f"{margin[i]:.6f}",
                        f"{pref[i]:.6f}"])
        atomic_write_bytes(out / "gate.csv", buf.getvalue().encode())
        # the two plans of every test scene (ID1 and the gated ensemble's, under its name) [N, 8, 3], for the
        # report's pictures
        pb = io.BytesIO()
        np.savez(pb, tokens=np.array(tokens), ID1=np.stack([learned["ID1"][t] for t in tokens]),
                 **{gv: np.stack([learned[gv][t] for t in tokens])})
        atomic_write_bytes(out / "plans.npz", pb.getvalue())
        return {"specialist_share": float(use.mean()), **({"picked": spec["picked"]} if spec else {})}

    def stage_report(self) -> dict:
        from r2se.report import write_report

        summary = write_report(self)
        return {"PDMS_ID0": summary["ID0"]["test"]["PDMS"], "PDMS_ID1": summary["ID1"]["test"]["PDMS"]}


CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"  # the repository's configs/ (preset defaults)


def preset_config_path(preset: str) -> Path | None:
    """``configs/<preset>.yaml``: the defaults of a preset (None when the file is not there)."""
    p = CONFIG_DIR / f"{preset}.yaml"
    return p if p.is_file() else None


def load_run_config(path: str | None, overrides: list[str], preset: str | None, seed: int | None) -> RunConfig:
    """Defaults <- ``configs/<preset>.yaml`` <- the ``--config`` file <- ``--set`` overrides <- --preset/--seed.

    The preset is --preset, else ``preset`` of --set or of the config file, else ``default``; its
    config file holds the settings that fit its size (e.g. smoke's eps and model widths)."""
    import yaml

    over = list(overrides)
    if preset is not None:
        over.append(f"preset={preset}")
    if seed is not None:
        over.append(f"seed={seed}")
    probe = load_config(RunConfig, path, over)  # validates the file and the overrides on their own
    base = None
    pp = preset_config_path(probe.preset)
    if pp is not None and (path is None or Path(path).resolve() != pp.resolve()):
        try:
            base = yaml.safe_load(pp.read_text(encoding="utf-8")) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{pp}: cannot read the preset's config ({exc})") from None
        if not isinstance(base, dict):
            raise ConfigError(f"{pp}: expected a mapping of field: value at the top level")
        log.debug("preset %s: defaults from %s", probe.preset, pp)
    elif pp is None and probe.preset != "default":
        log.warning("preset %s: no %s; using the built-in defaults", probe.preset, CONFIG_DIR / f"{probe.preset}.yaml")
    return load_config(RunConfig, path, over, base=base)
