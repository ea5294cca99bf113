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
``experiments.md`` (per run, and over seeds as mean +- std in ``runs/experiments/``) holds the tables,
a plot of PDMS against trainable parameters and forgetting, and a line per paper claim.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from r2se.data.io import atomic_savefig, atomic_write_bytes

log = logging.getLogger("r2se.experiments")
EPS = (0.5, 1.0, 5.0, 10.0)
RANKS = (4, 16, 64)  # 64 = the full rank of the adapted head layers (d_model 64)
KS = (1, 3, 6, 10)


def _metrics(pdms: np.ndarray, base: np.ndarray, hard: np.ndarray) -> dict:
    from r2se.report import shift_stats

    return {"PDMS": float(pdms.mean()), "hard_PDMS": float(pdms[hard].mean()) if hard.any() else float("nan"),
            **shift_stats(pdms, base)}


class Experiments:
    def __init__(self, run_dir: str | Path, progress: bool = True):
        from r2se.config import from_dict
        from r2se.run import Run, RunConfig

        self.run_dir = Path(run_dir)
        if not (self.run_dir / "report" / "done.json").exists():
            raise FileNotFoundError(f"{self.run_dir}: not a finished r2se run (no report/done.json)")
        cfg = from_dict(RunConfig, json.loads((self.run_dir / "report" / "config.json").read_text()))
        self.r = Run(cfg, self.run_dir, progress=False)
        self.progress = progress
        self.out = self.run_dir / "experiments"
        self.test, self.val = self.r.features("test"), self.r.features("val")
        self.st, self.sv = self.r.split_scores("test"), self.r.split_scores("val")
        self.hard = np.asarray(self.test.hard, dtype=bool)
        self.man = self.r.manifest()
        self.gate = json.loads((self.run_dir / "calibrate" / "gate.json").read_text())
        ens = self.r.ensemble("ID4")
        o = self.r.members_outputs(ens, self.test)
        self.base_choice = o["generalist_choice"]
        self.base = self._pdms(self.base_choice)

    # ------------------------------------------------------------------ scoring helpers
    def _pdms(self, choice: np.ndarray, split: str = "test") -> np.ndarray:
        s = self.st if split == "test" else self.sv
        return s[np.arange(len(choice)), choice, 6].astype(np.float64)

    def _row(self, name: str, choice: np.ndarray, params: int, seconds: float, extra: dict | None = None) -> dict:
        return {"name": name, **_metrics(self._pdms(choice), self.base, self.hard), "trainable_params": int(params),
                "train_s": round(float(seconds), 1), **(extra or {})}

    def _ensemble_rows(self, name: str, ens, params: int, seconds: float) -> list[dict]:
        """ID4 (always on) and ID0 (gated: GPD on the val hard cases, sigma chosen on val) of an ensemble."""
        from r2se.expansion.gate import choose_sigma, decide, sigma_sweep
        from r2se.expansion.gpd import fit_tail

        gc = self.r.cfg.gate
        ov, ot = self.r.members_outputs(ens, self.val), self.r.members_outputs(ens, self.test)
        hv = np.asarray(self.gate.get("hard_val_index") or [], dtype=np.int64)
        if len(hv) < 3:
            hv = np.argsort(-ov["uncertainty"], kind="stable")[:3]
        tail = fit_tail(ov["uncertainty"][hv], gc.tail, gc.u0)
        g, sp = self._pdms(ov["generalist_choice"], "val"), self._pdms(ov["specialist_choice"], "val")
        sigma = choose_sigma(sigma_sweep(tail.cdf(ov["uncertainty"]), sp, g, tuple(gc.sigma_grid), gc.specialist_when))
        use = decide(tail.cdf(ot["uncertainty"]), sigma, gc.specialist_when)
        gated = np.where(use, ot["specialist_choice"], ot["generalist_choice"])
        return [self._row(f"{name} ID4", ot["specialist_choice"], params, seconds),
                self._row(f"{name} ID0", gated, params, seconds, {"sigma": sigma, "specialist_share": float(use.mean())})]

    def _cached(self, name: str, fn) -> list[dict]:
        f = self.out / name / "result.json"
        if f.exists():
            log.info("experiments: %s done (skipped)", name)
            return json.loads(f.read_text())
        log.info("experiments: %s running", name)
        rows = fn(self.out / name)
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
        from r2se.planner.imitation import observation

        out = []
        with torch.no_grad():
            for s in range(0, len(fs), 256):
                out.append(planner(observation(fs, np.arange(s, min(s + 256, len(fs))))).log_probs.argmax(1).numpy())
        return np.concatenate(out)

    def baseline_rows(self, method: str, lr: float = 2e-4, ewc_lambda: float = 1.0, n_clusters: int = 4):
        def fn(out: Path) -> list[dict]:
            from r2se.refine import baselines as B

            fs, scores = self.r.features("train"), self.r.train_scores()
            rl, hard = np.asarray(self.man["rl_index"]), np.asarray(self.man["hard_index"])
            t0 = time.perf_counter()
            if method != "dynamic":
                planner, hist = B.finetune(method, self.r.cfg.refine, self.r.generalist_path, fs, rl, scores, hard,
                                           lr=lr, ewc_lambda=ewc_lambda, progress=self.progress)
                return [self._row({"ft_imitation": "full FT, imitation", "ft_rl": "full FT, RL objective",
                                   "ewc": f"EWC (lambda {ewc_lambda:g})"}[method], self._choices(planner, self.test),
                                  B.trainable_parameters(planner), time.perf_counter() - t0,
                                  {"lr": lr, "last_epoch": hist[-1]})]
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
                from r2se.adapters.lora import adapter_parameters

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
                d = self.r.difficulty("train")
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

    def run_all(self, baselines: bool = True, ablations: bool = True) -> dict:
        from tqdm import tqdm

        d = self.r.cfg
        jobs = [("r2se", lambda: self._cached("r2se", self.r2se_rows))]
        if baselines:
            jobs += [(m, (lambda m=m: self.baseline_rows(m))) for m in ("ft_imitation", "ft_rl", "ewc", "dynamic")]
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
        write_markdown([res], self.out)
        return res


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


