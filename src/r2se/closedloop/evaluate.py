"""Closed-loop evaluation over ability routes: per-route rows, per-planner summary (DS, SR, RC, IS).

Every (route, planner) pair is one task; tasks run in forked worker processes. The expert row is
the IDM/MOBIL expert driving the same situation (its own log is the reference path of RC).
"""

from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from r2se.bench.scenes import HISTORY_FRAMES, RoadGeometry
from r2se.bench.episode import EpisodeLog
from r2se.closedloop.routes import (ABILITIES, TIME_BUDGET_FACTOR, Route, collision_events, expert_log, route_metrics,
                                    routes, setup_for, start_for)
from r2se.closedloop.runner import ClosedLoopConfig, run_closed_loop
from r2se.data.io import atomic_write_bytes

log = logging.getLogger("r2se.closedloop")


def oracle_planner(expert: EpisodeLog) -> Callable:
    """The expert's own future as a planner: at each replan, the expert's next 4 s (8 rear-axle
    poses every 0.5 s) from the point of its path nearest to the ego, in the ego's frame. Driven
    through the same tracker and metrics, it measures what the loop itself costs (the oracle row)."""
    from r2se.bench.episode import EGO_REAR_AXLE_TO_CENTER
    from r2se.closedloop.runner import route_progress
    from r2se.data.geometry import absolute_to_relative

    h = expert.ego[:, 2]
    rear = np.stack([expert.ego[:, 0] - EGO_REAR_AXLE_TO_CENTER * np.cos(h),
                     expert.ego[:, 1] - EGO_REAR_AXLE_TO_CENTER * np.sin(h), h], axis=1)  # [F, 3]
    state = {"k": HISTORY_FRAMES}

    def plan(scene) -> np.ndarray:
        e = scene.ego
        i = e.index_t0
        origin = np.array([e.x[i], e.y[i], e.heading[i]])
        state["k"] = route_progress(rear[:, :2], origin[:2], state["k"])
        idx = np.minimum(state["k"] + 5 * np.arange(1, 9), len(rear) - 1)
        return absolute_to_relative(origin, rear[idx])

    return plan


def run_route(task: tuple[Route, str]) -> dict:
    route, name = task
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    expert = expert_log(route)
    failures, reason = 0, ""
    if name == "expert":
        log, replans = expert, 0
    else:
        from r2se.parallel import shared

        planner = oracle_planner(expert) if name == "oracle" else shared()["planners"][name]
        cfg = ClosedLoopConfig(duration_s=route.duration_s * TIME_BUDGET_FACTOR)
        res = run_closed_loop(route.family, route.seed, planner, cfg, setup=setup_for(route), route_log=expert,
                              start=start_for(route))
        log, replans = res.log, res.replans
        failures, reason = res.planner_failures, res.failure_reason
    on_map = RoadGeometry(log).on_map(log.ego[HISTORY_FRAMES:, :2])
    expert_on_map = RoadGeometry(expert).on_map(expert.ego[HISTORY_FRAMES:, :2])
    m = route_metrics(log, expert, HISTORY_FRAMES, on_map, collision_events(log, HISTORY_FRAMES), expert_on_map)
    return {"route": route.name, "ability": route.ability, "family": route.family, "seed": route.seed,
            "planner": name, "replans": replans, **m, "planner_failures": failures, "failure_reason": reason}


PRESETS = {"smoke": {"per_ability": 1, "duration_s": 8.0},  # 5 routes: a quick look
           "default": {"per_ability": 20, "duration_s": 20.0},  # 100 routes, the README's table
           "long": {"per_ability": 20, "duration_s": 60.0}}  # 100 routes of up to 60 s (maps that end stop earlier)


def _task_key(route: Route, name: str, planner_keys: dict[str, str]) -> str:
    return json.dumps([route.name, route.seed, route.duration_s, name, planner_keys.get(name, name)])


