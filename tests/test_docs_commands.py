"""Every r2se command line in the README and docs/ parses with today's CLI (a renamed flag or subcommand in
an example fails CI), and the documented `make` targets exist."""

import re
import shlex
from pathlib import Path

import pytest

from r2se.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def command_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, command) of each `r2se ...` line in the file's ```bash blocks (continuations joined)."""
    out, in_block, buf, start = [], False, "", 0
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith("```"):
            in_block = line.strip() in ("```bash", "```sh", "```console")
            continue
        if not in_block:
            continue
        if not buf:
            start = i
        buf += line.rstrip("\\").rstrip() + " "
        if line.rstrip().endswith("\\"):
            continue
        cmd, buf = buf.strip(), ""
        m = re.match(r"^(?:\.venv/bin/)?r2se\s+(.*)$", cmd)
        if m:
            out.append((start, m.group(1)))
    return out


CASES = [(p, n, c) for p in DOCS for n, c in command_lines(p)]


def test_the_docs_have_commands():
    assert len(CASES) > 40 and {p.name for p, _, _ in CASES} >= {"README.md", "navsim.md", "planner.md"}


@pytest.mark.parametrize("path, line, cmd", CASES, ids=[f"{p.name}:{n}" for p, n, _ in CASES])
def test_documented_command_parses(path, line, cmd):
    argv = shlex.split(cmd, comments=True)
    argv = [a for a in argv if a not in ("[", "]")]
    # optional parts written as [--flag X] or alternatives a|b: take the first alternative, drop the brackets
    argv = [a.strip("[]").split("|")[0] for a in argv if a.strip("[]")]
    if "..." in argv:  # an elided example: the subcommand exists and every flag it shows is one of its options
        parser, rest = _subparser(build_parser(), [a for a in argv if a != "..."])
        known = {o for a in parser._actions for o in a.option_strings}
        bad = [a.split("=")[0] for a in rest if a.startswith("--") and a.split("=")[0] not in known]
        assert not bad, f"{path.name}:{line}: `r2se {cmd}`: unknown options {bad}"
        return
    try:
        build_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code != 0:  # --help exits 0
            pytest.fail(f"{path.name}:{line}: `r2se {cmd}` does not parse (exit {exc.code})")


def _subparser(parser, argv):
    """The (sub)parser the leading subcommand words of ``argv`` select, and the remaining words."""
    import argparse

    while argv:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or argv[0] not in subs[0].choices:
            break
        parser, argv = subs[0].choices[argv[0]], argv[1:]
    return parser, argv


def test_documented_make_targets_exist():
    targets = set(re.findall(r"^([a-z]+):", (ROOT / "Makefile").read_text(), re.M))
    for p in DOCS:
        for t in re.findall(r"^make (\w+)", p.read_text(encoding="utf-8"), re.M):
            assert t in targets, f"{p.name}: make {t}"