def write_markdown(results: list[dict], out: Path) -> None:
    """``experiments.md`` and ``experiments.png`` of one or more seeds (mean +- std over seeds)."""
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

    method_names = [n for n in names if not any(n.startswith(f"{k} = ") for k in ("eps", "rank", "k"))]
    lines += [line(n) for n in method_names]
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
    lines += ["", "## The paper's claims, here", ""] + claims(per, method_names) + ["", "![methods](experiments.png)", ""]
    atomic_write_bytes(out / "experiments.md", ("\n".join(lines) + "\n").encode())
    _plot(per, method_names, out / "experiments.png")


def claims(per: list[dict], names: list[str]) -> list[str]:
    def m(n: str, c: str) -> float:
        return float(np.mean([p[n][c] for p in per])) if all(n in p for p in per) else float("nan")

    out = []
    r0, r4, g = "R2SE ID0", "R2SE ID4", "generalist (ID1)"
    if r0 in names:
        d = 100 * (m(r0, "PDMS") - m(g, "PDMS"))
        out.append(f"- R2SE improves the generalist: {'holds' if d > 0 else 'does not hold'} here "
                   f"(ID0 - ID1 = {d:+.2f} PDMS; hard subset {100 * (m(r0, 'hard_PDMS') - m(g, 'hard_PDMS')):+.2f}).")
    fts = [n for n in names if n.startswith(("full FT", "EWC"))]
    if r0 in names and fts:
        worse = [n for n in fts if m(n, "forget_rate") > m(r0, "forget_rate")]
        rates = ", ".join(f"{n} {100 * m(n, 'forget_rate'):.1f} %" for n in fts)
        out.append(f"- Full fine-tuning forgets more than R2SE: {'holds' if len(worse) == len(fts) else 'does not hold'}"
                   f" ({rates} vs R2SE ID0 {100 * m(r0, 'forget_rate'):.1f} %).")
    if r0 in names and r4 in names:
        d = 100 * (m(r0, "forget_rate") - m(r4, "forget_rate"))
        out.append(f"- Self-aware expansion (the gate) reduces forgetting: {'holds' if d < 0 else 'does not hold'} "
                   f"(forget rate ID0 - ID4 = {d:+.1f} points; PDMS ID0 - ID4 = "
                   f"{100 * (m(r0, 'PDMS') - m(r4, 'PDMS')):+.2f}).")
    dyn = [n for n in names if n.startswith("dynamic")]
    if r0 in names and dyn:
        d = 100 * (m(r0, "PDMS") - m(dyn[0], "PDMS"))
        out.append(f"- R2SE beats a dynamic network (cluster adapters + classifier): "
                   f"{'holds' if d > 0 else 'does not hold'} (PDMS {d:+.2f}).")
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


def run_experiments(preset: str, seeds: list[int], runs_root: str | Path = "runs", overrides: list[str] = (),
                    baselines: bool = True, ablations: bool = True, progress: bool = True) -> Path:
    """Every seed's run (made if missing), its experiments, and the aggregate over seeds."""
    from r2se.run import Run, load_run_config

    results = []
    for seed in seeds:
        out = Path(runs_root) / f"{preset}-s{seed}"
        cfg = load_run_config(None, list(overrides), preset, seed)
        Run(cfg, out, progress=progress).run()  # skips the stages that are done
        results.append(Experiments(out, progress=progress).run_all(baselines, ablations))
    agg = Path(runs_root) / "experiments"
    write_markdown(results, agg)
    atomic_write_bytes(agg / "experiments.json", json.dumps(results, indent=2).encode())
    return agg
