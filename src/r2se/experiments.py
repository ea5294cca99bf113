"""``r2se experiments``: the paper's comparison and ablations on finished ``r2se run`` folders.

For each seed's run (made first by ``r2se run`` if missing), into ``<run>/experiments/``:

* **refinement baselines** on the run's RL set and epochs (:mod:`r2se.refine.baselines`): full
  fine-tuning with imitation, full fine-tuning with the RL objective, EWC, and a LoRD-like dynamic
  network; next to the run's R2SE specialist (ID4) and gated R2SE (ID0);
* **ablations** of R2SE: eps (hard-case share, re-mined), adapter rank, K (ensemble size); the
  gate's sigma sweep comes from the run's own report (test PDMS per sigma; the run chose sigma on val).

Every row is scored on the test split from the test score cache (every vocabulary candidate scored
once by the PDM scorer, so a planner's choice is looked up, not re-simulated), with the report's
columns: PDMS on test and its hard subset, forget rate, HIR / HFR, remaining hard (against the
run's generalist, ID1), trainable parameters and training wall time. Gated rows fit the GPD on the
validation hard cases and choose sigma on val, as the run's calibrate stage does. Each row is saved
as it finishes (``<name>/result.json``) and skipped on a rerun, so a killed run resumes.
Each row's per-scene test plan is kept too (``<name>/test_choices.npz``; ``per_scene.npz`` holds every row's
per-scene test PDMS and each scene's log), so every paper claim gets a paired 95 % interval that resamples
whole test logs and the seeds. ``experiments.md`` (per run, and over seeds as mean +- std in
``runs/experiments/``) holds the tables, a plot of PDMS against trainable parameters and forgetting, and a
line per paper claim.
"""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from r2se.data.io import atomic_savefig, atomic_write_bytes
from r2se.refine.baselines import finetune_origin  # where a kept fine-tuning started from (also importable here)

log = logging.getLogger("r2se.experiments")
EPS = (0.5, 1.0, 5.0, 10.0)
RANKS = (4, 16, 64)  # 64 = the full rank of the adapted head layers (d_model 64)
KS = (1, 3, 6, 10)
FT_LR_GRID = (5e-5, 2e-4, 1e-3)  # full fine-tuning's lr, chosen on val (2e-4: a tenth of pretraining's)
EWC_LAMBDA_GRID = (0.1, 1.0, 10.0)  # EWC's lambda, chosen on val at ft_rl's chosen lr
# cached results made before a setting was chosen on val lack this key and are redone
STALE_WITHOUT = {f"baseline_{m}": "val_grid" for m in ("ft_imitation", "ft_rl", "ewc")}
STALE_WITHOUT["baseline_ft_rl"] = "chain_row"  # since 2026-12-23: + R2SE, else FT (D, M) (grid points retrained for M)
AGREE_GRID = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8)  # D_gen thresholds of the agreement gate
# a paper claim holds only when every seed supports it by more than these (claims, seed_verdict)
PDMS_LEVEL = 0.1  # [PDMS x100] a per-seed difference smaller than this is "level"
FORGET_LEVEL = 0.5  # [points of %] the same for forget rates


FT_NAMES = {"ft_imitation": "full FT, imitation", "ft_rl": "full FT, RL objective", "ewc": "EWC"}


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _metrics(pdms: np.ndarray, base: np.ndarray, hard: np.ndarray) -> dict:
    from r2se.report import shift_stats

    return {"PDMS": float(pdms.mean()), "hard_PDMS": float(pdms[hard].mean()) if hard.any() else float("nan"),
            **shift_stats(pdms, base)}


def check_vocabulary_planner(planner: str, where: str) -> None:
    """ConfigError for a planner with its own plans (diffusion): the experiments read the vocabulary score cache."""
    from r2se.config import ConfigError

    if planner == "diffusion":
        raise ConfigError(f"{where}: planner = 'diffusion'; the experiments (baselines, test-time adaptation, "
                          "incremental expansion, sweeps) read the vocabulary score cache and are built for "
                          "vocabulary planners only; r2se run refines the diffusion planner (docs/diffusion.md)")


