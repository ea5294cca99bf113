"""benchmarks/gate_rules.py --load: the rule table pooled over saved runs, nothing recomputed."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import gate_rules  # noqa: E402


def _run(name: str, rng: np.random.Generator, m_gain: float) -> dict:
    """A saved run of 50 held-out scenes in which the rule "M" plays ``m_gain`` PDMS above the default on each."""
    g = rng.uniform(0.5, 0.9, 50)
    base = g + 0.05
    rule = {"params": [0.0, 0.0, 0.01], "val_ID0": 0.9, "val_forget": 0.01, "heldout_share": 0.2,
            "heldout_forget": 0.01}
    rules = {r: {**rule, "heldout_ID0": list(base)} for r in gate_rules.RULES}
    rules["M"] = {**rule, "heldout_ID0": list(base + m_gain)}
    return {"run": name, "heldout_tokens": [f"t{i}" for i in range(50)], "heldout_ID1": list(g),
            "heldout_ID4": list(g + 0.08), "rules": rules, "val_ID1": 0.88, "val_ID4": 0.9}


def test_load_pools_saved_runs_in_order(tmp_path, monkeypatch, capsys):
    rng = np.random.default_rng(0)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([_run("r1", rng, 0.01), _run("r2", rng, 0.01)]))
    b.write_text(json.dumps([_run("r3", rng, 0.04)]))
    monkeypatch.setattr(sys, "argv", ["gate_rules.py", "--load", str(a), str(b)])
    gate_rules.main()
    out = capsys.readouterr().out
    assert "3 runs x 50 scenes" in out
    row = next(line for line in out.splitlines() if line.startswith("| M |"))
    assert "| +2.00 [+2.00, +2.00] |" in row  # (0.01 + 0.01 + 0.04) / 3, the same on every scene of a run
    assert "| +5.00 |" in next(line for line in out.splitlines() if line.startswith("| U, D, M |"))  # ID0 - ID1


def test_it_needs_runs_or_saved_runs(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["gate_rules.py"])
    with pytest.raises(SystemExit) as exc:
        gate_rules.main()
    assert exc.value.code == 2
