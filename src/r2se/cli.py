"""The ``r2se`` command line.

Exit codes: 0 success, 1 an error while running, 2 bad input or usage (with a message on stderr
that names the file, the field and the fix). Data go to stdout, messages to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from r2se.version import __version__

log = logging.getLogger("r2se")

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(Exception):
    """An input file or argument is unusable; the message says what and how to fix it."""


def load_poses(path: str) -> np.ndarray:
    """Candidate plans from ``.npy`` or ``.json``: shape [M, 8, 3] (or [8, 3] for one plan)."""
    from r2se.sim.rollout import PlanError, check_plans

    p = Path(path)
    if not p.exists():
        raise BadInput(f"{path}: file not found")
    try:
        if p.suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif p.suffix == ".json":
            obj = json.loads(p.read_text(encoding="utf-8"))
            if isinstance(obj, dict) and "cases" in obj:  # a parity fixture
                obj = [c["poses"] for c in obj["cases"]]
            elif isinstance(obj, dict) and "poses" in obj:
                obj = obj["poses"]
            arr = np.asarray(obj, dtype=np.float64)
        else:
            raise BadInput(f"{path}: unknown extension {p.suffix!r}; give a .npy or .json array of shape [M, 8, 3]")
    except BadInput:
        raise
    except Exception as exc:  # json / npy header / dtype / overflow / nesting errors of a damaged file
        raise BadInput(f"{path}: cannot read poses ({type(exc).__name__}: {str(exc)[:200]}); expected a numeric "
                       "array of shape [M, 8, 3]") from None
    try:
        return check_plans(arr, source=str(path))
    except PlanError as exc:
        raise BadInput(str(exc)) from None


def load_names(path: str, m: int) -> list[str]:
    """Optional candidate names: the "names" list of a poses JSON object, else empty strings."""
    if not str(path).endswith(".json"):
        return [""] * m
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return [""] * m
    if isinstance(obj, dict) and isinstance(obj.get("names"), list) and len(obj["names"]) == m:
        return [str(n) for n in obj["names"]]
    if isinstance(obj, dict) and isinstance(obj.get("cases"), list):
        return [str(c.get("name", "")) for c in obj["cases"]][:m]
    return [""] * m


def _format_table(rows: list[dict[str, float]], reasons: list[str], names: list[str]) -> str:
    keys = ["NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS"]
    head = f"{'#':>5} " + " ".join(f"{k:>6}" for k in keys) + "  candidate"
    lines = [head, "-" * len(head)]
    for i, (r, why, name) in enumerate(zip(rows, reasons, names)):
        note = " ".join(x for x in (name, f"[{why}]" if why else "") if x)
        lines.append(f"{i:>5} " + " ".join(f"{r[k]:6.3f}" for k in keys) + (f"  {note}" if note else ""))
    if rows:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        lines.append("-" * len(head))
        lines.append(f"{'mean':>5} " + " ".join(f"{mean[k]:6.3f}" for k in keys))
    return "\n".join(lines)


def cmd_score(args: argparse.Namespace) -> int:
    from r2se.data.io import load_scene
    from r2se.sim.scorer import MetricCache
    from r2se.sim.subscores import ScorerConfig

    scene = load_scene(args.scene)
    poses = load_poses(args.poses)
    cache = MetricCache(scene, ScorerConfig(ep_normalization=args.ep_normalization))
    if args.metric == "epdms":
        from r2se.sim.epdms import SUBSCORES_V2, EPDMSScorer

        e = EPDMSScorer(cache).score(poses)
        keys = [*SUBSCORES_V2, "EPDMS"]
        rows = [{k: float(e[k][i]) for k in keys} for i in range(len(poses))]
        for i, why in enumerate(e["reason"]):
            if why:
                log.warning("candidate %d scored 0: %s", i, why)
        if args.json:
            sys.stdout.write(json.dumps(rows) + "\n")
        else:
            print(f"scene {scene.token}: {len(rows)} candidates, EPDMS (NAVSIM v2; TLC = 1: no traffic lights)")
            print(f"{'#':>5} " + " ".join(f"{k:>6}" for k in keys))
            for i, r in enumerate(rows):
                print(f"{i:>5} " + " ".join(f"{r[k]:6.3f}" for k in keys))
        return EXIT_OK
    table = cache.score(poses)
    rows = table.records()
    for i, why in enumerate(table.reason):
        if why:
            log.warning("candidate %d scored 0: %s", i, why)
    if args.json:
        sys.stdout.write(json.dumps(rows) + "\n")
    else:
        print(f"scene {scene.token}: {len(rows)} candidates, reference progress "
              f"{table.reference_raw_progress_m:.2f} m (EP normalisation: {args.ep_normalization})")
        print(_format_table(rows, table.reason, load_names(args.poses, len(rows))))
    return EXIT_OK


def cmd_scene_validate(args: argparse.Namespace) -> int:
    from r2se.data.io import load_bulk, load_scene

    n = 0
    for f in args.files:
        if str(f).endswith(".r2sb"):
            n += len(load_bulk(f))
        else:
            load_scene(f)
            n += 1
    print(f"ok: {n} scene(s) valid")
    return EXIT_OK


def cmd_scene_convert(args: argparse.Namespace) -> int:
    from r2se.data.io import bulk_to_json_dir, json_dir_to_bulk

    src, dst = Path(args.src), Path(args.dst)
    if src.is_dir() and dst.suffix == ".r2sb":
        n = json_dir_to_bulk(src, dst)
    elif src.suffix == ".r2sb":
        n = bulk_to_json_dir(src, dst)
    else:
        raise BadInput(f"convert: give a folder of *.json scenes and a .r2sb file (or the reverse), got {src} -> {dst}")
    print(f"converted {n} scene(s): {src} -> {dst}")
    return EXIT_OK


def cmd_data_build(args: argparse.Namespace) -> int:
    from r2se.bench.build import build

    man = build(args.preset, args.out, seed=args.seed, workers=args.workers, progress=not args.no_progress)
    b = man["built_now"]
    print(f"benchmark {man['preset']} (seed {man['seed']}): scenes {man['scenes']}; built now {b['scenes']} scenes "
          f"in {b['wall_s']} s ({b['scenes_per_s']} scenes/s, {b['workers']} workers)")
    return EXIT_OK


def _data_dir(args: argparse.Namespace) -> Path:
    return Path(args.data or Path("data") / "default")


def cmd_data_stats(args: argparse.Namespace) -> int:
    from r2se.bench.stats import benchmark_stats, format_stats

    d = Path(args.dir) if args.dir else _data_dir(args)
    if not (d / "manifest.json").exists():
        raise BadInput(f"{d}: no benchmark here (no manifest.json); build one with `r2se data build --out {d}`")
    st = benchmark_stats(d)
    print(json.dumps(st) if args.json else format_stats(st))
    return EXIT_OK


def _lookup(args: argparse.Namespace):
    from r2se.bench.stats import find_scene

    d = _data_dir(args)
    if not (d / "manifest.json").exists():
        raise BadInput(f"{d}: no benchmark here (no manifest.json); pass --data DIR or run `r2se data build`")
    try:
        return find_scene(d, args.token)
    except KeyError as exc:
        raise BadInput(str(exc.args[0])) from None


def cmd_data_show(args: argparse.Namespace) -> int:
    from r2se.bench.show import draw_scene

    scene = _lookup(args)
    cands = pdms = None
    if args.candidates:
        from r2se.sim.scorer import MetricCache

        cands = load_poses(args.candidates)
        pdms = MetricCache(scene).score(cands).PDMS
    out = draw_scene(scene, args.output, candidates=cands, pdms=pdms, radius_m=args.radius)
    print(f"wrote {out}")
    return EXIT_OK


def cmd_data_list(args: argparse.Namespace) -> int:
    """The scene tokens of a benchmark (what data show / data export take), with family, hard flag, split."""
    from r2se.bench.build import iter_scenes

    d = _data_dir(args)
    _require_benchmark(d)
    n = 0
    print("token\tsplit\tfamily\thard")
    for split in ([args.split] if args.split else ["train", "val", "test"]):
        for sc in iter_scenes(d, split):
            meta = sc.meta or {}
            if args.family and meta.get("family") != args.family:
                continue
            if args.hard and not meta.get("hard"):
                continue
            print(f"{sc.token}\t{split}\t{meta.get('family', '')}\t{int(bool(meta.get('hard', False)))}")
            n += 1
            if args.limit and n >= args.limit:
                return EXIT_OK
    return EXIT_OK


def cmd_data_export(args: argparse.Namespace) -> int:
    from r2se.data.io import save_scene

    save_scene(args.output, _lookup(args), indent=None)
    print(f"wrote {args.output}")
    return EXIT_OK


def _require_benchmark(d: Path) -> None:
    if not (d / "manifest.json").exists():
        raise BadInput(f"{d}: no benchmark here (no manifest.json); pass --data DIR or run `r2se data build`")


def cmd_pretrain(args: argparse.Namespace) -> int:
    from r2se import pipeline
    from r2se.config import ConfigError, PretrainConfig, load_config
    from r2se.planner.imitation import pretrain

    d = _data_dir(args)
    _require_benchmark(d)
    overrides = list(args.set or []) + ([f"seed={args.seed}"] if args.seed is not None else [])
    overrides += [f"device={args.device}"] if args.device else []
    try:
        cfg = load_config(PretrainConfig, args.config, overrides)
        from r2se.planner.device import resolve_device

        resolve_device(cfg.device)  # a device that is not there stops before any work
    except ConfigError as exc:
        raise BadInput(str(exc)) from None
    out = Path(args.out or Path("runs") / "pretrain" / f"{args.planner}-s{cfg.seed}")
    voc = pipeline.vocabulary(d, cfg.vocab_size, cfg.vocab_seed)
    train = pipeline.features(d, "train", cfg.sensor_seed, workers=args.workers)
    val = pipeline.features(d, "val", cfg.sensor_seed, workers=args.workers)
    scores = None
    if args.planner == "generalist" and cfg.model.subscore_heads:
        scores = pipeline.score_cache(d, voc, "train", train.tokens, workers=args.workers)
    pretrain(cfg, train, voc.poses, out, kind=args.planner, scores=scores, val=val,
             progress=not args.no_progress, stop_after_epochs=args.stop_after_epochs)
    print(f"wrote {out / ('model.safetensors' if (out / 'model.safetensors').exists() else 'last.safetensors')}")
    return EXIT_OK


def _is_class_spec(spec: str) -> bool:
    """``module:Class`` or ``path/file.py:Class`` (not NAME=PATH, not a checkpoint file)."""
    head, sep, cls = spec.rpartition(":")
    return bool(sep) and "=" not in spec and cls.isidentifier() and not spec.endswith(".safetensors") and bool(head)


def _user_planner(d: Path, spec: str):
    """A user's planner class built as ``Class(vocabulary)`` over the benchmark's default vocabulary."""
    from r2se import pipeline
    from r2se.config import ConfigError
    from r2se.planner.registry import build_planner

    try:
        return build_planner(spec, pipeline.vocabulary(d, 256, 0).poses).eval()
    except ConfigError as exc:
        raise BadInput(str(exc)) from None


def _learned_plans(d: Path, split: str, checkpoints: list[str], workers: int | None, device: str | None = None) -> dict:
    from r2se import pipeline
    from r2se.planner.device import resolve_device
    from r2se.planner.imitation import load_planner, plan_all

    dev = resolve_device(device or "cpu")
    out = {}
    fs = None
    for spec in checkpoints:
        if _is_class_spec(spec):  # a user's planner class by name (evaluated as built: Class(vocabulary))
            planner = _user_planner(d, spec)
            fs = fs or pipeline.features(d, split, 0, workers=workers)
            out[spec] = {str(t): p for t, p in zip(fs.tokens, plan_all(planner.to(dev), fs))}
            continue
        name, _, path = spec.rpartition("=")
        try:
            planner, meta = load_planner(path)
        except ValueError as exc:
            raise BadInput(f"--checkpoint {spec}: {str(exc).removeprefix(path + ': ')}") from None
        name = name or planner.name
        fs = fs or pipeline.features(d, split, meta["config"].get("sensor_seed", 0), workers=workers)
        plans = plan_all(planner.to(dev), fs)
        out[name] = {str(t): p for t, p in zip(fs.tokens, plans)}
    return out


def cmd_evaluate(args: argparse.Namespace) -> int:
    from r2se.eval.baselines import BASELINES
    from r2se.eval.benchmark import evaluate_baselines, format_table, summarize, write_results

    d = _data_dir(args)
    _require_benchmark(d)
    unknown = [p for p in args.planners if p not in BASELINES and not _is_class_spec(p)]
    if unknown:
        raise BadInput(f"--planners: unknown {unknown}; available: {', '.join(BASELINES)}, or a planner class as "
                       "module:Class (learned planners: --checkpoint NAME=PATH)")
    classes = [p for p in args.planners if _is_class_spec(p)]
    learned = _learned_plans(d, args.split, classes + list(args.checkpoint or []), args.workers, args.device)
    args.planners = [p for p in args.planners if p in BASELINES]
    rows = evaluate_baselines(d, args.planners, split=args.split, workers=args.workers, learned=learned,
                              metric=args.metric, progress=not args.no_progress)
    summary = summarize(rows)
    out = Path(args.out or Path("runs") / "eval" / args.split)
    write_results(rows, summary, out)
    subsets = ["all", "hard"] + sorted({k for v in summary.values() for k in v if k.startswith("family:")})
    for sub in subsets:
        print(format_table(summary, sub))
        print()
    print(f"wrote {out / 'per_scene.csv'} and {out / 'summary.json'}")
    return EXIT_OK


def _plans_of(d: Path, split: str, planner: str | None, checkpoint: str | None, workers: int | None) -> dict:
    """{token: plan [8, 3]} of one baseline or one checkpoint on a benchmark split."""
    from r2se.bench.build import iter_scenes
    from r2se.eval.baselines import BASELINES

    if (planner is None) == (checkpoint is None):
        raise BadInput("give one of --planner NAME (a baseline) or --checkpoint PATH")
    if checkpoint is not None:
        return next(iter(_learned_plans(d, split, [checkpoint], workers).values()))
    if planner not in BASELINES:
        raise BadInput(f"--planner {planner}: unknown; baselines: {', '.join(BASELINES)} (or --checkpoint PATH)")
    return {s.token: np.asarray(BASELINES[planner](s), dtype=np.float64) for s in iter_scenes(d, split)}


def cmd_navsim(args: argparse.Namespace) -> int:
    from r2se.navsim.submission import SubmissionError, pdm_rows, read_submission, write_pdm_csv, write_submission

    if args.navsim_command == "convert":
        return _navsim_convert(args)
    d = _data_dir(args)
    _require_benchmark(d)
    try:
        if args.navsim_command == "submission":
            plans = _plans_of(d, args.split, args.planner, args.checkpoint, args.workers)
            team = {"team_name": args.team_name, "authors": args.authors, "email": args.email,
                    "institution": args.institution, "country / region": args.country}
            n = write_submission(args.out, plans, team)
            print(f"wrote {args.out}: {n} trajectories of the {args.split} split ({args.planner or args.checkpoint})")
            return EXIT_OK
        # score: a submission's trajectories scored on the benchmark split, as navsim's run_pdm_score would
        from r2se.bench.build import iter_scenes
        from r2se.eval.benchmark import evaluate_baselines

        team, plans = read_submission(args.submission)
        tokens = [s.token for s in iter_scenes(d, args.split)]
        extra = sorted(set(plans) - set(tokens))
        missing = [t for t in tokens if t not in plans]
        if extra:
            log.warning("%d tokens of the submission are not in %s/%s (e.g. %s): not scored", len(extra), d,
                        args.split, extra[0])
        if missing:
            log.warning("%d tokens of %s/%s have no trajectory in the submission: valid = False", len(missing), d,
                        args.split)
        name = team.get("team_name") or "submission"
        rows = evaluate_baselines(d, [], args.split, args.workers, learned={name: plans}, missing_ok=True)
        out = Path(args.out or Path("runs") / "navsim" / f"{Path(args.submission).stem}.csv")
        avg = write_pdm_csv(out, pdm_rows(rows, name))
        print(f"{name}: PDMS {100 * avg['score']:.2f} on {sum(r['planner'] == name for r in rows)} scenes of "
              f"{args.split} ({len(missing)} without a trajectory); wrote {out}")
        return EXIT_OK
    except SubmissionError as exc:
        raise BadInput(str(exc)) from None


def _navsim_convert(args: argparse.Namespace) -> int:
    from r2se.navsim.logs import NavsimFormatError, SceneFilter, convert_logs, convert_metric_cache, load_scene_filter
    from r2se.navsim.maps import MapFormatError
    from r2se.navsim.metric_cache import CacheFormatError
    from r2se.navsim.pickles import ForeignPickleError

    if bool(args.logs) == bool(args.metric_cache) or (args.logs and not args.maps):
        raise BadInput("give --logs DIR with --maps DIR (NAVSIM logs), or --metric-cache DIR (a NAVSIM metric cache)")

    if args.scene_filter:
        filt = load_scene_filter(args.scene_filter)
    else:
        filt = SceneFilter(num_history_frames=args.history, num_future_frames=args.future,
                           frame_interval=args.frame_interval, max_scenes=args.max_scenes)
    if args.split is None and not (args.out.endswith(".r2sb") or not Path(args.out).suffix):
        raise BadInput(f"--out {args.out}: with no --split, a .r2sb shard or a folder for JSON scenes")
    t0 = time.perf_counter()
    try:
        if args.metric_cache:
            res = convert_metric_cache(args.metric_cache, args.out, args.split, progress=not args.no_progress)
        else:
            res = convert_logs(args.logs, args.maps, args.out, args.split, filt, args.radius,
                               progress=not args.no_progress)
    except (NavsimFormatError, MapFormatError, ForeignPickleError, CacheFormatError) as exc:
        raise BadInput(str(exc)) from None
    dt = time.perf_counter() - t0
    skipped = ", ".join(f"{n} {why}" for why, n in res.skipped.items()) or "none"
    where = f"{args.out} (split {args.split})" if args.split else args.out
    what = "metric caches of" if args.metric_cache else "scenes from"
    print(f"converted {res.scenes} {what} {res.logs} logs into {where} in {dt:.1f} s "
          f"({res.scenes / max(dt, 1e-9):.1f} scenes/s); skipped: {skipped}")
    return EXIT_OK


def cmd_experiments(args: argparse.Namespace) -> int:
    from r2se.config import ConfigError
    from r2se.experiments import run_experiments
    from r2se.run import RunLocked

    try:
        agg = run_experiments(args.preset, args.seeds, args.runs, args.set or [], baselines=args.only != "ablations",
                              ablations=args.only != "baselines", progress=not args.no_progress)
    except (ConfigError, RunLocked) as exc:
        raise BadInput(str(exc)) from None
    print((agg / "experiments.md").read_text())
    print(f"wrote {agg / 'experiments.md'} (per seed: {args.runs}/{args.preset}-s<seed>/experiments/)")
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    import torch

    from r2se import pipeline
    from r2se.planner.base import check_planner
    from r2se.planner.baselines import ConstantVelocity, LogReplay
    from r2se.planner.imitation import load_planner, observation

    d = _data_dir(args)
    _require_benchmark(d)
    fs = pipeline.features(d, args.split, 0)
    idx = np.arange(min(args.batch, len(fs)))
    ok = True
    for spec in args.planners:
        named = {"constant_velocity": ConstantVelocity, "expert": lambda: LogReplay("expert"),
                 "pdm_closed": lambda: LogReplay("reference")}
        if spec in named:
            planner = named[spec]()
        elif _is_class_spec(spec):
            planner = _user_planner(d, spec)
        else:
            try:
                planner, _ = load_planner(spec, allow_nonfinite=True)  # the checker reports non-finite weights
            except ValueError as exc:
                msg = str(exc) if str(exc).startswith(spec) else f"{spec}: {exc}"  # the path once
                raise BadInput(f"{msg} (or name a baseline: {', '.join(named)}, or a planner class module:Class)") \
                    from None
        torch.manual_seed(0)
        rep = check_planner(planner, observation(fs, idx, privileged=True))
        print(rep)
        ok &= rep.ok
    return EXIT_OK if ok else EXIT_ERROR


def cmd_run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from r2se.config import ConfigError
    from r2se.report import aggregate
    from r2se.run import STAGES, Run, RunLocked, load_run_config

    from r2se.planner.registry import is_builtin, planner_class

    device = [f"{sec}.device={args.device}" for sec in ("pretrain", "refine")] if args.device else []
    try:
        cfg = load_run_config(args.config, list(args.set or []) + device, args.preset, args.seed)
        from r2se.planner.device import resolve_device

        for dev_name in (cfg.pretrain.device, cfg.refine.device):  # a device that is not there: before any work
            resolve_device(dev_name)
        if not is_builtin(cfg.planner):
            planner_class(cfg.planner)  # a user's planner must import before any work starts
    except ConfigError as exc:
        raise BadInput(str(exc)) from None
    bad = [f for f in args.force or [] if f not in STAGES]
    if bad:
        raise BadInput(f"--force {bad[0]}: unknown stage; stages: {', '.join(STAGES)}")
    if args.seeds and args.seed is not None:
        raise BadInput("give either --seed S or --seeds S1 S2 ..., not both")
    seeds = args.seeds or [cfg.seed]
    base = Path(args.out) if args.out else Path("runs")
    outs = []
    for seed in seeds:
        out = (base / f"{cfg.preset}-s{seed}") if (args.seeds or not args.out) else base
        try:
            summary = Run(replace(cfg, seed=seed), out, progress=not args.no_progress).run(force=tuple(args.force or ()))
        except RunLocked as exc:
            raise BadInput(str(exc)) from None
        outs.append(out)
        if len(seeds) == 1:
            print((out / "report" / "report.md").read_text())
        print(f"seed {seed}: ID0 (R2SE) test PDMS {100 * summary['ID0']['test']['PDMS']:.1f} vs ID1 (generalist) "
              f"{100 * summary['ID1']['test']['PDMS']:.1f}; specialist share {100 * summary['specialist_share']:.1f}%; "
              f"report in {out / 'report'}")
    if len(seeds) > 1:
        agg_out = base / f"{cfg.preset}-report"
        aggregate(outs, agg_out)
        print((agg_out / "report.md").read_text())
        print(f"wrote {agg_out}")
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from r2se.report import aggregate

    runs = [Path(r) for r in args.runs]
    missing = [str(r) for r in runs if not (r / "report" / "summary.json").exists()]
    if missing:
        raise BadInput(f"--runs: no report/summary.json in {missing}; finish them with r2se run first")
    aggregate(runs, Path(args.out))
    print((Path(args.out) / "report.md").read_text())
    return EXIT_OK


def cmd_closedloop(args: argparse.Namespace) -> int:
    from r2se.closedloop.evaluate import PRESETS, evaluate_closed_loop, format_table, summarize, write
    from r2se.closedloop.runner import contract_planner
    from r2se.eval.baselines import constant_velocity, pdm_closed

    from r2se.closedloop.planners import planner_key, run_planners
    from r2se.data.io import atomic_write_bytes
    from r2se.planner.checkpoint import compute_platform, git_commit

    raw: dict = {}  # name -> torch planner, plain function, or None (the built-in expert)
    rule_based = {"constant_velocity": constant_velocity, "expert": None, "oracle": None, "pdm_closed": pdm_closed}
    for name in args.planners:
        if _is_class_spec(name):  # a user's planner class, built as Class(vocabulary of data/default)
            raw[name] = _user_planner(Path(getattr(args, "data", None) or "data/default"), name)
            continue
        if name not in rule_based:
            raise BadInput(f"--planners: unknown {name!r}; baselines: {', '.join(rule_based)}, or module:Class "
                           f"(learned planners: --checkpoint NAME=PATH or --run DIR)")
        raw[name] = rule_based[name]
    for spec in args.checkpoint or []:
        from r2se.planner.imitation import load_planner

        name, _, path = spec.rpartition("=")
        try:
            planner, _ = load_planner(path)
        except ValueError as exc:
            raise BadInput(f"--checkpoint {spec}: {exc}") from None
        raw[name or planner.name] = planner
    if args.run_planners and not args.run:
        raise BadInput("--run-planners needs --run DIR")
    if args.run:
        try:
            found = run_planners(args.run)
        except ValueError as exc:
            raise BadInput(f"--run: {exc}") from None
        unknown = [n for n in args.run_planners or [] if n not in found]
        if unknown:
            raise BadInput(f"--run-planners: {unknown[0]!r} is not a planner of {args.run}; it has {', '.join(found)}")
        # pick (r2se or ft_margin under another name) and the ungated specialists: driven only when named
        from r2se.closedloop.planners import ON_REQUEST

        raw.update({n: p for n, p in found.items()
                    if (n in args.run_planners if args.run_planners else n not in ON_REQUEST)})
    device = args.device or "cpu"
    if device != "cpu":  # a missing GPU is named here, before any route is driven (the workers resolve it again)
        from r2se.planner.device import resolve_device

        resolve_device(device)
    planners = {k: v if v is None or k in rule_based else contract_planner(v, device=device) for k, v in raw.items()}
    if not planners:
        raise BadInput("no planners: name --planners, --checkpoint or --run")
    preset = PRESETS[args.preset]
    per_ability = args.routes_per_ability or preset["per_ability"]
    duration = args.duration or preset["duration_s"]
    if per_ability < 1 or not 1.0 <= duration <= 120.0:
        raise BadInput("--routes-per-ability must be >= 1 and --duration within 1 ... 120 s")
    if args.picture_routes:  # a misspelt route name fails before anything is driven
        from r2se.closedloop.evaluate import pick_routes

        try:
            pick_routes(args.picture_routes, None, [], per_ability, args.seed, duration, args.split)
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    out = Path(args.out or Path("runs") / "closedloop")
    journal = out / "journal.jsonl"
    if args.fresh and journal.exists():
        journal.unlink()
    code = git_commit()
    keys = {k: planner_key(v, code) for k, v in raw.items()}
    rows = evaluate_closed_loop(planners, per_ability, args.seed, args.workers, not args.no_progress, duration,
                                journal=journal, planner_keys=keys, split=args.split)
    summary = summarize(rows)
    write(rows, summary, out)
    provenance = {"preset": args.preset, "split": args.split, "routes_per_ability": per_ability, "duration_s": duration,
                  "seed": args.seed,
                  "planner_keys": keys, "run": str(args.run) if args.run else None,
                  "checkpoints": list(args.checkpoint or []), "git_commit": code, "platform": compute_platform()}
    atomic_write_bytes(out / "config.json", json.dumps(provenance, indent=2).encode())
    print(format_table(summary))
    if args.pictures or args.gif or args.picture_routes or args.picture_failures:
        from r2se.closedloop.evaluate import draw_examples, pick_routes
        from r2se.closedloop.routes import ABILITIES

        chosen = None
        drawn = planners
        if args.picture_routes or args.picture_failures:
            try:
                chosen = pick_routes(args.picture_routes, args.picture_failures, rows, per_ability, args.seed, duration,
                                     args.split)
            except ValueError as exc:
                raise BadInput(str(exc)) from None
            if args.picture_failures and not args.picture_routes:  # the failing planner beside the expert
                drawn = {k: v for k, v in planners.items() if k in (args.picture_failures, "expert")}
        log.info("closed loop: drawing %d routes x %d planners (each route is driven again to draw it)",
                 len(chosen) if chosen is not None else len(ABILITIES), len(drawn))
        pics = draw_examples(drawn, out / "pictures", args.seed, gifs=args.gif, duration_s=duration, route_list=chosen,
                             progress=not args.no_progress, split=args.split)
        print(f"wrote {len(pics)} pictures to {out / 'pictures'}")
    print(f"wrote {out / 'per_route.csv'} and {out / 'summary.json'}")
    return EXIT_OK


def cmd_refine(args: argparse.Namespace) -> int:
    if not args.online:
        raise BadInput("r2se refine: only --online is a separate command (offline refinement is a stage of r2se run)")
    from r2se.closedloop.online import check_online_share, check_recovery, refine_online

    run = Path(args.run)
    if not (run / "refine" / "done.json").exists():
        raise BadInput(f"--run {run}: no finished refine stage; run r2se run first")
    try:  # before any route is driven
        check_online_share(args.online_share)
    except ValueError as exc:
        raise BadInput(f"--online-share: {exc}") from None
    try:
        check_recovery(args.recovery)
    except ValueError as exc:
        raise BadInput(f"--recovery: {exc}") from None
    s = refine_online(run, args.routes_per_ability, progress=not args.no_progress, online_share=args.online_share,
                      recovery=args.recovery, objective=args.online_objective)
    print(f"online hard cases: {s['failed_routes']} of {s['routes']} training routes failed "
          f"({s['failures']} failures with {args.recovery} recoveries per route); "
          f"{s['online_scenes']} scenes added to the RL set; wrote {run / 'refine_online'}")
    return EXIT_OK


def cmd_carla(args: argparse.Namespace) -> int:
    import importlib.util

    from r2se.closedloop.leaderboard import agent as agent_mod

    if args.carla_command == "routes":
        from r2se.closedloop.leaderboard.routes import BENCH2DRIVE_ABILITIES, RouteFileError, ability_counts, read_routes

        try:
            routes = read_routes(args.file)
        except RouteFileError as exc:
            raise BadInput(str(exc)) from None
        if args.json:
            print(json.dumps([{"id": r.id, "town": r.town, "length_m": round(r.length_m, 1),
                               "scenarios": [s.type for s in r.scenarios], "abilities": list(r.abilities)}
                              for r in routes], indent=2))
            return EXIT_OK
        print(f"{'route':>8} {'town':<8} {'length m':>9}  {'scenario':<32} abilities")
        for r in routes:
            first = r.scenarios[0].type if r.scenarios else "-"
            print(f"{r.id:>8} {r.town:<8} {r.length_m:9.1f}  {first:<32} {', '.join(r.abilities) or '-'}")
        counts = ability_counts(routes)
        print(f"{len(routes)} routes; per ability: " + ", ".join(f"{a} {counts[a]}" for a in BENCH2DRIVE_ABILITIES))
        return EXIT_OK
    if args.carla_command == "agent":
        print(agent_mod.__file__)
        return EXIT_OK
    if args.carla_command == "results":
        from r2se.closedloop.evaluate import write
        from r2se.closedloop.leaderboard.results import ResultsFileError, read_records, summarize_results
        from r2se.closedloop.leaderboard.routes import BENCH2DRIVE_ABILITIES, RouteFileError, read_routes

        try:
            rows, summary = summarize_results(read_routes(args.routes), read_records(args.file))
        except (RouteFileError, ResultsFileError) as exc:
            raise BadInput(str(exc)) from None
        summary = {args.name: summary}
        if args.out:
            write(rows, summary, args.out)
        d = summary[args.name]
        print(f"{args.name}: DS {100 * d['DS']:.1f}  SR {100 * d['SR']:.1f}  RC {100 * d['RC']:.1f}  IS {100 * d['IS']:.1f}"
              f"  ({d['records']} of {d['routes']} routes have a record)")
        print("success per ability: " + ", ".join(f"{a} {100 * d['ability_success'][a]:.1f}"
                                                   for a in BENCH2DRIVE_ABILITIES if a in d["ability_success"])
              + " (Traffic_Signs: a lower bound without the CARLA map)")
        if args.out:
            print(f"wrote {Path(args.out) / 'per_route.csv'} and {Path(args.out) / 'summary.json'}")
        return EXIT_OK
    # check: config + planner + the adapter's loop on a synthetic road, and what is importable
    from r2se.closedloop.leaderboard.dryrun import dry_run

    try:
        conf = agent_mod.load_agent_config(args.config)
        planner = agent_mod.planner_from_config(conf)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    r = dry_run(planner)
    print(f"agent config {args.config}: loads ({conf.planner if conf.run else conf.checkpoint})")
    print(f"dry run, 4 s at 20 Hz on a straight road behind a car at 5 m/s: {r['replans']} replans "
          f"({r['ms_per_replan']:.1f} ms each), final speed {r['final_speed']:.1f} m/s, gap {r['final_gap_m']:.1f} m, "
          f"{r['brake_ticks']} braking ticks")
    if r["final_gap_m"] <= 0:
        print(f"dry run: the planner drove into the car ahead (gap {r['final_gap_m']:.1f} m): the adapter works, the "
              "planner does not keep its distance here (an untrained or weak planner does this)")
    else:
        print(f"dry run: kept {r['final_gap_m']:.1f} m to the car ahead")
    for mod in ("carla", "leaderboard", "srunner"):
        print(f"  {mod:<12} {'importable' if importlib.util.find_spec(mod) else 'not importable (needed to evaluate in CARLA)'}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="r2se",
        description="R2SE: NAVSIM-faithful PDM scoring, embedded benchmark and hard-case refinement of driving planners.",
    )
    parser.add_argument("--version", action="version", version=f"r2se {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    parser.add_argument("--engine", choices=("local", "ray"), default=None,
                        help="where the parallel stages run (data build, features, score cache, evaluate, closed "
                             "loop): local processes, or Ray tasks (pip install 'r2se[ray]'; default $R2SE_ENGINE or "
                             "local)")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="with --engine ray: the cluster to join ('auto', 'ray://HEAD:10001'); default "
                             "$R2SE_RAY_ADDRESS, else a local Ray instance with one CPU per worker")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("score", help="score candidate plans of one scene with the PDM score (NAVSIM v1.1)",
                       description="Score candidate plans [M, 8, 3] (x, y, heading at t = 0.5 ... 4.0 s, ego rear-axle "
                                   "frame at t0) of an r2se.scene/1 scene. Candidates with NaN/inf values score 0 "
                                   "(reason on stderr); a wrong shape is an error (exit 2).")
    p.add_argument("scene", help="r2se.scene/1 JSON file")
    p.add_argument("poses", help=".npy or .json array of shape [M, 8, 3]")
    p.add_argument("--json", action="store_true", help="print exactly a JSON list of M objects (NC, DAC, DDC, TTC, EP, C, PDMS)")
    p.add_argument("--metric", choices=["pdms", "epdms"], default="pdms",
                   help="pdms: NAVSIM v1.1's PDM score (default); epdms: NAVSIM v2's extended score "
                        "(adds DDC and TLC multipliers, lane keeping, history comfort, the human penalty filter)")
    p.add_argument("--ep-normalization", choices=["reference", "batch"], default="reference",
                   help="EP against the reference alone (NAVSIM pdm_score, default) or against the best candidate too")
    p.set_defaults(func=cmd_score)

    ps = sub.add_parser("scene", help="validate or convert scene files")
    ssub = ps.add_subparsers(dest="scene_command", metavar="ACTION")
    ssub.required = True
    pv = ssub.add_parser("validate", help="check r2se.scene/1 JSON files or .r2sb shards")
    pv.add_argument("files", nargs="+")
    pv.set_defaults(func=cmd_scene_validate)
    pc = ssub.add_parser("convert", help="folder of JSON scenes <-> one .r2sb bulk shard")
    pc.add_argument("src")
    pc.add_argument("dst")
    pc.set_defaults(func=cmd_scene_convert)

    pd = sub.add_parser("data", help="build, inspect and export the embedded benchmark (highway-env logs)")
    dsub = pd.add_subparsers(dest="data_command", metavar="ACTION")
    dsub.required = True
    pb = dsub.add_parser("build", help="generate a preset's splits as resumable, parallel shards")
    pb.add_argument("--preset", default="default",
                    choices=["smoke", "default", "large", "default-heldout", "default-train2x"],
                    help="default-heldout: 9 further val episodes per family (no train or test), for choosing "
                    "between systems tuned on val; default-train2x: default with twice its train episodes (the "
                    "same val and test), for the data study")
    pb.add_argument("--out", help="output folder (default data/<preset>)")
    pb.add_argument("--seed", type=int, default=0)
    pb.add_argument("--workers", type=int, help="processes (default: one per core)")
    pb.add_argument("--no-progress", action="store_true", help="no progress bar")
    pb.set_defaults(func=cmd_data_build)
    pst = dsub.add_parser("stats", help="scenario mix, agents, speeds, hard cases and expert PDMS per family")
    pst.add_argument("dir", nargs="?", help="benchmark folder (default data/default)")
    pst.add_argument("--data", help=argparse.SUPPRESS)
    pst.add_argument("--json", action="store_true", help="print one JSON object")
    pst.set_defaults(func=cmd_data_stats)
    pli = dsub.add_parser("list", help="scene tokens (what show and export take), with split, family and hard flag")
    pli.add_argument("--data", help="benchmark folder (default data/default)")
    pli.add_argument("--split", choices=["train", "val", "test"], help="one split (default: all)")
    pli.add_argument("--family", help="one scenario family, e.g. roundabout")
    pli.add_argument("--hard", action="store_true", help="only the hard subset")
    pli.add_argument("--limit", type=int, help="at most this many tokens")
    pli.set_defaults(func=cmd_data_list)
    psh = dsub.add_parser("show", help="BEV picture of one scene (optionally candidates coloured by PDMS)")
    psh.add_argument("token", help="a scene token (r2se data list shows them)")
    psh.add_argument("-o", "--output", required=True, help="PNG file to write")
    psh.add_argument("--data", help="benchmark folder (default data/default)")
    psh.add_argument("--candidates", help=".npy / .json plans [M, 8, 3] to draw, coloured by their PDMS")
    psh.add_argument("--radius", type=float, default=60.0, help="half-size of the picture [m]")
    psh.set_defaults(func=cmd_data_show)
    pe = dsub.add_parser("export", help="write one scene as r2se.scene/1 JSON")
    pe.add_argument("token", help="a scene token (r2se data list shows them)")
    pe.add_argument("-o", "--output", required=True, help="the JSON file to write")
    pe.add_argument("--data", help="benchmark folder (default data/default)")
    pe.set_defaults(func=cmd_data_export)

    pv = sub.add_parser("evaluate", help="score planners on a benchmark split: per-scene CSV, summary.json, table")
    pv.add_argument("--split", default="test", choices=["train", "val", "test"], help="benchmark split (default test)")
    pv.add_argument("--data", help="benchmark folder (default data/default)")
    pv.add_argument("--out", help="results folder (default runs/eval/<split>)")
    pv.add_argument("--planners", nargs="*", default=["constant_velocity", "expert", "pdm_closed"],
                    help="baselines to evaluate: constant_velocity, expert, pdm_closed, or a planner class as "
                         "module:Class / path/file.py:Class (built as Class(vocabulary), untrained)")
    pv.add_argument("--no-progress", action="store_true", help="no progress bar")
    pv.add_argument("--checkpoint", action="append", metavar="[NAME=]PATH",
                    help="a learned planner from r2se pretrain (repeatable), e.g. generalist=runs/pretrain/generalist-s0/model.safetensors")
    pv.add_argument("--workers", type=int, help="processes (default: one per core)")
    pv.add_argument("--device", help="where the learned planners plan: cpu (default), cuda, cuda:N or auto")
    pv.add_argument("--metric", choices=["pdms", "epdms"], default="pdms",
                    help="epdms adds NAVSIM v2's TLC, LK, HC and EPDMS columns (about twice the scoring time)")
    pv.set_defaults(func=cmd_evaluate)

    pp = sub.add_parser("pretrain", help="imitation-pretrain the generalist (or the ego-status MLP) on a benchmark",
                        description="Fits (or reuses) the vocabulary, the feature sets and the vocabulary score cache "
                                    "under <data>/derived, then trains with AdamW + cosine schedule. Checkpoints "
                                    "(safetensors) after every epoch; rerunning resumes. TensorBoard scalars in "
                                    "<out>/tensorboard.")
    pp.add_argument("--data", help="benchmark folder (default data/default)")
    pp.add_argument("--out", help="run folder (default runs/pretrain/<planner>-s<seed>)")
    pp.add_argument("--planner", default="generalist", choices=["generalist", "diffusion", "ego_mlp"],
                    help="generalist (categorical over the vocabulary), diffusion (truncated diffusion from anchors, "
                         "DiffusionDrive-style) or ego_mlp (default generalist)")
    pp.add_argument("--seed", type=int, help="training seed (overrides the config)")
    pp.add_argument("--config", help="YAML file of PretrainConfig fields (the `pretrain:` section of configs/default.yaml "
                                     "lists them)")
    pp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field, e.g. epochs=4 or model.d_model=128")
    pp.add_argument("--device", help="cpu (default), cuda, cuda:N or auto (the first GPU if there is one)")
    pp.add_argument("--workers", type=int, help="processes for features and the score cache (default: one per core)")
    pp.add_argument("--stop-after-epochs", type=int, help=argparse.SUPPRESS)
    pp.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    pp.set_defaults(func=cmd_pretrain)

    pr = sub.add_parser("run", help="the whole pipeline: data, pretrain, mine, refine, calibrate, evaluate, report",
                        description="Runs every stage on an embedded benchmark preset; each stage writes <out>/<stage>/ "
                                    "with its artifact and config. A rerun skips finished stages; --force STAGE "
                                    "redoes that stage and the ones after it. Killed runs resume.")
    pr.add_argument("--preset", choices=["smoke", "default", "large"], help="benchmark preset (default: default)")
    pr.add_argument("--out", help="run folder (default runs/<preset>-s<seed>; with --seeds: the parent folder, default runs)")
    pr.add_argument("--seed", type=int, help="seed of every stage (default 0)")
    pr.add_argument("--seeds", type=int, nargs="+", metavar="S",
                    help="run several seeds into <out>/<preset>-s<S> and aggregate mean and std into <out>/<preset>-report")
    pr.add_argument("--config", help="YAML file of RunConfig fields, e.g. configs/smoke.yaml")
    pr.add_argument("--device", help="where pretraining, refinement and evaluation run: cpu (default), cuda, cuda:N "
                                     "or auto (sets pretrain.device and refine.device)")
    pr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a field, e.g. refine.epochs=4 or gate.sigma=0.5")
    pr.add_argument("--force", action="append", metavar="STAGE", help="redo STAGE and every later stage (repeatable)")
    pr.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    pr.set_defaults(func=cmd_run)

    prep = sub.add_parser("report", help="aggregate finished runs (seeds) into mean and std tables")
    prep.add_argument("runs", nargs="+", help="run folders of r2se run")
    prep.add_argument("--out", default="runs/report", help="output folder (default runs/report)")
    prep.set_defaults(func=cmd_report)

    pcl = sub.add_parser("closedloop", help="closed-loop routes by ability: DS, SR, RC, IS, per-ability success",
                         description="Drives 5 abilities x N routes (test-split episodes of the benchmark seed, or "
                                     "val-split ones with --split val) with each planner replanning at 2 Hz in "
                                     "reactive traffic; writes per_route.csv and summary.json. See "
                                     "r2se.closedloop.routes for the metrics and constants.")
    pcl.add_argument("--checkpoint", action="append", metavar="[NAME=]PATH", help="a learned planner (repeatable)")
    pcl.add_argument("--planners", nargs="*", default=["constant_velocity", "expert", "oracle"],
                     help="rule-based planners: constant_velocity, expert (IDM/MOBIL, drives itself), oracle (the "
                          "expert's own next 4 s replanned at 2 Hz through the tracker: what the loop costs), "
                          "pdm_closed (through the same tracker as the learned ones), or a planner class as "
                          "module:Class (built as Class(vocabulary of data/default), untrained)")
    pcl.add_argument("--run", help="an r2se run folder: adds its ego_mlp, generalist and r2se (ID0, gated) planners, "
                                   "r2se_online once r2se refine --online has run, ft_margin (the fine-tuned specialist behind "
                                   "its margin) and, named in --run-planners, pick (r2se or ft_margin, as the run picked "
                                   "them on its held-out sample) with the finetune stage, specialist and "
                                   "specialist_online (ID4: the ensemble always on, no gate)")
    pcl.add_argument("--run-planners", nargs="+", metavar="NAME",
                     help="with --run: only these of its planners (ego_mlp, generalist, r2se, r2se_online, ft_margin, "
                          "pick, specialist, specialist_online)")
    pcl.add_argument("--preset", default="default", choices=["smoke", "default", "long"],
                     help="routes per ability and route length: smoke 1 x 8 s, default 20 x 20 s, long 20 x 60 s")
    pcl.add_argument("--routes-per-ability", type=int, help="override the preset's routes per ability")
    pcl.add_argument("--duration", type=float, help="override the preset's route length [s]")
    pcl.add_argument("--seed", type=int, default=0, help="benchmark seed whose episodes give the routes")
    pcl.add_argument("--split", choices=("test", "val"), default="test",
                     help="whose episodes give the routes: test (default; what results are reported on) or val "
                          "(other episodes of the same abilities, to choose a setting on before test is driven)")
    pcl.add_argument("--out", help="results folder (default runs/closedloop)")
    pcl.add_argument("--workers", type=int, help="processes (default: one per core)")
    pcl.add_argument("--device", help="where the learned planners plan: cpu (default), cuda, cuda:N or auto (each "
                                      "worker moves its copy there; with a GPU, 1-4 workers share it)")
    pcl.add_argument("--fresh", action="store_true",
                     help="drive every route again (default: routes already in <out>/journal.jsonl for the same "
                          "planner weights and code are reused, so a killed run resumes)")
    pcl.add_argument("--gif", action="store_true",
                     help="with the image strips, an animated GIF per ability and planner (one frame per replan)")
    pcl.add_argument("--pictures", action="store_true", help="an image strip per ability and planner (first route)")
    pcl.add_argument("--picture-routes", nargs="+", metavar="ROUTE",
                     help="image strips of these routes for every planner (names as in per_route.csv, e.g. merging_003)")
    pcl.add_argument("--picture-failures", metavar="PLANNER",
                     help="image strips of every route PLANNER did not succeed on (beside the expert's)")
    pcl.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    pcl.set_defaults(func=cmd_closedloop)

    pon = sub.add_parser("refine", help="online hard cases: closed-loop failures on training routes -> refinement",
                         description="Drives the run's generalist in closed loop on training routes, buffers the "
                                     "windows before each failure (imitation target: the PDM-Closed fallback) and "
                                     "refines the gated ensemble (gate.ensemble, ID4 by default) on the RL set plus "
                                     "these cases.")
    pon.add_argument("--online", action="store_true", required=True,
                     help="required: refine from closed-loop failures (the only refinement mode of this command)")
    pon.add_argument("--run", required=True, help="a finished r2se run folder")
    pon.add_argument("--routes-per-ability", type=int, default=4)
    pon.add_argument("--online-share", type=float, metavar="S",
                     help="repeat each online case so that the online cases make up this fraction of the RL index "
                          "(default: each once, about 3 %% of it)")
    pon.add_argument("--recovery", type=int, default=0, metavar="N",
                     help="execute with recovery: after a failure the PDM-Closed fallback drives from 2 s before it to "
                          "2 s after it and the generalist drives on, at most N times per route, so that a route gives "
                          "its later failures too (default 0: each route's first failure only)")
    pon.add_argument("--online-objective", choices=["dense", "target"], default="dense",
                     help="the online cases' RL term: dense (the refinement's own, weighted by the policy) or target "
                          "(cross-entropy to the KL-regularised optimum at refine.tau: reaches rare good plans)")
    pon.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    pon.set_defaults(func=cmd_refine)

    pc = sub.add_parser("carla", help="CARLA adapter: Bench2Drive route files, the leaderboard agent, a dry run",
                        description="Bench2Drive / leaderboard-2.0 support. `routes FILE` lists a route file with "
                                    "each route's Bench2Drive ability; `agent` prints the agent file to pass to the "
                                    "leaderboard's --agent; `check CONFIG` loads an agent config and drives its planner "
                                    "through the adapter on a synthetic road (no server needed).")
    csub = pc.add_subparsers(dest="carla_command", metavar="CARLA_COMMAND")
    csub.required = True
    pr = csub.add_parser("routes", help="list a route XML file with the Bench2Drive ability of each route")
    pr.add_argument("file")
    pr.add_argument("--json", action="store_true")
    csub.add_parser("agent", help="print the path of the leaderboard agent file (for --agent)")
    pres = csub.add_parser("results", help="Bench2Drive's DS, SR and ability success from a leaderboard results file")
    pres.add_argument("file", help="the evaluator's --checkpoint JSON")
    pres.add_argument("--routes", required=True, help="the route XML file it ran")
    pres.add_argument("--name", default="agent", help="the planner's name in summary.json")
    pres.add_argument("--out", help="write per_route.csv and summary.json here")
    pch = csub.add_parser("check", help="load an agent config and dry-run its planner through the adapter")
    pch.add_argument("config", help="agent YAML: run + planner, or checkpoint (see docs/closedloop.md)")
    pc.set_defaults(func=cmd_carla)

    pn = sub.add_parser("navsim", help="NAVSIM files: convert logs and maps, write a submission pickle, score one",
                        description="Files NAVSIM users submit and read, without navsim installed. `convert` turns "
                                    "NAVSIM logs + nuPlan maps, or v1.1 metric caches, into r2se scenes; `submission` writes "
                                    "the leaderboard pickle (team fields + token -> Trajectory) of a planner on a "
                                    "benchmark split; `score` reads a submission pickle (restricted: it runs no code) "
                                    "and writes the per-token CSV that navsim's run_pdm_score writes.")
    nsub = pn.add_subparsers(dest="navsim_command", metavar="NAVSIM_COMMAND")
    nsub.required = True
    ps_ = nsub.add_parser("submission", help="write a NAVSIM submission pickle of a planner on a split")
    ps_.add_argument("--out", required=True, help="the .pkl to write")
    ps_.add_argument("--planner", help="a baseline: constant_velocity, expert, pdm_closed")
    ps_.add_argument("--checkpoint", metavar="[NAME=]PATH", help="a learned planner from r2se pretrain")
    for flag, what in (("--team-name", "team name"), ("--authors", "authors"), ("--email", "contact e-mail"),
                       ("--institution", "institution"), ("--country", "country / region")):
        ps_.add_argument(flag, required=True, help=f"the submission's {what} (NAVSIM requires it)")
    pcv = nsub.add_parser("convert", help="NAVSIM log pickles + nuPlan maps -> r2se scenes (a benchmark split)",
                          description="Reads navsim_logs/<split>/*.pkl (restricted unpickler: runs no code) and the "
                                      "nuPlan map GeoPackages, cuts scenes as navsim's SceneFilter does and writes "
                                      "r2se.scene/1: into a benchmark folder's split (--split; then r2se evaluate "
                                      "--data OUT and r2se run --set data=OUT read it), or one .r2sb shard, or a "
                                      "folder of JSON scenes. See docs/navsim.md.")
    pcv.add_argument("--logs", help="a folder of NAVSIM log pickles (navsim_logs/<split>)")
    pcv.add_argument("--maps", help="the nuPlan maps folder (NUPLAN_MAPS_ROOT/nuplan-maps-v1.0), with --logs")
    pcv.add_argument("--metric-cache", metavar="DIR", help="instead of --logs/--maps: a NAVSIM v1.1 metric cache "
                                                            "(<log>/<type>/<token>/metric_cache.pkl; read without "
                                                            "running code)")
    pcv.add_argument("--out", required=True, help="benchmark folder (with --split), OUT.r2sb, or a folder for JSON")
    pcv.add_argument("--split", choices=["train", "val", "test"], help="write this split of the benchmark folder --out")
    pcv.add_argument("--scene-filter", metavar="YAML", help="a navsim scene-filter YAML (navtest.yaml, navtrain.yaml: "
                                                             "frames, log names, tokens); overrides the next four")
    pcv.add_argument("--history", type=int, default=4, help="history frames incl. the current one (default 4)")
    pcv.add_argument("--future", type=int, default=10, help="future frames at 0.5 s (default 10: 5 s, as navsim)")
    pcv.add_argument("--frame-interval", type=int, help="frames between scene starts (default: history + future)")
    pcv.add_argument("--max-scenes", type=int, help="stop after this many scenes")
    pcv.add_argument("--radius", type=float, default=100.0, help="map crop radius around the ego path [m] (default 100)")
    pcv.add_argument("--no-progress", action="store_true", help="no progress bar")
    psc = nsub.add_parser("score", help="score a NAVSIM submission pickle; write navsim's per-token CSV")
    psc.add_argument("submission", help="a submission .pkl (from navsim or r2se navsim submission)")
    psc.add_argument("--out", help="the CSV to write (default runs/navsim/<name>.csv)")
    for q in (ps_, psc):
        q.add_argument("--data", help="benchmark folder (default data/default)")
        q.add_argument("--split", default="test", choices=["train", "val", "test"], help="benchmark split (default test)")
        q.add_argument("--workers", type=int, help="processes (default: one per core)")
    pn.set_defaults(func=cmd_navsim)

    px = sub.add_parser("experiments", help="the paper's comparison and ablations over seeds (resumable)",
                        description="For each seed: r2se run (stages that are done are skipped), then the refinement "
                                    "baselines (full fine-tuning with imitation and with RL, EWC, a dynamic network) "
                                    "and the ablations (eps, adapter rank, K; sigma from the run's report) on the "
                                    "run's RL set, scored on test from the score cache. Writes "
                                    "RUNS/<preset>-s<seed>/experiments/ and RUNS/experiments/experiments.md "
                                    "(mean +- std over seeds). Every finished row is kept: a rerun resumes.")
    px.add_argument("--preset", default="default", choices=["smoke", "default", "large"],
                    help="benchmark preset (default: default)")
    px.add_argument("--seeds", type=int, nargs="+", default=[0], help="run seeds (default: 0)")
    px.add_argument("--runs", default="runs", help="folder of the runs (default runs/)")
    px.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a run config field (repeatable)")
    px.add_argument("--only", choices=["baselines", "ablations"], help="only one half")
    px.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    px.set_defaults(func=cmd_experiments)

    pk = sub.add_parser("check", help="run the planner contract checker on baselines or checkpoints")
    pk.add_argument("planners", nargs="+", help="constant_velocity | expert | pdm_closed | PATH.safetensors | "
                                                "module:Class (a planner class, built as Class(vocabulary))")
    pk.add_argument("--data", help="benchmark folder (default data/default)")
    pk.add_argument("--split", default="val", choices=["train", "val", "test"],
                    help="split whose scenes feed the checker (default val)")
    pk.add_argument("--batch", type=int, default=8, help="scenes in the checked batch (default 8)")
    pk.set_defaults(func=cmd_check)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: stop at once, leave only complete files (every write is atomic)."""


