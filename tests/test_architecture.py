"""Imports point one way: scenes (data) and simulation/scoring (sim) know nothing of models."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "r2se"
FORBIDDEN = {"data": {"torch", "r2se.sim", "r2se.planner", "r2se.refine", "r2se.adapters", "r2se.expansion",
                      "r2se.eval", "r2se.cli"},
             "sim": {"torch", "r2se.planner", "r2se.refine", "r2se.adapters", "r2se.expansion", "r2se.eval",
                     "r2se.cli"},
             # the planner knows nothing of simulation, mining, adapters or the benchmark layer
             "planner": {"r2se.sim", "r2se.bench", "r2se.mining", "r2se.refine", "r2se.adapters", "r2se.expansion",
                         "r2se.eval", "r2se.cli", "r2se.run", "r2se.pipeline"},
             "mining": {"torch", "r2se.sim", "r2se.planner", "r2se.refine", "r2se.adapters", "r2se.eval"},
             "refine": {"r2se.sim", "r2se.bench", "r2se.eval", "r2se.cli", "r2se.run"},
             "adapters": {"r2se.sim", "r2se.bench", "r2se.refine", "r2se.expansion", "r2se.eval", "r2se.cli", "r2se.run"}}


def test_gpd_is_numpy_scipy_only():
    names = set(imports(PKG / "expansion" / "gpd.py"))
    assert not {n for n in names if n.startswith(("torch", "r2se.planner", "r2se.adapters"))}, names


def imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module


def test_layering():
    bad = []
    for pkg, banned in FORBIDDEN.items():
        for f in (PKG / pkg).rglob("*.py"):
            for name in imports(f):
                if any(name == b or name.startswith(b + ".") for b in banned):
                    bad.append(f"{f.relative_to(PKG)} imports {name}")
    assert not bad, bad
