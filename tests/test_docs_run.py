"""Every documented command that can run on this machine is executed as written, in a sandbox laid out
as the docs assume: an example that stops working fails CI.

Commands are taken from the README and docs/ (tests/test_docs_commands.py collects them), with the
optional ``[...]`` parts left out and the docs' scene tokens replaced by smoke tokens of the same family.

The sandbox is the repository's layout at the smoke preset's size:

* the ``default`` presets are shrunk to ``smoke``: the benchmark preset (``data/default`` holds the smoke
  benchmark's scenes, and ``default-heldout`` is ``smoke-heldout``), ``configs/default.yaml`` (it reads ``configs/smoke.yaml``) and the closed-loop
  ``default`` preset (5 routes of 8 s);
* before the first command, the prerequisites a reader has by then are made with documented commands:
  ``r2se run --seeds 0 1 2`` (runs/default-s0 ... s2), ``r2se pretrain`` (runs/pretrain/generalist-s0,
  and diffusion-s0)
  and a NAVSIM submission file;
* a user's files stand in with files of the same format: the Bench2Drive route file and the
  evaluator's results (tests/fixtures/carla), a folder of scene JSON files (examples/).

What is not executed is skipped with its reason: NAVSIM logs and maps, a Ray cluster, a GPU, an example
that elides arguments (``...``), or the whole experiment suite on three seeds. A command that appears
twice runs once. After each command, every ``--out`` / ``-o`` path it names must exist.
"""

import re
import shlex
import shutil
from pathlib import Path

import pytest

from tests.test_docs_commands import CASES

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"
OUTPUT_FLAGS = ("-o", "--out")
TOKEN = re.compile(r"^([a-z]+)_\d+_\d{4}$")
PREREQUISITES = (
    "run --seeds 0 1 2 --no-progress",
    "pretrain --no-progress",
    "pretrain --planner diffusion --no-progress",
    "navsim submission --planner constant_velocity --out runs/navsim/cv.pkl --team-name TEAM --authors NAMES "
    "--email MAIL --institution INST --country COUNTRY",
)


def _argv(cmd: str) -> tuple[list[str], bool]:
    """The command's words without its optional ``[...]`` groups, and whether it elides arguments (``...``)."""
    out, depth = [], 0
    for word in shlex.split(cmd, comments=True):
        opens, closes = word.count("["), word.count("]")
        if depth == 0 and not opens:
            out.append(word)
        depth += opens - closes
    return [w for w in out if w != "..."], "..." in out


def _skip_reason(argv: list[str], elided: bool) -> str:
    words = set(argv)
    if elided:
        return "the example elides arguments (`...`); its flags are checked by test_docs_commands.py"
    if argv[:2] == ["navsim", "convert"]:
        return "needs NAVSIM logs and nuPlan maps (tests/navsim converts the fixtures in that format)"
    if any(w.startswith(("data/navsim", "data=data/navsim")) for w in argv):
        return "needs a converted NAVSIM benchmark (data/navsim)"
    if "--ray-address" in words:
        return "needs a Ray cluster (`--engine ray` on a local Ray instance is executed)"
    if any(w.startswith("cuda") for w in argv) or "amp=true" in words:
        return "needs a GPU (benchmarks/check_device.py is the check; its CPU path is tested)"
    if argv[0] == "experiments" and "smoke" not in words:
        return ("every experiment on three seeds (about an hour on the default preset); its smoke form is "
                "executed (docs/experiments.md) and tests/test_run.py checks every row")
    return ""


@pytest.fixture(scope="module")
def sandbox(smoke_data, tmp_path_factory):
    """(folder, {family: smoke token}) with the patches above in force while the module's tests run."""
    from r2se import run as run_mod
    from r2se.bench import build as build_mod
    from r2se.bench.build import iter_scenes
    from r2se.cli import main
    from r2se.closedloop import evaluate as cl_eval

    box = tmp_path_factory.mktemp("docs_sandbox")
    for name in ("default", "smoke"):
        shutil.copytree(smoke_data, box / "data" / name, ignore=shutil.ignore_patterns("derived"))
    for name in ("examples", "configs"):
        (box / name).symlink_to(ROOT / name)
    (box / "leaderboard" / "data").mkdir(parents=True)
    shutil.copy(FIXTURES / "carla" / "routes_small.xml", box / "leaderboard" / "data" / "bench2drive220.xml")
    shutil.copy(FIXTURES / "carla" / "results_small.json", box / "results.json")
    (box / "my_scenes").mkdir()
    shutil.copy(ROOT / "examples" / "scene_junction.json", box / "my_scenes" / "scene_junction.json")
    presets = tmp_path_factory.mktemp("docs_presets")
    smoke_yaml = (ROOT / "configs" / "smoke.yaml").read_text()
    (presets / "smoke.yaml").write_text(smoke_yaml)
    (presets / "default.yaml").write_text(re.sub(r"(?m)^preset: smoke\n", "", smoke_yaml))

    tokens = {}
    for scene in iter_scenes(box / "data" / "default"):
        tokens.setdefault(scene.meta["family"], scene.token)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(box)
        mp.setattr(run_mod, "CONFIG_DIR", presets)
        mp.setitem(build_mod.PRESETS, "default", build_mod.PRESETS["smoke"])
        mp.setitem(build_mod.PRESETS, "default-heldout", build_mod.PRESETS["smoke-heldout"])  # the pick's sample
        mp.setitem(cl_eval.PRESETS, "default", cl_eval.PRESETS["smoke"])
        for cmd in PREREQUISITES:
            assert main(shlex.split(cmd)) == 0, f"prerequisite `r2se {cmd}` failed"
        yield box, tokens


_done: dict[tuple[str, ...], str] = {}


@pytest.mark.parametrize("path, line, cmd", CASES, ids=[f"{p.name}:{n}" for p, n, _ in CASES])
def test_documented_command_runs(path, line, cmd, sandbox, capsys):
    from r2se.cli import main

    box, tokens = sandbox
    argv, elided = _argv(cmd)
    reason = _skip_reason(argv, elided)
    if reason:
        pytest.skip(reason)
    argv = [tokens.get(TOKEN.match(w).group(1), w) if TOKEN.match(w) else w for w in argv]
    where = f"{path.name}:{line}"
    if tuple(argv) in _done:
        pytest.skip(f"the same command as {_done[tuple(argv)]}, executed there")
    _done[tuple(argv)] = where
    if argv == ["--help"]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
        return
    try:
        rc = main(argv)
    finally:
        if argv[:2] == ["--engine", "ray"]:
            import ray

            ray.shutdown()
    assert rc == 0, f"{where}: `r2se {' '.join(argv)}` exited {rc}: {capsys.readouterr().err[-800:]}"
    outs = [argv[i + 1] for i, w in enumerate(argv[:-1]) if w in OUTPUT_FLAGS]
    missing = [o for o in outs if not (box / o).exists()]
    assert not missing, f"{where}: `r2se {' '.join(argv)}` did not write {missing}"


def test_most_commands_are_executed():
    """The skip rules above must not quietly skip most of the docs."""
    runs = [f"{p.name}:{n}" for p, n, c in CASES if not _skip_reason(*_argv(c))]
    assert len(runs) >= 0.7 * len(CASES) and {r.split(":")[0] for r in runs} >= {
        "README.md", "benchmark.md", "closedloop.md", "pipeline.md", "planner.md", "experiments.md"}, runs
