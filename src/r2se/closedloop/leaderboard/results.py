"""Bench2Drive's numbers from a leaderboard results file (``--checkpoint`` JSON of the evaluator).

The evaluator writes ``{"_checkpoint": {"records": [...]}}``; a record has ``route_id``
("RouteScenario_<id>_rep<k>"), ``status``, ``scores`` (``score_route`` = route completion in %,
``score_penalty`` = infraction multiplier, ``score_composed`` = driving score in %) and
``infractions`` (lists per kind). Bench2Drive's rules, as its ``tools/ability_benchmark.py``
applies them:

* DS = mean ``score_composed`` over the routes of the route file (a route without a record is a
  crashed route and scores 0); RC = mean ``score_route``; IS = mean ``score_penalty``;
* success: status "Completed" or "Perfect" and no infraction other than ``min_speed_infractions``;
* ability success: the share of successful routes among those whose first scenario counts for the
  ability. Traffic_Signs in Bench2Drive also credits a junction route whose ego got past the
  junction (from the CARLA map) without a red-light or stop infraction; without the map this counts
  only routes completed in full without those two infractions, a lower bound (``traffic_signs_bound``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from r2se.closedloop.leaderboard.routes import ABILITY_SCENARIOS, BENCH2DRIVE_ABILITIES, CarlaRoute

SUCCESS_STATUS = ("Completed", "Perfect")
IGNORED_INFRACTIONS = ("min_speed_infractions",)


class ResultsFileError(ValueError):
    pass


def read_records(path: str | Path) -> dict[str, dict]:
    """{route id: record} of a leaderboard results file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsFileError(f"{path}: no such results file") from None
    except json.JSONDecodeError as exc:
        raise ResultsFileError(f"{path}: not JSON ({exc})") from None
    try:
        records = data["_checkpoint"]["records"]
    except (KeyError, TypeError):
        raise ResultsFileError(f"{path}: field '_checkpoint.records' is missing; pass the evaluator's --checkpoint "
                               f"output") from None
    out = {}
    for k, r in enumerate(records):
        try:
            rid = str(r["route_id"]).split("_")[1]
            _ = float(r["scores"]["score_route"]), float(r["scores"]["score_penalty"]), float(r["scores"]["score_composed"])
            _ = r["status"], dict(r["infractions"])
        except (KeyError, IndexError, TypeError, ValueError):
            raise ResultsFileError(f"{path}: records[{k}]: needs route_id 'RouteScenario_<id>_rep<k>', status, "
                                   f"scores.score_route/score_penalty/score_composed and infractions") from None
        out[rid] = r
    return out


def route_success(record: dict) -> bool:
    if record["status"] not in SUCCESS_STATUS:
        return False
    return not any(len(v) for k, v in record["infractions"].items() if k not in IGNORED_INFRACTIONS)


def summarize_results(routes: list[CarlaRoute], records: dict[str, dict]) -> tuple[list[dict], dict]:
    """Per-route rows and the summary (the keys of ``r2se closedloop``'s summary, Bench2Drive's abilities)."""
    rows = []
    for r in routes:
        rec = records.get(r.id)
        first = r.scenarios[0].type if r.scenarios else ""
        if rec is None:
            rows.append({"route": r.id, "town": r.town, "scenario": first, "status": "no record (crashed)", "RC": 0.0,
                         "IS": 0.0, "DS": 0.0, "success": False, "signs_ok": False})
            continue
        sc = rec["scores"]
        inf = rec["infractions"]
        ok = route_success(rec)
        signs = float(sc["score_route"]) >= 100.0 and not inf.get("red_light") and not inf.get("stop_infraction")
        rows.append({"route": r.id, "town": r.town, "scenario": first, "status": rec["status"],
                     "RC": float(sc["score_route"]) / 100, "IS": float(sc["score_penalty"]),
                     "DS": float(sc["score_composed"]) / 100, "success": ok, "signs_ok": bool(signs)})
    by_id = {row["route"]: row for row in rows}
    ability = {}
    for a in BENCH2DRIVE_ABILITIES:
        members = [r for r in routes if r.scenarios and r.scenarios[0].type in ABILITY_SCENARIOS[a]]
        if not members:
            continue
        key = "signs_ok" if a == "Traffic_Signs" else "success"
        ability[a] = float(np.mean([by_id[r.id][key] for r in members]))
    summary = {"DS": float(np.mean([x["DS"] for x in rows])), "SR": float(np.mean([x["success"] for x in rows])),
               "RC": float(np.mean([x["RC"] for x in rows])), "IS": float(np.mean([x["IS"] for x in rows])),
               "routes": len(rows), "records": sum(r.id in records for r in routes),
               "ability_success": ability, "traffic_signs_bound": "lower (no CARLA map: full completion only)"}
    return rows, summary
