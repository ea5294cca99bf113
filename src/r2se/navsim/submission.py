"""The files a NAVSIM user submits and reads: the leaderboard submission pickle and the per-token CSV.

Submission (navsim ``run_create_submission_pickle.py``)::

    {"team_name": str, "authors": str, "email": str, "institution": str, "country / region": str,
     "predictions": [{token: navsim.common.dataclasses.Trajectory}]}

Per-token CSV (navsim ``run_pdm_score.py``, a pandas frame written with its index): one row per token
with ``token, valid`` and the ``PDMResults`` fields in their order, then a row ``average`` (the mean
of every column over the rows that have a value; ``valid`` is True only if every row is).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from r2se.navsim.pickles import ForeignPickleError, Trajectory, TrajectorySampling, dumps, load

TEAM_FIELDS = ("team_name", "authors", "email", "institution", "country / region")
# navsim PDMResults, in its field order, and the r2se sub-score each one is
PDM_RESULTS = (("no_at_fault_collisions", "NC"), ("drivable_area_compliance", "DAC"), ("ego_progress", "EP"),
               ("time_to_collision_within_bound", "TTC"), ("comfort", "C"),
               ("driving_direction_compliance", "DDC"), ("score", "PDMS"))
PLAN_POSES = 8


class SubmissionError(ValueError):
    """A submission that cannot be written or read; the message names the file, the field and the fix."""


def write_submission(path: str | Path, plans: Mapping[str, np.ndarray], team: Mapping[str, str]) -> int:
    """Write ``plans`` ({token: poses [8, 3]}) as a NAVSIM submission pickle (atomic); returns the count."""
    from r2se.data.io import atomic_write_bytes

    missing = [f for f in TEAM_FIELDS if not isinstance(team.get(f), str) or not team.get(f).strip()]
    if missing:
        raise SubmissionError(f"{path}: team fields {missing} are empty; NAVSIM needs every one of {list(TEAM_FIELDS)} "
                              "(--team-name, --authors, --email, --institution, --country)")
    predictions = {}
    for token, poses in plans.items():
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape != (PLAN_POSES, 3) or not np.isfinite(arr).all():
            raise SubmissionError(f"{path}: the plan of {token!r} has shape {list(arr.shape)} or non-finite values; "
                                  f"NAVSIM needs finite poses [{PLAN_POSES}, 3]")
        predictions[str(token)] = Trajectory(arr.astype(np.float32), TrajectorySampling(PLAN_POSES, 4.0, 0.5))
    obj = {**{f: team[f] for f in TEAM_FIELDS}, "predictions": [predictions]}
    atomic_write_bytes(path, dumps(obj))
    return len(predictions)


def read_submission(path: str | Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """(team fields, {token: poses [8, 3] float64}) of a submission pickle, read without running code."""
    try:
        obj = load(path)
    except ForeignPickleError as exc:
        raise SubmissionError(str(exc)) from None
    if not isinstance(obj, dict) or "predictions" not in obj:
        raise SubmissionError(f"{path}: expected a dict with 'predictions' (a NAVSIM submission pickle)")
    preds = obj["predictions"]
    if not isinstance(preds, list) or not preds or not all(isinstance(p, dict) for p in preds):
        raise SubmissionError(f"{path}: field 'predictions': expected a list of {{token: Trajectory}} dicts")
    plans: dict[str, np.ndarray] = {}
    for part in preds:
        for token, traj in part.items():
            if not isinstance(traj, Trajectory) or not isinstance(traj.__dict__.get("poses"), np.ndarray):
                raise SubmissionError(f"{path}: predictions[{token!r}]: expected a navsim Trajectory with poses")
            poses = np.asarray(traj.poses, dtype=np.float64)
            s = traj.__dict__.get("trajectory_sampling")
            interval = getattr(s, "interval_length", 0.5) if s is not None else 0.5
            if poses.shape != (PLAN_POSES, 3) or interval is None or abs(float(interval) - 0.5) > 1e-9:
                raise SubmissionError(f"{path}: predictions[{token!r}]: poses {list(poses.shape)} at {interval} s; "
                                      f"r2se scores NAVSIM v1 plans of {PLAN_POSES} poses at 0.5 s")
            if token in plans:
                raise SubmissionError(f"{path}: token {token!r} appears twice in 'predictions'")
            plans[str(token)] = poses
    return {f: obj.get(f, "") for f in TEAM_FIELDS}, plans


def pdm_rows(rows: list[dict], planner: str) -> list[dict]:
    """navsim per-token rows from r2se evaluation rows of one planner (``valid`` False where the
    planner failed to give a plan: its scores are then empty, as navsim leaves them)."""
    out = []
    for r in rows:
        if r["planner"] != planner:
            continue
        valid = not str(r.get("reason", "")).startswith(("planner_error", "bad_plan_shape", "no_plan"))
        row = {"token": r["token"], "valid": valid}
        for navsim_name, ours in PDM_RESULTS:
            row[navsim_name] = float(r[ours]) if valid else math.nan
        out.append(row)
    return out


def write_pdm_csv(path: str | Path, rows: list[dict]) -> dict:
    """The per-token CSV as navsim's ``run_pdm_score`` writes it (index column, token, valid, PDMResults,
    then the ``average`` row); returns the average row."""
    from r2se.data.io import atomic_write_bytes

    names = [n for n, _ in PDM_RESULTS]
    avg: dict = {"token": "average", "valid": all(r["valid"] for r in rows)}
    for n in names:
        vals = [r[n] for r in rows if not math.isnan(r[n])]
        avg[n] = float(np.mean(vals)) if vals else math.nan
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["", "token", "valid", *names])
    for i, r in enumerate([*rows, avg]):
        w.writerow([i, r["token"], r["valid"], *("" if math.isnan(r[n]) else repr(float(r[n])) for n in names)])
    atomic_write_bytes(path, buf.getvalue().encode())
    return avg
