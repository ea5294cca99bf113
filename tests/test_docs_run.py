"""The documented commands that need only a benchmark and the repository's own files are executed,
on a copy of the smoke benchmark standing in for data/default: an example that stops working fails CI.

Commands are taken from the README and docs/ as written (tests/test_docs_commands.py collects them),
with the optional ``[...]`` parts left out and the docs' scene tokens replaced by smoke tokens of the
same family. The others are skipped with their reason: they need a finished run, NAVSIM data, CARLA,
a Ray cluster, a GPU, or several seeds of training (tests/test_run.py and the stage tests cover
those paths).
"""

import re
import shlex
import shutil
from pathlib import Path

import pytest

from tests.test_docs_commands import CASES

ROOT = Path(__file__).resolve().parents[1]
RUNNABLE = (("data", "build"), ("data", "stats"), ("data", "list"), ("data", "show"), ("data", "export"), ("score",),
            ("scene", "validate"), ("evaluate",), ("--help",), ("carla", "agent"))
OUTPUT_FLAGS = ("-o", "--out")
TOKEN = re.compile(r"^([a-z]+)_\d+_\d{4}$")
# where the docs point at what a user brings (or a run makes); any other missing path is a broken example
OUTSIDE = ("data/navsim", "runs/", "leaderboard/", "my_scenes", "results.json", "r2se_agent.yaml", "$", "NAVSIM",
           "NUPLAN", "navtest.yaml", "plans.npy")


def _argv(cmd: str) -> list[str]:
    """The command's words without its optional ``[...]`` groups."""
    out, depth = [], 0
    for word in shlex.split(cmd, comments=True):
        opens, closes = word.count("["), word.count("]")
        if depth == 0 and not opens:
            out.append(word)
        depth += opens - closes
    return [w for w in out if w != "..."]


def _skip_reason(argv: list[str], sandbox: Path) -> str:
    if not any(tuple(argv[:len(r)]) == r for r in RUNNABLE):
        return f"`{' '.join(argv[:2])}` is not executed here: it needs a run, training, a cluster or outside data"
    if argv[:2] == ["data", "build"] and "smoke" not in argv:
        return "a default build takes over a minute; the smoke build is executed"
    if "--checkpoint" in argv or "--device" in argv:
        return "needs a trained checkpoint or a GPU"
    for i, w in enumerate(argv):
        if i and argv[i - 1] in OUTPUT_FLAGS:
            continue
        if w.startswith(OUTSIDE) and not (sandbox / w).exists():
            return f"{w}: a user's data or a run's output, not part of the repository"
    return ""


@pytest.fixture(scope="module")
def sandbox(smoke_data, tmp_path_factory):
    """A folder laid out as the docs assume: data/default (a copy of the smoke benchmark), examples/, configs/."""
    box = tmp_path_factory.mktemp("docs_sandbox")
    shutil.copytree(smoke_data, box / "data" / "default", ignore=shutil.ignore_patterns("derived"))
    for name in ("examples", "configs"):
        (box / name).symlink_to(ROOT / name)
    from r2se.bench.build import iter_scenes

    tokens = {}
    for scene in iter_scenes(box / "data" / "default"):
        tokens.setdefault(scene.meta["family"], scene.token)
    return box, tokens


@pytest.mark.parametrize("path, line, cmd", CASES, ids=[f"{p.name}:{n}" for p, n, _ in CASES])
def test_documented_command_runs(path, line, cmd, sandbox, monkeypatch, capsys):
    from r2se.cli import main

    box, tokens = sandbox
    argv = _argv(cmd)
    reason = _skip_reason(argv, box)
    if reason:
        pytest.skip(reason)
    argv = [tokens.get(TOKEN.match(w).group(1), w) if TOKEN.match(w) else w for w in argv]
    monkeypatch.chdir(box)
    if argv == ["--help"]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
    else:
        rc = main(argv + (["--no-progress"] if argv[0] == "evaluate" else []))
        assert rc == 0, f"{path.name}:{line}: `r2se {' '.join(argv)}` exited {rc}: {capsys.readouterr().err[-800:]}"


def test_the_filter_keeps_enough_commands(sandbox):
    """The skip rules above must not quietly skip everything."""
    box, _ = sandbox
    runs = [f"{p.name}:{n}" for p, n, c in CASES if not _skip_reason(_argv(c), box)]
    assert len(runs) >= 12 and {r.split(":")[0] for r in runs} >= {"README.md", "benchmark.md"}, runs