def read_journal(path: Path) -> dict[str, dict]:
    """{task key: row} of a journal; a torn last line (a run killed while writing it) is skipped."""
    done: dict[str, dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
                done[rec["key"]] = rec["row"]
            except (ValueError, KeyError, TypeError):
                continue
    return done


def evaluate_closed_loop(planners: dict[str, Callable], per_ability: int = 20, seed: int = 0,
                         workers: int | None = None, progress: bool = True, duration_s: float = 20.0,
                         journal: str | Path | None = None, planner_keys: dict[str, str] | None = None,
                         split: str = "test") -> list[dict]:
    """Rows for every route and planner (``expert`` and ``oracle`` are built in: name them in
    ``planners`` with None). ``split``: whose episode seeds give the routes, ``test`` (what results are
    reported on) or ``val`` (routes to choose a setting on; the same abilities, other episodes).

    With ``journal`` (a JSON-lines file) every finished route is appended to it as it arrives, and
    routes already there (same route, length, planner name and ``planner_keys[name]``, e.g. a hash
    of its weights) are not driven again: a killed evaluation resumes where it stopped."""
    from r2se.parallel import run_tasks

    keys = planner_keys or {}
    live = {k: v for k, v in planners.items() if v is not None}  # handed to the workers (r2se.parallel.shared)
    # the rules of a route (budget, metrics) are part of its key: a journal of older rules is not reused
    keys = {**{n: f"{keys.get(n, n)}|rules{RULES_VERSION}" for n in planners}}
    tasks = [(r, n) for r in routes(per_ability, seed, duration_s, split=split) for n in planners]
    done = read_journal(Path(journal)) if journal else {}
    todo = [t for t in tasks if _task_key(*t, keys) not in done]
    rows = [done[_task_key(*t, keys)] for t in tasks if _task_key(*t, keys) in done]
    if rows:
        log.info("closed loop: %d of %d route runs reused from the journal %s; %d to drive", len(rows), len(tasks),
                 journal, len(todo))
    fh = None
    if journal:
        Path(journal).parent.mkdir(parents=True, exist_ok=True)
        fh = open(journal, "a")

    def record(row: dict) -> None:
        if fh is not None:
            route = next(r for r, n in todo if r.name == row["route"] and n == row["planner"])
            fh.write(json.dumps({"key": _task_key(route, row["planner"], keys), "row": row}) + "\n")
            fh.flush()

    try:
        rows += run_tasks(run_route, todo, workers, desc="closed loop", progress=progress, on_result=record,
                          unit="route", shared={"planners": live})
    finally:
        if fh is not None:
            fh.close()
    order = {n: i for i, n in enumerate(planners)}
    return sorted(rows, key=lambda r: (r["route"], order[r["planner"]]))


RULES_VERSION = 3  # closed-loop rules: 2 = Bench2Drive penalties per infraction, time budget, tracker at pi/3;
# 3 = the budget holds on the maps whose road ends too (merge, intersection)


def summarize(rows: list[dict]) -> dict:
    out: dict = {}
    for name in dict.fromkeys(r["planner"] for r in rows):
        rs = [r for r in rows if r["planner"] == name]
        d = {"DS": float(np.mean([r["DS"] for r in rs])), "SR": float(np.mean([r["success"] for r in rs])),
             "RC": float(np.mean([r["RC"] for r in rs])), "IS": float(np.mean([r["IS"] for r in rs])),
             "collision_rate": float(np.mean([r["collisions"] > 0 for r in rs])),
             "off_road_rate": float(np.mean([r["off_road_frames"] > 0 for r in rs])),
             "efficiency": float(np.mean([r["efficiency"] for r in rs])),
             "comfort": float(np.mean([r["comfort"] for r in rs])), "routes": len(rs)}
        d["ability_success"] = {a: float(np.mean([r["success"] for r in rs if r["ability"] == a]))
                                for a in ABILITIES if any(r["ability"] == a for r in rs)}
        d["ability_DS"] = {a: float(np.mean([r["DS"] for r in rs if r["ability"] == a]))
                           for a in ABILITIES if any(r["ability"] == a for r in rs)}
        out[name] = d
    return out


def write(rows: list[dict], summary: dict, out: str | Path) -> None:
    out = Path(out)
    buf = io.StringIO()
    fields = list(dict.fromkeys(k for r in rows for k in r))  # rows journalled by older versions lack new columns
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(out / "per_route.csv", buf.getvalue().encode())
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())


