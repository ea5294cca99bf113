"""Every relative link in the README and docs/ points at a file of the repository (a moved or renamed doc
breaks no reader's path), and none leaves the repository."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def relative_links(path: Path) -> list[str]:
    """The targets of the file's Markdown links that are neither URLs nor in-page anchors, without their #anchor."""
    targets = [m.group(1) for m in LINK.finditer(path.read_text(encoding="utf-8"))]
    return [t.split("#")[0] for t in targets if not re.match(r"^[a-z]+:", t) and not t.startswith("#")]


def test_links_are_found():
    links = relative_links(ROOT / "README.md")
    assert "docs/refinement.md" in links and "docs/history.md" in links


def test_a_missing_target_is_caught(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("see [the spec](spec.md) and [NAVSIM](https://github.com/autonomousvision/navsim) and [here](#top)\n")
    assert relative_links(doc) == ["spec.md"]
    assert not (tmp_path / "spec.md").exists()


@pytest.mark.parametrize("path", DOCS, ids=[p.name for p in DOCS])
def test_relative_links_resolve_inside_the_repository(path):
    broken = []
    for target in relative_links(path):
        resolved = (path.parent / target).resolve()
        if not resolved.exists() or ROOT not in (resolved, *resolved.parents):
            broken.append(target)
    assert not broken, f"{path.relative_to(ROOT)}: links to {broken}, which is not a file of the repository"
