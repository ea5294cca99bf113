"""The learned planners of a finished ``r2se run`` (for closed loop in the embedded simulator or CARLA)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

ON_REQUEST = ("pick", "specialist", "specialist_online")  # driven only when ``--run-planners`` names them


def run_planners(run_dir: str | Path) -> dict:
    """{name: planner module} for a finished run: ``ego_mlp``, ``generalist`` (the refined planner,
    whatever its class), ``r2se`` (ID0: the
    gated ensemble (``gate.ensemble``, ID4 by default) behind the calibrated tail), once ``r2se refine --online`` has run,
    ``r2se_online``, and with the finetune stage (or once ``benchmarks/heldout_choice.py`` has kept its choice
    on a run without it), ``ft_margin`` (the generalist fine-tuned with the RL objective, behind its preference
    margin: :class:`r2se.expansion.gate.MarginGatedPlanner`) and, with the finetune stage, ``pick`` (``r2se`` or
    ``ft_margin``, as the calibrate stage picked on the held-out sample), and ``specialist`` (ID4: the gated ensemble's
    mean policy always on, no gate) and, after ``r2se refine --online``, ``specialist_online``, for asking what the
    gate does in closed loop. Raises ValueError naming the folder when it is not a finished run."""
    from r2se.adapters.ensemble import Specialist
    from r2se.config import GateConfig, from_dict
    from r2se.expansion.gate import R2SEPlanner
    from r2se.expansion.gpd import TailModel
    from r2se.planner.imitation import load_planner
    from r2se.refine.trainer import load_ensemble

    run = Path(run_dir)
    if not (run / "report" / "done.json").exists():
        raise ValueError(f"{run}: not a finished r2se run (no report/done.json); run `r2se run` first")
    cfg = json.loads((run / "evaluate" / "config.json").read_text())
    gate = from_dict(GateConfig, cfg["gate"])
    chosen = run / "calibrate" / "gate.json"  # sigma (doubt_min, margin_min) as the calibrate stage chose them on val
    if chosen.exists():
        g = json.loads(chosen.read_text())
        gate = replace(gate, sigma=float(g["sigma"]), doubt_min=float(g.get("doubt_min", 0.0)),
                       margin_min=float(g.get("margin_min", 0.0)))
    planner = cfg.get("planner", "generalist")  # the refined planner (a user's module:Class under pretrain/planner)
    folder = planner if planner in ("generalist", "ego_mlp", "diffusion") else "planner"
    gen = run / "pretrain" / folder / "model.safetensors"
    out = {"ego_mlp": load_planner(run / "pretrain" / "ego_mlp" / "model.safetensors")[0],
           "generalist": load_planner(gen)[0]}
    ens, _ = load_ensemble(gen, run / "refine" / gate.ensemble / "adapters.safetensors")  # the gated ensemble
    out["r2se"] = R2SEPlanner(ens, TailModel.load(run / "calibrate" / f"tail_{gate.tail}.json"), gate)
    if not getattr(out["generalist"], "own_plans", False):  # a vocabulary planner: the members' mean policy
        out["specialist"] = Specialist(ens)
    spec = run / "calibrate" / "specialist.json"  # the finetune stage's specialist, its margin and the pick
    ftm = run / "experiments" / "ft_margin_gate.json"  # benchmarks/heldout_choice.py keeps FT M's val choice here
    if spec.exists() and (run / "finetune" / "model.safetensors").exists():
        from r2se.expansion.gate import MarginGatedPlanner

        f = json.loads(spec.read_text())
        try:
            mmin = float("inf") if f["closed"] else float(f["margin_min"])
            ft = load_planner(run / "finetune" / f["weights"])[0].eval()
            out["ft_margin"] = MarginGatedPlanner(out["generalist"], ft, mmin)
            out["pick"] = out["ft_margin"] if f["picked"] == "FT_M" else out["r2se"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{spec}: field 'closed', 'margin_min', 'weights' or 'picked' missing or wrong ({exc}); "
                             f"rerun `r2se run --out {run} --force calibrate`") from None
    elif ftm.exists():
        from r2se.expansion.gate import MarginGatedPlanner
        from r2se.refine.baselines import finetune_origin

        f = json.loads(ftm.read_text())
        try:
            spec, meta = load_planner(ftm.parent / "baseline_ft_rl" / f["weights"])
            mmin = float("inf") if f.get("closed") else float(f["margin_min"])  # val closed the gate: never plays
            out["ft_margin"] = MarginGatedPlanner(out["generalist"], spec.eval(), mmin)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{ftm}: field 'weights' or 'margin_min' missing or wrong ({exc}); rerun "
                             "benchmarks/heldout_choice.py on this run") from None
        origin = meta.get("finetuned", {}).get("from")  # None: kept before origins were recorded (2026-12-23)
        if origin is not None and origin != finetune_origin(gen, json.loads((run / "mine" / "manifest.json")
                                                                               .read_text())["rl_index"]):
            raise ValueError(f"{ftm}: its fine-tuned model started from another generalist or RL set than this "
                             "run's; rerun benchmarks/heldout_choice.py on this run")
    online = run / "refine_online"
    if (online / gate.ensemble / "adapters.safetensors").exists() and (online / f"tail_{gate.tail}.json").exists():
        ens_on, _ = load_ensemble(gen, online / gate.ensemble / "adapters.safetensors")
        out["r2se_online"] = R2SEPlanner(ens_on, TailModel.load(online / f"tail_{gate.tail}.json"), gate)
        if "specialist" in out:
            out["specialist_online"] = Specialist(ens_on)
    return out


def planner_key(obj, code: str = "") -> str:
    """A short hash of what decides a planner's closed-loop driving: for a torch module its weights
    (state dict), its tail model and gate config where it has them (``R2SEPlanner``) or its margin_min
    (``MarginGatedPlanner``); for a plain
    function its qualified name; None is the built-in expert. ``code`` (e.g. the git commit) is
    mixed in so a journal of another code version is not reused."""
    import hashlib

    import numpy as np
    import torch

    h = hashlib.sha256(code.encode())
    if obj is None:
        h.update(b"expert")
    elif isinstance(obj, torch.nn.Module):
        for k, v in sorted(obj.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        tail = getattr(obj, "tail", None)
        if tail is not None:
            h.update(json.dumps([tail.kind, tail.params, tail.n], sort_keys=True,
                                default=lambda x: np.asarray(x).tolist()).encode())
        h.update(repr(getattr(obj, "cfg", None)).encode())
        if hasattr(obj, "margin_min"):  # MarginGatedPlanner's threshold (not in its state dict)
            h.update(repr(float(obj.margin_min)).encode())
    else:
        h.update(f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".encode())
    return h.hexdigest()[:16]