def format_table(summary: dict) -> str:
    """DS, SR, RC, IS and the success rate per ability (all x100), one row per planner."""
    w = max([20] + [len(n) + 2 for n in summary])
    cols = [max(len(a) + 2, 9) for a in ABILITIES]
    head = f"{'planner':<{w}}{'DS':>7}{'SR':>7}{'RC':>7}{'IS':>7}" + "".join(f"{a:>{c}}" for a, c in zip(ABILITIES, cols))
    lines = [" " * (w + 28) + "success rate per ability (%)".center(sum(cols)), head, "-" * len(head)]
    for n, d in summary.items():
        lines.append(f"{n:<{w}}{100 * d['DS']:7.1f}{100 * d['SR']:7.1f}{100 * d['RC']:7.1f}{100 * d['IS']:7.1f}"
                     + "".join(f"{100 * d['ability_success'].get(a, float('nan')):{c}.1f}"
                               for a, c in zip(ABILITIES, cols)))
    lines.append("DS driving score, SR success rate, RC route completion, IS infraction score (Bench2Drive's rules)")
    return "\n".join(lines)


def draw_examples(planners: dict[str, Callable], out: str | Path, seed: int = 0, gifs: bool = False,
                  duration_s: float = 20.0, route_list: list[Route] | None = None,
                  progress: bool = False, split: str = "test") -> list[Path]:
    """An image strip per route and planner in ``out`` (``<planner>_<route>.png``), with ``gifs``
    an animated GIF of each too. Routes: ``route_list`` (see ``pick_routes``), by default the
    first route of each ability. Planners named with None are the built-ins (expert, oracle)."""
    from tqdm import tqdm

    from r2se.closedloop.show import gif, strip

    paths = []
    if route_list is None:
        route_list = list({r.ability: r for r in reversed(routes(1, seed, duration_s, split=split))}.values())[::-1]
    bar = tqdm(total=len(route_list) * len(planners), desc="pictures" + (" and GIFs" if gifs else ""),
               unit="drive", disable=not progress)
    for route in route_list:
        expert = expert_log(route)
        for name, fn in planners.items():
            bar.set_postfix_str(f"{name} {route.name}")
            plans = None
            if fn is None and name != "oracle":
                log = expert
            else:
                fn = oracle_planner(expert) if fn is None else fn
                res = run_closed_loop(route.family, route.seed, fn,
                                      ClosedLoopConfig(duration_s=route.duration_s * TIME_BUDGET_FACTOR),
                                      setup=setup_for(route), route_log=expert, start=start_for(route))
                log, plans = res.log, res.plans
            title, route_xy = f"{name}: {route.name} ({route.family})", expert.ego[HISTORY_FRAMES:, :2]
            paths.append(strip(log, Path(out) / f"{name}_{route.name}.png", title=title, plans=plans, route_xy=route_xy))
            if gifs:
                paths.append(gif(log, Path(out) / f"{name}_{route.name}.gif", title=title, plans=plans,
                                 route_xy=route_xy))
            bar.update(1)
    bar.close()
    return paths


def pick_routes(names: list[str] | None, failures_of: str | None, rows: list[dict], per_ability: int, seed: int,
                duration_s: float, split: str = "test") -> list[Route]:
    """The routes to draw: those named (``merging_003``), and every route ``failures_of`` did not
    succeed on in ``rows``. ValueError naming what is unknown."""
    by_name = {r.name: r for r in routes(per_ability, seed, duration_s, split=split)}
    picked: dict[str, Route] = {}
    for n in names or []:
        if n not in by_name:
            raise ValueError(f"unknown route {n!r}; routes are <ability>_<index>, e.g. {next(iter(by_name))} "
                             f"(abilities: {', '.join(ABILITIES)}; {per_ability} per ability)")
        picked[n] = by_name[n]
    if failures_of is not None:
        mine = [r for r in rows if r["planner"] == failures_of]
        if not mine:
            raise ValueError(f"--picture-failures {failures_of!r}: no such planner in this run "
                             f"({', '.join(dict.fromkeys(r['planner'] for r in rows))})")
        for r in mine:
            if not r["success"]:
                picked[r["route"]] = by_name[r["route"]]
    return list(picked.values())
