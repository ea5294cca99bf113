"""Online hard cases: failures of closed-loop runs on *training* routes, buffered for refinement.

For each training route the planner drives in closed loop; a route fails on a collision, on
leaving the map. Its hard case is the clip of windows just before the failure
(1.0, 1.5 and 2.0 s before it), cut from the closed-loop log itself, so the agents' futures are
what the reactive traffic really did. The imitation target of these scenes is the rule-based
fallback's plan (PDM-Closed, computed on the scene), not the failing ego's own future: the
paper's CARLA variant buffers hard cases with a rule-based fallback in the same way.
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import Callable

import numpy as np

from r2se.bench.scenes import FUTURE_FRAMES, HISTORY_FRAMES, RoadGeometry, window_scene
from r2se.closedloop.routes import Route, collision_events, expert_log, route_metrics, routes, setup_for, start_for
from r2se.closedloop.runner import ClosedLoopConfig, padded, run_closed_loop, with_route_lanes
from r2se.data.scene import Scene

CLIP_BEFORE_FAILURE_FRAMES = (10, 15, 20)  # windows 1.0, 1.5, 2.0 s before the failure
RECOVERY_BEFORE_FRAMES = 20  # with recovery the fallback takes over 2.0 s before a failure ...
RECOVERY_AFTER_FRAMES = 20  # ... and hands back 2.0 s after it
ONLINE_OBJECTIVES = ("dense", "target")  # the online cases' RL term (refine_online)


def training_routes(per_ability: int, seed: int = 0, duration_s: float = 20.0) -> list[Route]:
    """Routes on training-split episodes (for collecting hard cases; never the test routes)."""
    return routes(per_ability, seed, duration_s, split="train", first_episode=900)


def failure_frame(result, expert, after: int = 0) -> int | None:
    """Frame (of the log) of the first failure of a closed-loop result at or after frame ``after``: a
    collision, leaving the map before the route is complete, as ``route_metrics`` counts it, or None."""
    log = result.log
    cands = []
    crashed = np.flatnonzero(log.ego_crashed[HISTORY_FRAMES:]) + HISTORY_FRAMES
    crashed = crashed[crashed >= after]
    if len(crashed):
        cands.append(int(crashed[0]))
    on = RoadGeometry(log).on_map(log.ego[HISTORY_FRAMES:, :2])
    expert_on = RoadGeometry(expert).on_map(expert.ego[HISTORY_FRAMES:, :2])
    m = route_metrics(log, expert, HISTORY_FRAMES, on, collision_events(log, HISTORY_FRAMES), expert_on)
    off = np.flatnonzero(~on[: m["frames"]]) + HISTORY_FRAMES  # off the map within the frames that count
    off = off[off >= after]
    if len(off):
        cands.append(int(off[0]))
    if result.off_map_frame is not None and result.off_map_frame >= after and m["RC"] < 0.99:
        cands.append(int(result.off_map_frame))  # stopped off the map before the route's end
    return min(cands) if cands else None


def recovery_takeover(windows: list[tuple[int, int]], fallback: Callable[[Scene], np.ndarray]):
    """frame -> ``fallback`` inside one of ``windows`` ([start, end) frames of the log), else None."""
    def takeover(f: int):
        return fallback if any(a <= f < b for a, b in windows) else None
    return takeover


def collect(planner: Callable[[Scene], np.ndarray], per_ability: int = 4, seed: int = 0, recovery: int = 0,
            fallback: Callable[[Scene], np.ndarray] | None = None) -> tuple[list[Scene], list[dict]]:
    """(hard-case scenes with PDM-Closed references, one record per route).

    ``recovery`` > 0 executes with recovery, as the paper's Algorithm 1 does for environment cases: after a
    failure the route is driven again with the rule-based ``fallback`` (PDM-Closed by default) in control
    from ``RECOVERY_BEFORE_FRAMES`` before the failure to ``RECOVERY_AFTER_FRAMES`` after it, then the planner
    drives on, so that a route gives its later failures too; at most ``recovery`` takeovers per route. The
    closed loop is deterministic, so each drive repeats the last one up to its new takeover. A route stops
    recovering when the fallback fails inside its own window (no clean state to hand back)."""
    check_recovery(recovery)
    if fallback is None:
        from r2se.eval.baselines import pdm_closed as fallback
    scenes, records = [], []
    for route in training_routes(per_ability, seed):
        expert = expert_log(route)
        rec = {"route": route.name, "family": route.family, "seed": route.seed, "failure_frame": None,
               "failure_frames": [], "scenes": 0}
        windows: list[tuple[int, int]] = []
        after = 0  # failures before this frame are the fallback's business, not the planner's
        while True:
            res = run_closed_loop(route.family, route.seed, planner, ClosedLoopConfig(duration_s=route.duration_s),
                                  setup=setup_for(route), route_log=expert, start=start_for(route),
                                  takeover=recovery_takeover(windows, fallback) if windows else None)
            # the first failure from the last takeover on: inside the takeover the fallback failed too, so there is
            # no clean state to hand back and the route stops recovering
            f_fail = failure_frame(res, expert, after=windows[-1][0] if windows else 0)
            if f_fail is not None and f_fail < after:
                rec["recovery_failed_at"] = f_fail
                break
            if f_fail is None:
                break
            rec["failure_frames"].append(f_fail)
            rec["failure_frame"] = rec["failure_frames"][0]
            log = padded(res.log, FUTURE_FRAMES + 1)
            roads = RoadGeometry(res.log)
            for back in CLIP_BEFORE_FAILURE_FRAMES:
                f0 = f_fail - back
                if f0 < max(HISTORY_FRAMES, after):  # before the closed loop, or while the fallback drove
                    continue
                try:  # the window's route: the expert's lanes from the ego's progress on (as in the closed loop)
                    s = window_scene(with_route_lanes(log, f0, expert), roads, f0, f"online_{route.name}_{route.seed}_{f0:04d}", "online")
                except ValueError:  # no lane near the ego: nothing to learn from here
                    continue
                meta = {**(s.meta or {}), "online": True, "ability": route.ability, "hard": True}
                scenes.append(replace(s, meta=meta))
                rec["scenes"] += 1
            if len(windows) >= recovery or f_fail + RECOVERY_AFTER_FRAMES >= len(res.log.t) - 1:
                break
            windows.append((f_fail - RECOVERY_BEFORE_FRAMES, f_fail + RECOVERY_AFTER_FRAMES))
            after = f_fail + RECOVERY_AFTER_FRAMES
        rec["recoveries"] = len(windows)
        records.append(rec)
    return scenes, records


def calibrate_online(r, fs_all, n_train: int, n_online: int, out) -> dict:
    """The gate's tail model for the online-refined ensemble, fitted as the calibrate stage does,
    on its hard cases (the held-out val hard cases with ``gate.fit_on = "val"``, else the offline
    training hard set) plus the online cases. Writes ``tail_<kind>.json``."""
    from r2se.expansion.gpd import fit_tail
    from r2se.refine.trainer import load_ensemble

    ens = load_ensemble(r.generalist_path, out / r.cfg.gate.ensemble / "adapters.safetensors")[0]
    u_on = r.members_outputs(ens, fs_all.subset(n_train + np.arange(n_online)))["uncertainty"]
    if r.cfg.gate.fit_on == "val":
        hard_val = np.asarray(json.loads((r.out / "calibrate" / "gate.json").read_text())["hard_val_index"])
        u_off = r.members_outputs(ens, r.features("val").subset(hard_val))["uncertainty"]
    else:
        u_off = r.members_outputs(ens, fs_all.subset(np.asarray(r.manifest()["hard_index"])))["uncertainty"]
    u = np.concatenate([u_off, u_on])
    tail = fit_tail(u, r.cfg.gate.tail, r.cfg.gate.u0)
    tail.save(out / f"tail_{r.cfg.gate.tail}.json")
    return {"kind": r.cfg.gate.tail, "n_hard": int(len(u)), "u_hard_mean": float(u.mean())}


def check_recovery(recovery: int) -> None:
    """Raise ValueError unless ``recovery`` (the fallback's takeovers per route) is 0 or more."""
    if recovery < 0:
        raise ValueError(f"recovery {recovery}: give the number of fallback takeovers per route, 0 or more")


def check_online_share(share: float | None) -> None:
    """Raise ValueError unless ``share`` is None or a fraction in [0, 1) (the online cases' share of the RL index)."""
    if share is not None and not 0 <= share < 1:
        raise ValueError(f"online share {share}: give a fraction in [0, 1), e.g. 0.25")


def online_repeats(n_rl: int, n_online: int, share: float | None) -> int:
    """How many times each online case enters the RL index so that the online cases make up ``share`` of it:
    the r with r n_online / (n_rl + r n_online) nearest ``share``, i.e. round(share n_rl / ((1 - share) n_online)),
    at least 1. ``share`` None (the default) or 0: each online case once, beside the n_rl offline scenes."""
    check_online_share(share)
    if share is None or share == 0 or n_online == 0:
        return 1
    return max(1, int(round(share * n_rl / ((1 - share) * n_online))))


def refine_online(run_dir, per_ability: int = 4, progress: bool = True, online_share: float | None = None,
                  recovery: int = 0, objective: str = "dense") -> dict:
    """Collect online hard cases with the run's generalist and refine the gated ensemble (``gate.ensemble``, ID4 by
    default) on RL set + online cases.

    ``online_share`` (a fraction in [0, 1)) repeats each online case ``online_repeats`` times in the RL index, so
    that the few closed-loop failures (about 3 % of the RL set at 4 routes per ability) make up that share of the
    refinement's batches; by default each enters once. ``recovery`` (0 or more): the PDM-Closed fallback's
    takeovers per route after a failure, so that a route gives its later failures too (``collect``). ``objective``:
    the online cases' RL term, ``dense`` (the refinement's own, weighted by the policy) or ``target`` (the
    cross-entropy to the KL-regularised optimum at ``refine.tau``, which reaches the rare good plans the generalist
    all but rules out: ``r2se.refine.grpo.mixed_loss``); the offline RL set keeps the dense term.

    Writes ``<run>/refine_online/<ensemble>/adapters.safetensors``, the gate's tail model fitted for it
    (``tail_<kind>.json``) and ``online_cases.json``."""
    import hashlib
    import json
    from dataclasses import replace
    from pathlib import Path

    from r2se.closedloop.runner import contract_planner
    from r2se.config import from_dict
    from r2se.data.io import atomic_write_bytes
    from r2se.planner.features import FeatureSet, features_of_scenes
    from r2se.planner.imitation import load_planner
    from r2se.refine.trainer import refine
    from r2se.run import VARIANTS, Run, RunConfig
    from r2se.sim.pdms import SUBSCORES
    from r2se.sim.scorer import MetricCache

    check_online_share(online_share)  # before any route is driven
    check_recovery(recovery)
    if objective not in ONLINE_OBJECTIVES:
        raise ValueError(f"online objective {objective!r}: one of {', '.join(ONLINE_OBJECTIVES)}")
    run_dir = Path(run_dir)
    cfg = from_dict(RunConfig, json.loads((run_dir / "refine" / "config.json").read_text()))
    r = Run(cfg, run_dir, progress=progress)
    if r.own_plans:
        from r2se.config import ConfigError

        raise ConfigError(f"{run_dir}: a run of the {cfg.planner} planner; online refinement in closed loop reads the "
                          "vocabulary score cache and is built for vocabulary planners only (docs/diffusion.md)")
    gen, _ = load_planner(r.generalist_path)
    scenes, records = collect(contract_planner(gen), per_ability, cfg.seed, recovery=recovery)
    out = run_dir / "refine_online"
    summary = {"routes": len(records), "failed_routes": sum(x["failure_frame"] is not None for x in records),
               "failures": sum(len(x["failure_frames"]) for x in records), "recovery": recovery,
               "online_scenes": len(scenes), "records": records}
    if scenes:
        fs_on = features_of_scenes(scenes, seed=cfg.pretrain.sensor_seed)
        h = hashlib.sha256()  # the online cases by content: a new collection must not resume old adapters
        for arr in (fs_on.tokens.astype(str), fs_on.ego_status, fs_on.expert, fs_on.bev):
            h.update(np.ascontiguousarray(arr).tobytes())
        fs_on.key = f"online-{h.hexdigest()[:16]}"
        ok = np.isfinite(fs_on.reference).all(axis=(1, 2))
        fs_on.expert[ok] = fs_on.reference[ok]  # imitate the rule-based fallback, not the failing ego
        voc = r.vocab().poses
        sc = np.stack([np.stack([getattr(t, k) for k in SUBSCORES], axis=1)
                       for t in (MetricCache(s).score(voc) for s in scenes)]).astype(np.float32)
        train = r.features("train")
        fs_all = FeatureSet.concat([train, fs_on], key=f"{train.fingerprint}+{fs_on.key}")
        scores_all = np.concatenate([r.train_scores(), sc])
        rl_off = np.asarray(r.manifest()["rl_index"])
        repeats = online_repeats(len(rl_off), len(scenes), online_share)
        rl = np.concatenate([rl_off, np.repeat(len(train) + np.arange(len(scenes)), repeats)])
        summary.update(online_share=online_share, online_repeats=repeats, rl_scenes=int(len(rl)))
        gv = cfg.gate.ensemble  # the gated ensemble's variant, refined on the RL set and the online cases
        summary["objective"] = objective
        refine(replace(cfg.refine, **VARIANTS[gv]), r.generalist_path, fs_all, rl, scores_all, out / gv,
               progress=progress, hard_index=np.asarray(r.manifest()["hard_index"]),  # online cases keep imitating the fallback
               target_index=len(train) + np.arange(len(scenes)) if objective == "target" else None)
        summary["tail"] = calibrate_online(r, fs_all, len(train), len(scenes), out)
    atomic_write_bytes(out / "online_cases.json", json.dumps(summary, indent=2).encode())
    return summary