def _on_sigterm(signum, frame):  # noqa: ARG001
    raise _Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. Never a traceback: bad input is one line naming the file, the field and the fix
    (exit 2); a failure of the machine (disk full, permissions) or of r2se itself is one line too
    (exit 1; ``--verbose`` adds the traceback); Ctrl-C / SIGTERM exit 130 / 143 and a rerun resumes."""
    import errno
    import signal

    from r2se import parallel
    from r2se.config import ConfigError
    from r2se.data.scene import SceneFormatError
    from r2se.planner.checkpoint import CheckpointError
    from r2se.sim.rollout import PlanError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (e.g. called from a test's worker thread)
        previous = None
    from tqdm.contrib.logging import logging_redirect_tqdm

    try:
        if args.ray_address and (args.engine or parallel.engine_choice()[0]) != "ray":
            raise ConfigError("--ray-address is only used with --engine ray")
        parallel.configure(args.engine, args.ray_address)
        with logging_redirect_tqdm():  # log lines go above the progress bars, not glued onto them
            return int(args.func(args))
    except (BadInput, SceneFormatError, ConfigError, PlanError, CheckpointError) as exc:
        print(f"r2se: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return EXIT_BAD_INPUT
    except _Terminated:
        print("r2se: terminated (SIGTERM); every file written is complete, rerun the command to resume",
              file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("r2se: interrupted; every file written is complete, rerun the command to resume", file=sys.stderr)
        return 130
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        fix = {errno.ENOSPC: "free disk space (or point --out elsewhere) and rerun; finished work is kept",
               errno.EACCES: "choose a folder you can write to (--out) or fix its permissions",
               errno.EROFS: "the file system is read-only: choose another --out",
               errno.ENOENT: "check the path"}.get(exc.errno, "check the path and rerun")
        print(f"r2se: error: {where}{' '.join(str(exc.strerror or exc).split())}; {fix}", file=sys.stderr)
        if args.verbose:
            import traceback

            traceback.print_exc()
        return EXIT_BAD_INPUT if exc.errno in (errno.EACCES, errno.EROFS, errno.ENOENT, errno.EISDIR,
                                               errno.ENOTDIR) else EXIT_ERROR
    except MemoryError:
        print("r2se: error: out of memory; use fewer --workers or a smaller batch", file=sys.stderr)
        return EXIT_ERROR
    except parallel.WorkerDied as exc:
        print(f"r2se: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:  # a bug of r2se: one line, the traceback on request
        print(f"r2se: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:500]} (rerun with --verbose for the "
              "traceback, and please report it)", file=sys.stderr)
        if args.verbose:
            import traceback

            traceback.print_exc()
        return EXIT_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