class Experiments:
    def __init__(self, run_dir: str | Path, progress: bool = True):
        from r2se.config import from_dict
        from r2se.run import Run, RunConfig

        self.run_dir = Path(run_dir)
        if not (self.run_dir / "report" / "done.json").exists():
            raise FileNotFoundError(f"{self.run_dir}: not a finished r2se run (no report/done.json)")
        cfg = from_dict(RunConfig, json.loads((self.run_dir / "report" / "config.json").read_text()))
        self.r = Run(cfg, self.run_dir, progress=False)
        check_vocabulary_planner(cfg.planner, str(self.run_dir))
        self.progress = progress
        self.out = self.run_dir / "experiments"
        self.test, self.val = self.r.features("test"), self.r.features("val")
        self.st, self.sv = self.r.split_scores("test"), self.r.split_scores("val")
        self.hard = np.asarray(self.test.hard, dtype=bool)
        self.man = self.r.manifest()
        self.gate = json.loads((self.run_dir / "calibrate" / "gate.json").read_text())
        self._id4: dict[str, dict] = {}
        self.base_choice = self.id4_outputs("test")["generalist_choice"]
        self.base = self._pdms(self.base_choice)
        self.choices: dict[str, np.ndarray] = {}  # row name -> its per-scene test choice [N] (test_choices.npz)

    def id4_outputs(self, split: str) -> dict[str, np.ndarray]:
        """The run's ID4 ensemble on ``split`` ("val" | "test"): :meth:`r2se.run.Run.members_outputs`, once."""
        if split not in self._id4:
            self._id4[split] = self.r.members_outputs(self.r.ensemble("ID4"), self.val if split == "val" else self.test)
        return self._id4[split]

    def train_difficulty(self) -> dict:
        """The generalist's F_X on train (one forward over the split), computed once for all rows."""
        if not hasattr(self, "_difficulty"):
            self._difficulty = self.r.difficulty("train")
        return self._difficulty

    # ------------------------------------------------------------------ scoring helpers
    def _pdms(self, choice: np.ndarray, split: str = "test") -> np.ndarray:
        s = self.st if split == "test" else self.sv
        return s[np.arange(len(choice)), choice, 6].astype(np.float64)

    def _row(self, name: str, choice: np.ndarray, params: int, seconds: float, extra: dict | None = None) -> dict:
        self.choices[name] = np.asarray(choice, dtype=np.int64)
        return {"name": name, **_metrics(self._pdms(choice), self.base, self.hard), "trainable_params": int(params),
                "train_s": round(float(seconds), 1), **(extra or {})}

    def _ensemble_rows(self, name: str, ens, params: int, seconds: float) -> list[dict]:
        """ID4 (always on) and ID0 (gated: GPD on the val hard cases, sigma, doubt_min and margin_min chosen on val) of
        an ensemble."""
        ov, ot = self.r.members_outputs(ens, self.val), self.r.members_outputs(ens, self.test)
        (sigma, doubt_min, margin_min), _, use = self._gate_uses(ov, ot)
        gated = np.where(use, ot["specialist_choice"], ot["generalist_choice"])
        return [self._row(f"{name} ID4", ot["specialist_choice"], params, seconds),
                self._row(f"{name} ID0", gated, params, seconds, {"sigma": sigma, "doubt_min": doubt_min,
                                                                  "margin_min": margin_min,
                                                                  "specialist_share": float(use.mean())})]

    def _gate_uses(self, ov: dict, ot: dict) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
        """An ensemble's gate as the calibrate stage chooses it (GPD on the val hard cases; sigma, doubt_min and
        margin_min on val), from its val and test outputs (``Run.members_outputs``): (the parameters, use on val
        [N_val], use on test [N])."""
        from r2se.expansion.gate import choose_on_val, decide
        from r2se.expansion.gpd import fit_tail

        gc = self.r.cfg.gate
        hv = np.asarray(self.gate.get("hard_val_index") or [], dtype=np.int64)
        if len(hv) < 3:
            hv = np.argsort(-ov["uncertainty"], kind="stable")[:3]
        tail = fit_tail(ov["uncertainty"][hv], gc.tail, gc.u0)
        g, sp = self._pdms(ov["generalist_choice"], "val"), self._pdms(ov["specialist_choice"], "val")
        params = choose_on_val(tail.cdf(ov["uncertainty"]), sp, g, gc, ov.get("doubt"), ov.get("margin"))
        uses = [decide(tail.cdf(o["uncertainty"]), params[0], gc.specialist_when, o.get("doubt"), params[1],
                       o.get("margin"), params[2]) for o in (ov, ot)]
        return params, uses[0], uses[1]

    def _chain_row(self, name: str, recs: list[dict], params: int, seconds: float) -> dict:
        """R2SE's gated plan (the run's ID4 ensemble and its gate, as ID0); where that gate keeps the generalist,
        a fine-tuned model's plan where its doubt of the generalist's plan D_ft > doubt_min and its margin over it
        M_ft > margin_min. (lr, doubt_min, margin_min) over the grid points ``recs`` x (0, *gate.doubt_grid) x (0,
        *gate.margin_grid), chosen on val by :func:`r2se.expansion.gate.choose_fallback` under
        ``gate.forget_budget`` (R2SE alone competes and wins ties). Chosen on val of seeds 0-4
        (benchmarks/ft_margin_gate.py) and pre-registered (docs/preregistered.md)."""
        from r2se.expansion.gate import choose_fallback

        gc = self.r.cfg.gate
        ov, ot = self.id4_outputs("val"), self.id4_outputs("test")  # computed once per run
        _, use_v, use_t = self._gate_uses(ov, ot)
        gv = self._pdms(ov["generalist_choice"], "val")
        first_v = np.where(use_v, self._pdms(ov["specialist_choice"], "val"), gv)
        by_lr, cands = {r["lr"]: r for r in recs}, {}
        for r in recs:
            doubt = r.get("val_doubt", np.ones(len(gv)))  # a planner without sub-score heads: no D condition
            for d in (0.0, *gc.doubt_grid) if "val_doubt" in r else (0.0,):
                for m in (0.0, *gc.margin_grid):
                    cands[(r["lr"], d, m)] = ((doubt > d) & (r["val_margin"] > m), self._pdms(r["val_choice"], "val"))
        key = choose_fallback(first_v, use_v, gv, cands, gc.forget_budget)
        choice = np.where(use_t, ot["specialist_choice"], ot["generalist_choice"])
        use_f = np.zeros(len(choice), dtype=bool)
        if key is not None:
            lr, d, m = key
            r = by_lr[lr]
            use_f = ~use_t & (r.get("test_doubt", np.ones(len(choice))) > d) & (r["test_margin"] > m)
            choice = np.where(use_f, r["test_choice"], choice)
        label = "R2SE alone" if key is None else f"R2SE, else FT lr {key[0]:g} where D > {key[1]:g} and M > {key[2]:g}"
        return self._row(name, choice, params, seconds,
                         {"gate": label, **({"lr": None} if key is None else {"lr": key[0], "doubt_min": key[1],
                                                                                "margin_min": key[2]}),
                          "specialist_share": float(use_t.mean()), "ft_share": float(use_f.mean())})

    def _cached(self, name: str, fn) -> list[dict]:
        """``fn``'s rows, kept in ``<name>/result.json`` (written last: the row is done) beside their per-scene
        test choices ``<name>/test_choices.npz``; a rerun loads both instead of redoing the row."""
        f, fc = self.out / name / "result.json", self.out / name / "test_choices.npz"
        if f.exists():
            rows = json.loads(f.read_text())
            if name in STALE_WITHOUT and STALE_WITHOUT[name] not in rows[0]:  # rows[0]: the baseline itself
                log.info("experiments: %s was made by an older r2se (no %r: settings chosen on val, or its gated "
                         "rows): redoing it from the cached grid points", name, STALE_WITHOUT[name])
            elif not fc.exists():
                log.info("experiments: %s was made before rows kept their per-scene plans: redoing it", name)
            else:
                with np.load(fc) as z:
                    if all(r["name"] in z.files for r in rows):
                        self.choices.update({r["name"]: z[r["name"]] for r in rows})
                        log.info("experiments: %s done (skipped)", name)
                        return rows
                log.info("experiments: %s lacks a row's per-scene plans: redoing it", name)
        log.info("experiments: %s running", name)
        rows = fn(self.out / name)
        _save_npz(fc, {r["name"]: self.choices[r["name"]] for r in rows})
        atomic_write_bytes(f, json.dumps(rows, indent=2).encode())
        return rows

    # ------------------------------------------------------------------ the rows
    def r2se_rows(self, _out: Path) -> list[dict]:
        from r2se.adapters.lora import adapter_parameters

        ens = self.r.ensemble("ID4")
        n_var = 3 if self.r.cfg.ablations else 1
        sec = float(json.loads((self.run_dir / "refine" / "done.json").read_text())["seconds"]) / n_var
        params = sum(p.numel() for p in adapter_parameters(ens.generalist))
        rows = self._ensemble_rows("R2SE", ens, params, sec)
        rows.insert(0, {**self._row("generalist (ID1)", self.base_choice, 0, 0.0)})
        return rows

    def _choices(self, planner, fs) -> np.ndarray:
        return self._plans(planner, fs)["choice"]

    def _plans(self, planner, fs, other: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """:func:`r2se.expansion.gate.specialist_plans`: "choice" [N], and given ``other``, "margin" and "doubt"."""
        from r2se.expansion.gate import specialist_plans

        return specialist_plans(planner, fs, other)

    def _train_finetuned(self, out: Path, method: str, lr: float, ewc_lambda: float):
        """(planner, history) of one fine-tuning on the run's RL set; its weights are kept next to its grid
        point (``lr<lr>_lambda<l>.safetensors``: :func:`r2se.refine.baselines.finetune_and_keep`)."""
        from r2se.refine import baselines as B

        return B.finetune_and_keep(out / f"lr{lr:g}_lambda{ewc_lambda:g}.safetensors", method, self.r.cfg.refine,
                                   self.r.generalist_path, self.r.features("train"), np.asarray(self.man["rl_index"]),
                                   self.r.train_scores(), np.asarray(self.man["hard_index"]), lr, ewc_lambda,
                                   self.progress)

    def finetuned_planner(self, method: str, lr: float, ewc_lambda: float = 0.0):
        """The planner of one fine-tuning grid point (``method`` in ``FT_NAMES``), read from its kept weights, or
        trained (same seed, same model) and kept when none are kept or they started from another generalist or
        RL set."""
        from r2se.planner.imitation import load_planner

        out = self.out / f"baseline_{method}"
        path = out / f"lr{lr:g}_lambda{ewc_lambda:g}.safetensors"
        planner = None
        if path.exists():
            planner, meta = load_planner(path)
            if meta.get("finetuned", {}).get("from") != self._finetune_origin():
                log.info("experiments: %s was fine-tuned from another generalist or RL set: training it again", path)
                planner = None
        else:
            log.info("experiments: %s not kept yet: training it (seed %d)", path, self.r.cfg.seed)
        if planner is None:
            planner = self._train_finetuned(out, method, lr, ewc_lambda)[0]
        planner.eval()
        return planner

    def _finetune_origin(self) -> dict:
        return finetune_origin(self.r.generalist_path, self.man["rl_index"])

    def write_ft_margin_gate(self, lr: float, margin_min: float, extra: dict | None = None,
                             closed: bool = False) -> Path:
        """Keep the choice of the fine-tuned specialist behind its margin (``ft_rl`` at ``lr``, playing where
        M_ft > ``margin_min`` nats, both chosen on val; ``closed``: val chose the closed gate, so it never plays)
        as ``experiments/ft_margin_gate.json``, so that closed loop drives it
        (:func:`r2se.closedloop.planners.run_planners`, planner ``ft_margin``)."""
        weights = self.out / "baseline_ft_rl" / f"lr{lr:g}_lambda0.safetensors"
        if not weights.exists():
            raise FileNotFoundError(f"{weights}: no kept fine-tuned weights; Experiments.finetuned_planner('ft_rl', "
                                    f"{lr:g}) trains them")
        rec = {"format": "r2se.ft_margin_gate/1", "method": "ft_rl", "lr": float(lr), "margin_min": float(margin_min),
               "closed": bool(closed), "weights": weights.name, "chosen_on": "val", **(extra or {})}
        path = self.out / "ft_margin_gate.json"
        atomic_write_bytes(path, json.dumps(rec, indent=2, default=float).encode())
        return path

    def _finetune_candidate(self, out: Path, method: str, lr: float, ewc_lambda: float) -> dict:
        """One grid point of a fine-tuning baseline: its val PDMS and its test row, kept in ``out`` as it
        finishes (a rerun skips it)."""
        from r2se.refine import baselines as B

        f = out / f"lr{lr:g}_lambda{ewc_lambda:g}.json"
        fc = f.with_suffix(".npz")  # its val and test choices (and margins, doubts), for the gated rows
        if f.exists() and fc.exists():
            rec = json.loads(f.read_text())
            with np.load(fc) as z:
                if "val_margin" in z.files:
                    return {**rec, **{k: z[k] for k in z.files if k not in ("val", "test")},
                            "val_choice": z["val"], "test_choice": z["test"]}
            log.info("experiments: %s was made before the margin gate (no val_margin): retraining it", fc)
        t0 = time.perf_counter()
        planner, hist = self._train_finetuned(out, method, lr, ewc_lambda)
        sec = time.perf_counter() - t0
        pv = self._plans(planner, self.val, self.id4_outputs("val")["generalist_choice"])
        pt = self._plans(planner, self.test, self.base_choice)
        cv, ct = pv.pop("choice"), pt.pop("choice")
        sig = {f"{sp}_{k}": v for sp, p in (("val", pv), ("test", pt)) for k, v in p.items()}  # val_margin ...
        rec = {"lr": lr, "ewc_lambda": ewc_lambda, "val_PDMS": float(self._pdms(cv, "val").mean()),
               "row": self._row(FT_NAMES[method], ct, B.trainable_parameters(planner),
                                sec, {"lr": lr, "last_epoch": hist[-1]} | ({"ewc_lambda": ewc_lambda}
                                                                            if method == "ewc" else {}))}
        out.mkdir(parents=True, exist_ok=True)
        _save_npz(fc, {"val": cv, "test": ct, **sig})
        atomic_write_bytes(f, json.dumps(rec, indent=2).encode())
        return {**rec, **sig, "val_choice": cv, "test_choice": ct}

    def _fixed_gate_row(self, name: str, uses_val: dict[float, np.ndarray], uses_test, test_choice: np.ndarray,
                        val_choice: np.ndarray, params: int, seconds: float, label) -> dict:
        """A gate between the generalist and one fine-tuned model: of the candidate gates ``uses_val``
        ({t: boolean [N_val]}), the one :func:`r2se.expansion.gate.choose_threshold` picks on val under
        ``gate.forget_budget`` (the closed gate competes), applied to test (``uses_test(t)`` -> boolean [N])."""
        from r2se.expansion.gate import choose_threshold

        gv = self.id4_outputs("val")["generalist_choice"]
        t = choose_threshold(uses_val, self._pdms(val_choice, "val"), self._pdms(gv, "val"), self.r.cfg.gate.forget_budget)
        use = np.zeros(len(test_choice), dtype=bool) if t is None else uses_test(t)
        return self._row(name, np.where(use, test_choice, self.base_choice), params, seconds,
                         {"gate": label(t), "doubt_min": t, "specialist_share": float(use.mean())})

    def _doubt_gated_row(self, name: str, val_choice: np.ndarray, test_choice: np.ndarray, params: int,
                         seconds: float) -> dict:
        """A single fine-tuned model behind a gate on the generalist's own doubt D_gen (1 - its sub-score head's
        predicted PDMS of its own plan; no ensemble, so no U): the fine-tuned plan where D_gen > doubt_min,
        doubt_min from (0: always on, *``gate.doubt_grid``), or the gate closed, chosen on val."""
        dv, dt = self.id4_outputs("val")["generalist_doubt"], self.id4_outputs("test")["generalist_doubt"]
        uses = {0.0: np.ones(len(dv), dtype=bool), **{float(m): dv > m for m in self.r.cfg.gate.doubt_grid}}
        return self._fixed_gate_row(name, uses, lambda t: np.ones(len(dt), dtype=bool) if t == 0 else dt > t,
                                    test_choice, val_choice, params, seconds,
                                    lambda t: "closed" if t is None else ("always on" if t == 0 else f"D > {t:g}"))

    def _agreement_gated_row(self, name: str, val_choice: np.ndarray, test_choice: np.ndarray, params: int,
                             seconds: float) -> dict:
        """A fine-tuned model's plan where it agrees with the run's ID4 ensemble plan, differs from the
        generalist's and D_gen > t (:func:`r2se.expansion.gate.agreement`), t chosen on val from AGREE_GRID
        (or the gate closed). Chosen on val of seeds 5-9 and pre-registered before its test was read
        (docs/preregistered.md)."""
        from r2se.expansion.gate import agreement

        ov, ot = self.id4_outputs("val"), self.id4_outputs("test")
        uses = {t: agreement(val_choice, ov["specialist_choice"], ov["generalist_choice"], ov["generalist_doubt"], t)
                for t in AGREE_GRID}
        return self._fixed_gate_row(
            name, uses, lambda t: agreement(test_choice, ot["specialist_choice"], self.base_choice,
                                            ot["generalist_doubt"], t),
            test_choice, val_choice, params, seconds, lambda t: "closed" if t is None else f"agrees with ID4 and D > {t:g}")

    def baseline_rows(self, method: str, n_clusters: int = 4):
        """A baseline's test row. Full fine-tuning chooses its lr on val from FT_LR_GRID; EWC takes the lr
        chosen for ``ft_rl`` and chooses lambda on val from EWC_LAMBDA_GRID (the best val PDMS; the first
        grid value wins a tie). The row records the grid's val PDMS."""
        def fn(out: Path) -> list[dict]:
            from r2se.adapters.lora import adapter_parameters
            from r2se.refine import baselines as B

            if method != "dynamic":
                if method == "ewc":
                    lr = self.baseline_rows("ft_rl")[0]["lr"]
                    grid = [(lr, lam) for lam in EWC_LAMBDA_GRID]
                else:
                    grid = [(lr, 0.0) for lr in FT_LR_GRID]
                recs = [self._finetune_candidate(out, method, lr, lam) for lr, lam in grid]
                best = max(recs, key=lambda r: r["val_PDMS"])  # max keeps the first of equal values
                self.choices[best["row"]["name"]] = best["test_choice"]
                val_grid = {(f"lambda {r['ewc_lambda']:g}" if method == "ewc" else f"lr {r['lr']:g}"): r["val_PDMS"]
                            for r in recs}
                log.info("experiments: %s chose %s on val (val PDMS %s)", method,
                         f"lambda {best['ewc_lambda']:g}" if method == "ewc" else f"lr {best['lr']:g}",
                         ", ".join(f"{k} {v:.4f}" for k, v in val_grid.items()))
                row = {**best["row"], "val_grid": val_grid, "chosen_on": "val"}
                args = (best["val_choice"], best["test_choice"], row["trainable_params"], row["train_s"])
                gated = [self._doubt_gated_row(f"{row['name']} + gate (D)", *args)]
                if method == "ft_rl":
                    gated.append(self._agreement_gated_row(f"{row['name']}, agreeing with ID4, + gate (D)", *args))
                    ens_params = sum(p.numel() for p in adapter_parameters(self.r.ensemble("ID4").generalist))
                    gated.append(self._chain_row(f"R2SE, else {row['name']} (D, M)", recs,
                                                 row["trainable_params"] + ens_params,
                                                 sum(r["row"]["train_s"] for r in recs)))
                    row["chain_row"] = gated[-1]["name"]
                row["gated_rows"] = [r["name"] for r in gated]
                return [row] + [{"lr": row["lr"], **r, "chosen_on": "val"} for r in gated]
            fs, scores = self.r.features("train"), self.r.train_scores()
            rl, hard = np.asarray(self.man["rl_index"]), np.asarray(self.man["hard_index"])
            t0 = time.perf_counter()
            from r2se.planner.imitation import load_planner
            from r2se.refine.trainer import load_ensemble, refine

            gen, _ = load_planner(self.r.generalist_path)
            emb = B.embeddings(gen, fs)
            cent, scale = B.dynamic_clusters(emb, hard, n_clusters, self.r.cfg.seed)
            c = len(cent) - 1
            rl_cluster = B.nearest(emb[rl] / scale, cent[:c])
            cfg1 = replace(self.r.cfg.refine, adapters=replace(self.r.cfg.refine.adapters, k=1))
            params, chooser = 0, []
            for j in range(c):
                idx = rl[rl_cluster == j]
                refine(cfg1, self.r.generalist_path, fs, idx, scores, out / f"cluster_{j}", progress=False,
                       tensorboard=False, hard_index=hard)
                ens, _ = load_ensemble(self.r.generalist_path, out / f"cluster_{j}" / "adapters.safetensors")
                chooser.append(self.r.members_outputs(ens, self.test)["specialist_choice"])
                params += sum(p.numel() for p in adapter_parameters(ens.generalist))
            which = B.nearest(B.embeddings(gen, self.test) / scale, cent)  # c = normal: the generalist
            choice = np.where(which == c, self.base_choice,
                              np.stack(chooser)[np.minimum(which, c - 1), np.arange(len(which))])
            return [self._row(f"dynamic network ({c} cluster adapters + classifier)", choice, params,
                              time.perf_counter() - t0, {"clusters": c, "adapter_share": float(np.mean(which < c))})]
        return self._cached(f"baseline_{method}", fn)

    def ablation_rows(self, kind: str, value) -> list[dict]:
        from r2se.adapters.lora import adapter_parameters
        from r2se.mining.hard_cases import rl_set, select_hard
        from r2se.refine.trainer import load_ensemble, refine

        def fn(out: Path) -> list[dict]:
            fs, scores = self.r.features("train"), self.r.train_scores()
            cfg = self.r.cfg.refine
            rl, hard = np.asarray(self.man["rl_index"]), np.asarray(self.man["hard_index"])
            if kind == "eps":
                mc = self.r.cfg.mine
                d = self.train_difficulty()
                hard = select_hard(d["F"], float(value), d["ceiling"] >= mc.min_ceiling)
                rl = rl_set(hard, fs.episode, fs.frame, fs.family, mc.clip_halfwidth, mc.n_normal_clips,
                            mc.retrieval, mc.seed)["index"]
            elif kind == "rank":
                cfg = replace(cfg, adapters=replace(cfg.adapters, rank=int(value)))
            elif kind == "k":
                cfg = replace(cfg, adapters=replace(cfg.adapters, k=int(value)))
            t0 = time.perf_counter()
            refine(cfg, self.r.generalist_path, fs, rl, scores, out, progress=self.progress, tensorboard=False,
                   hard_index=hard)
            sec = time.perf_counter() - t0
            ens, _ = load_ensemble(self.r.generalist_path, out / "adapters.safetensors")
            rows = self._ensemble_rows(f"{kind} = {value:g}", ens, sum(p.numel() for p in adapter_parameters(
                ens.generalist)), sec)
            for r_ in rows:
                r_.update({"ablation": kind, "value": float(value), "hard_cases": int(len(hard)), "rl": int(len(rl))})
            return rows
        return self._cached(f"ablation_{kind}_{value:g}", fn)

    # ------------------------------------------------------------------ test-time adaptation
    def tta_rows(self, steps: int = 3, lr: float = 1e-3, batch: int = 64, samples: int = 5) -> list[dict]:
        """Two test-time variants of the run's ID4 specialist, each with its extra latency per scene:
        entropy TTT (Centaur-style: per test batch, ``steps`` Adam steps on the adapters minimising the
        entropy of the ensemble-mean policy, then plan; the adapters are restored after each batch) and
        rejection sampling (``samples`` draws from the specialist, the one the planner's own sub-score heads
        rate best: PDMS-hat = NC DAC (5 TTC + 2 C + 5 EP) / 12 from the heads' sigmoids; no privileged scorer)."""
        def fn(_out: Path) -> list[dict]:
            from r2se.adapters.ensemble import ensemble_mean
            from r2se.planner.imitation import observation

            ens = self.r.ensemble("ID4")
            fs, n = self.test, len(self.test)
            base_choice = np.empty(n, dtype=np.int64)
            ttt_choice, rs_choice = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
            t_plain = t_ttt = t_rs = 0.0
            gen = torch.Generator().manual_seed(self.r.cfg.seed)
            params = ens.adapter_parameters()
            for s in range(0, n, batch):
                idx = np.arange(s, min(s + batch, n))
                obs = observation(fs, idx)
                t0 = time.perf_counter()
                with torch.no_grad():
                    lp, heads, _ = ens.members(obs)
                    mean = ensemble_mean(lp[1:])
                base_choice[idx] = mean.argmax(1).numpy()
                t1 = time.perf_counter()
                # rejection sampling by the heads (member mean of the sub-score probabilities)
                draw = torch.multinomial(mean.exp(), samples, replacement=True, generator=gen)  # [B, S]
                pr = torch.sigmoid(heads["subscore_logits"][1:]).mean(0)  # [B, M, 5]: NC, DAC, TTC, C, EP
                hat = pr[..., 0] * pr[..., 1] * (5 * pr[..., 2] + 2 * pr[..., 3] + 5 * pr[..., 4]) / 12  # [B, M]
                best = torch.gather(hat, 1, draw).argmax(1)
                rs_choice[idx] = torch.gather(draw, 1, best[:, None])[:, 0].numpy()
                t2 = time.perf_counter()
                # entropy test-time training on this batch, then restore
                saved = [p.detach().clone() for p in params]
                opt = torch.optim.Adam(params, lr=lr)
                for _ in range(steps):
                    lp_t, _, _ = ens.members(obs)
                    m = ensemble_mean(lp_t[1:])
                    ent = -(m.exp() * m).sum(1).mean()
                    opt.zero_grad(set_to_none=True)
                    ent.backward()
                    opt.step()
                with torch.no_grad():
                    ttt_choice[idx] = ensemble_mean(ens.members(obs)[0][1:]).argmax(1).numpy()
                    for p, v in zip(params, saved):
                        p.copy_(v)
                t3 = time.perf_counter()
                t_plain, t_rs, t_ttt = t_plain + (t1 - t0), t_rs + (t2 - t1), t_ttt + (t3 - t2)
            ms = 1000.0 / n
            n_ad = sum(p.numel() for p in params)
            return [self._row("R2SE ID4 (no test-time adaptation)", base_choice, n_ad, 0.0,
                              {"ms_per_scene": round(t_plain * ms, 2), "extra_ms_per_scene": 0.0}),
                    self._row(f"R2SE ID4 + entropy TTT ({steps} steps per batch of {batch})", ttt_choice, n_ad, 0.0,
                              {"ms_per_scene": round((t_plain + t_ttt) * ms, 2),
                               "extra_ms_per_scene": round(t_ttt * ms, 2)}),
                    self._row(f"R2SE ID4 + rejection sampling ({samples} samples, own sub-score heads)", rs_choice,
                              n_ad, 0.0, {"ms_per_scene": round((t_plain + t_rs) * ms, 2),
                                          "extra_ms_per_scene": round(t_rs * ms, 2)})]
        return self._cached("tta", fn)

    # ------------------------------------------------------------------ incremental expansion
    def incremental_rows(self, parts: int = 5) -> list[dict]:
        """The training split cut into ``parts`` by episode; after each part its hard cases are mined (same
        rule, within the part), K new adapter members are refined on its RL set and appended to the ensemble;
        the ensemble of all members so far is scored (ID4) and gated (ID0, GPD on val) after every step."""
        def fn(out: Path) -> list[dict]:
            from r2se.adapters.ensemble import ensemble_mean
            from r2se.expansion.gate import choose_on_val, decide
            from r2se.expansion.gpd import fit_tail
            from r2se.expansion.uncertainty import ensemble_uncertainty
            from r2se.mining.hard_cases import rl_set, select_hard
            from r2se.planner.imitation import observation
            from r2se.refine.trainer import load_ensemble, refine

            fs, scores = self.r.features("train"), self.r.train_scores()
            mc = self.r.cfg.mine
            d = self.train_difficulty()
            episodes = np.unique(fs.episode)
            chunks = np.array_split(episodes, parts)

            def member_lp(ens, f) -> tuple[np.ndarray, np.ndarray]:
                gen, mem = [], []
                with torch.no_grad():
                    for s in range(0, len(f), 256):
                        lp = ens.members(observation(f, np.arange(s, min(s + 256, len(f)))))[0]
                        gen.append(lp[0])
                        mem.append(lp[1:])
                return torch.cat(gen, 0), torch.cat(mem, 1)  # [N, M], [K, N, M]

            members_v, members_t, rows = [], [], []
            gc = self.r.cfg.gate
            hv = np.asarray(self.gate.get("hard_val_index") or [], dtype=np.int64)
            seen = np.zeros(len(fs), dtype=bool)
            t_total = 0.0
            for j, ch in enumerate(chunks):
                part = np.isin(fs.episode, ch)
                seen |= part
                elig = (d["ceiling"] >= mc.min_ceiling) & part
                f_part = np.where(part, d["F"], -np.inf)
                n_hard = max(1, int(round(part.sum() * mc.eps_percent / 100)))
                hard = select_hard(f_part, 100.0 * n_hard / len(fs), elig)
                rl = rl_set(hard, fs.episode, fs.frame, fs.family, mc.clip_halfwidth, mc.n_normal_clips,
                            mc.retrieval, mc.seed)["index"]
                cfg = replace(self.r.cfg.refine, seed=self.r.cfg.refine.seed + 101 * (j + 1),
                              adapters=replace(self.r.cfg.refine.adapters, seed=self.r.cfg.refine.adapters.seed + j))
                t0 = time.perf_counter()
                refine(cfg, self.r.generalist_path, fs, rl, scores, out / f"part_{j}", progress=False,
                       tensorboard=False, hard_index=hard)
                t_total += time.perf_counter() - t0
                ens, _ = load_ensemble(self.r.generalist_path, out / f"part_{j}" / "adapters.safetensors")
                gv, mv = member_lp(ens, self.val)
                gt, mt = member_lp(ens, self.test)
                members_v.append(mv)
                members_t.append(mt)
                mv_all, mt_all = torch.cat(members_v), torch.cat(members_t)  # [K (j + 1), N, M]
                spec_v, spec_t = ensemble_mean(mv_all).argmax(1).numpy(), ensemble_mean(mt_all).argmax(1).numpy()
                uv = ensemble_uncertainty(mv_all.exp()).double().numpy()
                ut = ensemble_uncertainty(mt_all.exp()).double().numpy()
                h = hv if len(hv) >= 3 else np.argsort(-uv, kind="stable")[:3]
                tail = fit_tail(uv[h], gc.tail, gc.u0)
                # the paper's gate, U alone: the accumulated members' sub-score heads are not kept (no doubt D)
                sigma, _, _ = choose_on_val(tail.cdf(uv), self._pdms(spec_v, "val"),
                                         self._pdms(gv.argmax(1).numpy(), "val"), gc)
                use = decide(tail.cdf(ut), sigma, gc.specialist_when)
                gated = np.where(use, spec_t, gt.argmax(1).numpy())
                extra = {"step": j + 1, "train_scenes_seen": int(seen.sum()), "hard_cases": int(len(hard)),
                         "members": int(mt_all.shape[0])}
                rows.append(self._row(f"incremental step {j + 1} ID4", spec_t, 0, t_total, extra))
                rows.append(self._row(f"incremental step {j + 1} ID0", gated, 0, t_total,
                                      {**extra, "sigma": sigma, "specialist_share": float(use.mean())}))
            return rows
        return self._cached("incremental", fn)

    def run_all(self, baselines: bool = True, ablations: bool = True) -> dict:
        from tqdm import tqdm

        d = self.r.cfg
        jobs = [("r2se", lambda: self._cached("r2se", self.r2se_rows))]
        if baselines:
            jobs += [(m, (lambda m=m: self.baseline_rows(m))) for m in ("ft_imitation", "ft_rl", "ewc", "dynamic")]
        if baselines:
            jobs += [("tta", self.tta_rows), ("incremental", self.incremental_rows)]
        if ablations:
            default = {"eps": d.mine.eps_percent, "rank": d.refine.adapters.rank, "k": d.refine.adapters.k}
            for kind, values in (("eps", EPS), ("rank", RANKS), ("k", KS)):
                jobs += [(f"{kind}={v:g}", (lambda kind=kind, v=v: self.ablation_rows(kind, v)))
                         for v in values if float(v) != float(default[kind])]
        res: dict = {}
        for name, job in tqdm(jobs, desc=f"experiments {self.run_dir.name}", unit="row", disable=not self.progress):
            res[name] = job()
        summary = json.loads((self.run_dir / "report" / "summary.json").read_text())
        res["sigma_sweep_test"] = summary.get("sigma_sweep", {})
        res["defaults"] = {"eps": d.mine.eps_percent, "rank": d.refine.adapters.rank, "k": d.refine.adapters.k,
                           "sigma_chosen_on_val": self.gate.get("sigma")}
        res["seed"] = d.seed
        atomic_write_bytes(self.out / "experiments.json", json.dumps(res, indent=2).encode())
        write_markdown([res], self.out, [self.write_per_scene(res)])
        return res

    def write_per_scene(self, res: dict) -> dict:
        """``per_scene.npz``: names [R], pdms [R, N] (each row's per-scene test PDMS), tokens [N], logs [N];
        returns them as :func:`load_per_scene` reads them."""
        from r2se.report import read_rows

        names = list(_rows_by_name(res))
        by_token = read_rows(self.run_dir / "evaluate" / "per_scene.csv").get("ID1", {})
        tokens = [str(t) for t in self.test.tokens]
        logs = [by_token.get(t, {}).get("log") or "" for t in tokens]
        pdms = {n: self._pdms(self.choices[n]) for n in names}
        _save_npz(self.out / "per_scene.npz", {"names": np.array(names), "tokens": np.array(tokens),
                                               "logs": np.array(logs), "pdms": np.stack(list(pdms.values()))})
        return {"pdms": pdms, "tokens": tokens, "logs": logs}


def load_per_scene(exp_dir: Path) -> dict | None:
    """{"pdms": {row name: [N]}, "tokens": [N], "logs": [N]} from ``<exp_dir>/per_scene.npz``, or None."""
    f = Path(exp_dir) / "per_scene.npz"
    if not f.exists():
        return None
    with np.load(f) as z:
        return {"pdms": dict(zip(z["names"].tolist(), z["pdms"])), "tokens": z["tokens"].tolist(),
                "logs": z["logs"].tolist()}


# ------------------------------------------------------------------ tables, plot, claims
_COLS = ("PDMS", "hard_PDMS", "forget_rate", "HIR", "HFR", "remaining_hard")


def _rows_by_name(res: dict) -> dict[str, dict]:
    out = {}
    for k, v in res.items():
        if isinstance(v, list):
            for r in v:
                out[r["name"]] = r
    return out


def _fmt(vals: list[float], pct: bool = True) -> str:
    v = np.array(vals, dtype=np.float64) * (100 if pct else 1)
    if len(v) == 1:
        return f"{v[0]:.1f}"
    return f"{v.mean():.1f} +- {v.std(ddof=1):.1f}"


def write_markdown(results: list[dict], out: Path, per_scene: list[dict | None] | None = None) -> None:
    """``experiments.md`` and ``experiments.png`` of one or more seeds (mean +- std over seeds); ``per_scene``
    (each seed's :func:`load_per_scene`) adds the claims' intervals over logs and seeds."""
    out.mkdir(parents=True, exist_ok=True)
    per = [_rows_by_name(r) for r in results]
    names = [n for n in per[0] if all(n in p for p in per)]
    seeds = [r["seed"] for r in results]
    lines = [f"# R2SE experiments (seeds {', '.join(map(str, seeds))}; test split, x100; mean +- std over seeds)", "",
             "Rows against the run's generalist (ID1). Forget rate: share of test scenes whose PDMS drops; HIR / HFR:"
             " share that gains / loses >= 0.5; remaining hard: share of the generalist's failures (PDMS < 0.5) "
             "still failing. Gated rows (ID0) fit the GPD on the val hard cases and choose sigma on val.", "",
             "## Refinement methods", "",
             "| method | PDMS | hard PDMS | forget | HIR | HFR | remaining hard | trainable params | train s |",
             "|---|---|---|---|---|---|---|---|---|"]

    def line(n: str) -> str:
        rs = [p[n] for p in per]
        return (f"| {n} | " + " | ".join(_fmt([r[c] for r in rs]) for c in _COLS) +
                f" | {rs[0]['trainable_params']:,} | {_fmt([r['train_s'] for r in rs], pct=False)} |")

    tta = [n for n in names if n.startswith("R2SE ID4 ") and ("TTT" in n or "rejection" in n or "no test-time" in n)]
    inc = sorted([n for n in names if n.startswith("incremental step")], key=lambda n: (int(n.split()[2]), n))
    method_names = [n for n in names if not any(n.startswith(f"{k} = ") for k in ("eps", "rank", "k"))
                    and n not in tta and n not in inc]
    lines += [line(n) for n in method_names]
    tuned = [n for n in method_names if all("val_grid" in p[n] for p in per)]
    if tuned:
        lines += ["", "Settings chosen on val (val PDMS x100 of each grid value; the best one is used on test):", ""]
        for n in tuned:
            for seed, p in zip(seeds, per):
                grid = ", ".join(f"{k}: {100 * v:.2f}" for k, v in p[n]["val_grid"].items())
                lines.append(f"* {n}, seed {seed}: {grid}")
    if tta:
        lines += ["", "## Test-time adaptation (on the ID4 specialist; no privileged scorer at test time)", "",
                  "| variant | PDMS | hard PDMS | forget | HIR | HFR | remaining hard | ms / scene | extra ms / scene |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for n in tta:
            rs = [p[n] for p in per]
            lines.append(f"| {n} | " + " | ".join(_fmt([r[c] for r in rs]) for c in _COLS) +
                         f" | {_fmt([r['ms_per_scene'] for r in rs], pct=False)} | "
                         f"{_fmt([r['extra_ms_per_scene'] for r in rs], pct=False)} |")
    if inc:
        lines += ["", "## Incremental expansion (training split in 5 parts by episode; K members appended per part)",
                  "", "| step | train scenes seen | members | PDMS | hard PDMS | forget | HIR | HFR | remaining hard |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for n in inc:
            rs = [p[n] for p in per]
            lines.append(f"| {n.replace('incremental ', '')} | {rs[0]['train_scenes_seen']} | {rs[0]['members']} | " +
                         " | ".join(_fmt([r[c] for r in rs]) for c in _COLS) + " |")
        lines += ["", "![incremental](incremental.png)"]
        _plot_incremental(per, inc, out / "incremental.png")
    for kind, label in (("eps", "eps (hard-case share, %)"), ("rank", "adapter rank (64 = full rank of the head)"),
                        ("k", "K (ensemble members)")):
        d = results[0]["defaults"][kind]
        rows = sorted([n for n in names if n.startswith(f"{kind} = ")], key=lambda n: float(n.split()[2]))
        if not rows:
            continue
        lines += ["", f"## Ablation: {label}; default {d:g} is the R2SE rows above", "",
                  "| setting | PDMS | hard PDMS | forget | HIR | HFR | remaining hard | trainable params | train s |",
                  "|---|---|---|---|---|---|---|---|---|"] + [line(n) for n in rows]
    sw = results[0].get("sigma_sweep_test") or {}
    if sw:
        lines += ["", "## Ablation: sigma (gate), test PDMS of ID0 per sigma (the run chose sigma on val: "
                  f"{', '.join(str(r['defaults']['sigma_chosen_on_val']) for r in results)})", "",
                  "| sigma | PDMS | hard PDMS | specialist share |", "|---|---|---|---|"]
        for s in sw:
            vals = [r["sigma_sweep_test"][s] for r in results if s in r.get("sigma_sweep_test", {})]
            lines.append(f"| {s} | {_fmt([v['PDMS'] for v in vals])} | {_fmt([v['hard_PDMS'] for v in vals])} | "
                         f"{_fmt([v['specialist_share'] for v in vals])} |")
    scenes = stack_per_scene(per_scene) if per_scene else None
    lines += ["", "## The paper's claims, here", "",
              f"A claim holds only when every seed supports it by more than {PDMS_LEVEL} PDMS ({FORGET_LEVEL} points "
              "of forget rate for the forgetting claims; smaller differences count as level) **and** its paired 95 % "
              "interval excludes 0. The interval resamples whole test logs and the seeds (10,000 resamples; scenes "
              "of one log are not independent, and another seed trains another generalist)." +
              ("" if scenes else " These rows keep no per-scene scores, so there are no intervals here."), ""]
    lines += claims(per, method_names, scenes) + ["", "![methods](experiments.png)", ""]
    atomic_write_bytes(out / "experiments.md", ("\n".join(lines) + "\n").encode())
    _plot(per, method_names, out / "experiments.png")


def seed_verdict(holds: list[bool], against: list[bool]) -> str:
    """A claim's verdict over seeds from each seed's outcome: ``holds[i]`` (seed i supports it beyond the
    claim's level), ``against[i]`` (seed i contradicts it beyond that level); neither is "level".

    "holds (3 of 3 seeds)", "does not hold (0 of 3 seeds; 1 against, 2 level)" or "mixed (1 of 3 seeds;
    1 against, 1 level)": a claim holds only when every seed supports it."""
    n, k, a = len(holds), int(sum(holds)), int(sum(against))
    rest = n - k - a
    tail = ", ".join(x for x in ((f"{a} against" if a else ""), (f"{rest} level" if rest else "")) if x)
    if k == n:
        return f"holds ({k} of {n} seed{'s' if n > 1 else ''})"
    word = "does not hold" if k == 0 else "mixed"
    return f"{word} ({k} of {n} seed{'s' if n > 1 else ''}{'; ' + tail if tail else ''})"


def stack_per_scene(per_scene: list[dict | None]) -> dict | None:
    """{"pdms": {row name: [S, N]}, "logs": [N]} over the seeds' :func:`load_per_scene`, for the rows every
    seed has; None when a seed has none or the seeds' test scenes differ."""
    if not per_scene or any(p is None for p in per_scene):
        return None
    if any(p["tokens"] != per_scene[0]["tokens"] for p in per_scene):
        log.warning("experiments: the seeds' test scenes differ; the claims get no intervals")
        return None
    names = [n for n in per_scene[0]["pdms"] if all(n in p["pdms"] for p in per_scene)]
    return {"pdms": {n: np.stack([p["pdms"][n] for p in per_scene]) for n in names},
            "logs": np.asarray(per_scene[0]["logs"])}


def log_seed_interval(diff: np.ndarray, logs: np.ndarray, n_boot: int = 10000) -> tuple[float, float]:
    """The paired 95 % interval of the mean of ``diff`` [S, N] that resamples whole logs (``logs`` [N]) and,
    with S > 1, the seeds (:func:`r2se.eval.stats.paired_bootstrap`)."""
    from r2se.eval.stats import paired_bootstrap

    d = np.atleast_2d(diff)
    b = paired_bootstrap(d, n_boot=n_boot, groups=logs, resample_seeds=d.shape[0] > 1)
    return b["lo"], b["hi"]


def claims(per: list[dict], names: list[str], scenes: dict | None = None) -> list[str]:
    """One line per paper claim: the verdict over seeds (:func:`seed_verdict`), the mean difference and
    the per-seed differences. Differences within PDMS_LEVEL / FORGET_LEVEL of 0 count as level. With
    ``scenes`` (:func:`stack_per_scene`) each claim also gets its interval over logs and seeds
    (:func:`log_seed_interval`), and a claim that holds on every seed but whose interval includes 0 reads
    "not resolved"."""
    def v(n: str, c: str) -> np.ndarray:  # per seed, x100
        return 100 * np.array([p[n][c] for p in per], dtype=float) if all(n in p for p in per) else np.full(len(per), np.nan)

    def fmt(d: np.ndarray, unit: str = "") -> str:
        each = " / ".join(f"{x:+.2f}" for x in d)
        return f"mean {np.mean(d):+.2f}{unit}" + (f"; per seed {each}" if len(d) > 1 else "")

    g = "generalist (ID1)"
    have = scenes is not None and g in scenes["pdms"]

    def pd(n: str) -> np.ndarray | None:  # [S, N] per-scene PDMS x100
        return 100 * scenes["pdms"][n] if have and n in scenes["pdms"] else None

    def fg(n: str) -> np.ndarray | None:  # [S, N] per-scene forget indicator x100 (as shift_stats counts it)
        return 100 * (scenes["pdms"][n] < scenes["pdms"][g] - 1e-9) if have and n in scenes["pdms"] else None

    def ci(d: np.ndarray | None, unit: str = "") -> tuple[str, float]:
        """(" [lo, hi] over logs and seeds", lo) of the per-scene difference, or ("", nan)."""
        if d is None:
            return "", float("nan")
        lo, hi = log_seed_interval(d, scenes["logs"])
        return f"; 95 % interval over logs and seeds [{lo:+.2f}, {hi:+.2f}]{unit}", lo

    def verdict(seeds: str, lo: float) -> str:
        if seeds.startswith("holds") and not np.isnan(lo) and lo <= 0:  # nan: no per-scene scores, no interval
            return seeds.replace("holds", "not resolved: holds on every seed", 1) + ", but the interval includes 0"
        return seeds

    def higher(d: np.ndarray, per_scene: np.ndarray | None, level: float = PDMS_LEVEL,
               unit: str = "") -> tuple[str, str]:
        """The verdict and interval text of "d > 0" (d [S] per seed; per_scene [S, N] the same difference)."""
        text, lo = ci(per_scene, unit)
        return verdict(seed_verdict(list(d > level), list(d < -level)), lo), text

    def sub(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
        return None if a is None or b is None else a - b

    out = []
    r0, r4 = "R2SE ID0", "R2SE ID4"
    if r0 in names:
        d = v(r0, "PDMS") - v(g, "PDMS")
        word, text = higher(d, sub(pd(r0), pd(g)))
        out.append(f"- R2SE improves the generalist: {word} (ID0 - ID1: {fmt(d)} PDMS{text}; hard subset "
                   f"{np.mean(v(r0, 'hard_PDMS') - v(g, 'hard_PDMS')):+.2f}).")
    fts = [n for n in names if n.startswith(("full FT", "EWC")) and not n.endswith("+ gate (D)")]
    if r0 in names and fts:
        gaps = np.stack([v(n, "forget_rate") - v(r0, "forget_rate") for n in fts])  # [methods, seeds]
        los, parts = [], []
        for n in fts:
            text, lo = ci(sub(fg(n), fg(r0)), " points")
            los.append(lo)
            parts.append(f"{n} {np.mean(v(n, 'forget_rate')):.1f} %" + (text.replace("; 95 %", ", 95 %") if text else ""))
        word = verdict(seed_verdict(list((gaps > FORGET_LEVEL).all(0)), list((gaps < -FORGET_LEVEL).any(0))),
                       min(los) if have else float("nan"))
        out.append(f"- Full fine-tuning forgets more than R2SE: {word} ({'; '.join(parts)}; vs R2SE ID0 "
                   f"{np.mean(v(r0, 'forget_rate')):.1f} %; every method must forget more).")
    if r0 in names and r4 in names:
        d = v(r0, "forget_rate") - v(r4, "forget_rate")
        word, text = higher(-d, sub(fg(r4), fg(r0)), FORGET_LEVEL, " points")
        dp = v(r0, "PDMS") - v(r4, "PDMS")
        out.append(f"- Self-aware expansion (the gate) reduces forgetting: {word} "
                   f"(forget rate ID4 - ID0: {fmt(-d, ' points')}{text}; PDMS ID0 - ID4: "
                   f"{fmt(dp)}{ci(sub(pd(r0), pd(r4)))[0]}).")
    gated_ft = [n for n in names if n in (f"{FT_NAMES['ft_rl']} + gate (D)",  # the strongest specialist of the three
                                          f"{FT_NAMES['ft_rl']}, agreeing with ID4, + gate (D)")]
    for n in gated_ft:  # not a paper claim: would a gate on the generalist's doubt do over full fine-tuning?
        if r0 in names:
            d = v(r0, "PDMS") - v(n, "PDMS")
            word, text = higher(d, sub(pd(r0), pd(n)))
            what = ("one fine-tuned model, played where it agrees with the ID4 ensemble and the generalist doubts "
                    "its own plan" if "agreeing" in n else "one fine-tuned model, gated on the generalist's own doubt")
            out.append(f"- R2SE beats {n} (r2se's question, not the paper's: {what}): {word} (PDMS ID0 - it: "
                       f"{fmt(d)}{text}; forget rate "
                       f"{np.mean(v(n, 'forget_rate')):.1f} % against {np.mean(v(r0, 'forget_rate')):.1f} %).")
    chain = f"R2SE, else {FT_NAMES['ft_rl']} (D, M)"
    if chain in names and r0 in names:  # r2se's question: does a second specialist behind the margin add to R2SE?
        d = v(chain, "PDMS") - v(r0, "PDMS")
        word, text = higher(d, sub(pd(chain), pd(r0)))
        out.append(f"- {chain} beats R2SE ID0 (r2se's question, not the paper's: the fine-tuned plan where R2SE's gate "
                   f"keeps the generalist and the fine-tuned model prefers its plan clearly): {word} (PDMS it - ID0: "
                   f"{fmt(d)}{text}; forget rate {np.mean(v(chain, 'forget_rate')):.1f} % against "
                   f"{np.mean(v(r0, 'forget_rate')):.1f} %).")
    allnames = set(per[0])
    base4 = "R2SE ID4 (no test-time adaptation)"
    for n in sorted(allnames):
        if base4 in allnames and n.startswith("R2SE ID4 +"):
            d = v(n, "PDMS") - v(base4, "PDMS")
            word, text = higher(d, sub(pd(n), pd(base4)))
            out.append(f"- {n[len('R2SE ID4 + '):]} improves the specialist at test time: {word} "
                       f"(PDMS {fmt(d)}{text}; extra {np.mean([p[n]['extra_ms_per_scene'] for p in per]):.1f} ms per scene).")
    if "incremental step 1 ID0" in allnames and "incremental step 5 ID0" in allnames:
        a, b = "incremental step 1 ID0", "incremental step 5 ID0"
        dp, df = v(b, "PDMS") - v(a, "PDMS"), v(b, "forget_rate") - v(a, "forget_rate")
        text, lo = ci(sub(pd(b), pd(a)))
        word = verdict(seed_verdict(list((dp > PDMS_LEVEL) & (df <= FORGET_LEVEL)),
                                    list((dp < -PDMS_LEVEL) | (df > FORGET_LEVEL))), lo)
        out.append(f"- Incremental expansion gains as parts are added without forgetting more: {word} "
                   f"(PDMS step 1 -> 5 {np.mean(v(a, 'PDMS')):.1f} -> {np.mean(v(b, 'PDMS')):.1f}, {fmt(dp)}{text}; "
                   f"forget rate {np.mean(v(a, 'forget_rate')):.1f} -> {np.mean(v(b, 'forget_rate')):.1f} %).")
    dyn = [n for n in names if n.startswith("dynamic")]
    if r0 in names and dyn:
        d = v(r0, "PDMS") - v(dyn[0], "PDMS")
        word, text = higher(d, sub(pd(r0), pd(dyn[0])))
        out.append(f"- R2SE beats a dynamic network (cluster adapters + classifier): {word} (PDMS {fmt(d)}{text}).")
    return out


def _plot(per: list[dict], names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for n in names:
        x = max(per[0][n]["trainable_params"], 1)
        y = 100 * np.mean([p[n]["PDMS"] for p in per])
        f = 100 * np.mean([p[n]["forget_rate"] for p in per])
        ax.scatter([x], [y], s=30 + 8 * f, alpha=0.7)
        ax.annotate(f"{n} (forget {f:.0f} %)", (x, y), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("trainable parameters (log; the generalist: 1)")
    ax.set_ylabel("test PDMS x100")
    ax.set_title("refinement methods: PDMS vs cost; marker size = forget rate", fontsize=9)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def _plot_incremental(per: list[dict], names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=110)
    for tag, style in (("ID4", "o-"), ("ID0", "s--")):
        ns = [n for n in names if n.endswith(tag)]
        steps = [per[0][n]["step"] for n in ns]
        ax.plot(steps, [100 * np.mean([p[n]["PDMS"] for p in per]) for n in ns], style, label=f"PDMS {tag}")
        ax.plot(steps, [100 * np.mean([p[n]["forget_rate"] for p in per]) for n in ns], style, alpha=0.4,
                label=f"forget rate % {tag}")
    base = 100 * np.mean([p["generalist (ID1)"]["PDMS"] for p in per if "generalist (ID1)" in p])
    ax.axhline(base, color="gray", ls=":", label="generalist PDMS")
    ax.set_xlabel("step (parts of the training split seen)")
    ax.set_ylabel("x100")
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


def run_experiments(preset: str, seeds: list[int], runs_root: str | Path = "runs", overrides: list[str] = (),
                    baselines: bool = True, ablations: bool = True, progress: bool = True) -> Path:
    """Every seed's run (made if missing), its experiments, and the aggregate over seeds."""
    from r2se.run import Run, load_run_config

    results = []
    for seed in seeds:
        out = Path(runs_root) / f"{preset}-s{seed}"
        cfg = load_run_config(None, list(overrides), preset, seed)
        check_vocabulary_planner(cfg.planner, "r2se experiments")  # before any stage runs
        Run(cfg, out, progress=progress).run()  # skips the stages that are done
        results.append(Experiments(out, progress=progress).run_all(baselines, ablations))
    agg = Path(runs_root) / "experiments"
    write_markdown(results, agg, [load_per_scene(Path(runs_root) / f"{preset}-s{seed}" / "experiments") for seed in seeds])
    atomic_write_bytes(agg / "experiments.json", json.dumps(results, indent=2).encode())
    return agg
