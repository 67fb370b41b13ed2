"""The README's folder map is the tree, and every document the code or the docs cite exists.

A module added without a line in the map, a row left behind by a move, a docstring citing a
document that was never written: each leaves a newcomer looking for something that is not
there (issue 17).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.support import ROOT

README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
CITED = re.compile(r"\b(?:docs|deploy|configs)/[\w./-]+\.(?:md|yaml|service|rules)\b")
LINK = re.compile(r"\]\(([^)#\s]+)")


def map_rows() -> list[str]:
    """The first cell of each row of the README's "Where things are" table."""
    section = README.read_text(encoding="utf-8").split("## Where things are", 1)[1]
    table = section.split("\n## ", 1)[0]
    return [
        line.split("|")[1].strip()
        for line in table.splitlines()
        if line.startswith("| ") and not line.startswith("| path") and "---" not in line
    ]


def mapped_paths() -> set[str]:
    """Every path the map names (``robotd/cli.py``, ``robotd/nav/``, ``Makefile``...)."""
    return {p.rstrip("/") for row in map_rows() for p in re.findall(r"`([^`]+)`", row)}


def test_the_map_has_rows() -> None:
    assert {"robotd/cli.py", "robotd/sim", "tests"} <= mapped_paths()


def test_every_path_in_the_map_exists() -> None:
    missing = sorted(p for p in mapped_paths() if not (ROOT / p).exists())
    assert not missing, f"README's map names what is not in the tree: {missing}"


def test_every_module_and_package_of_robotd_is_in_the_map() -> None:
    """Each top-level module and package of ``robotd/`` has its row (``__init__`` and
    ``py.typed`` aside), a package either its own or one per part (``robotd/drivers/...``);
    a package's own modules are its row's business."""
    tree = {
        f"robotd/{p.name}"
        for p in (ROOT / "robotd").iterdir()
        if (p.is_dir() and (p / "__init__.py").exists())
        or (p.suffix == ".py" and p.name != "__init__.py")
    }
    mapped = mapped_paths()
    unmapped = sorted(t for t in tree if not any(m == t or m.startswith(t + "/") for m in mapped))
    assert not unmapped, f"not in README's map: {unmapped}"


def citing_files() -> list[Path]:
    return [README, *DOCS, *sorted((ROOT / "robotd").rglob("*.py"))]


@pytest.mark.parametrize("path", citing_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_cited_document_exists(path: Path) -> None:
    """Paths like ``docs/protocols.md`` (from the repository's root) and markdown links
    (from the document's folder) name files that are there."""
    text = path.read_text(encoding="utf-8")
    cited = {ROOT / c for c in CITED.findall(text)}
    if path.suffix == ".md":
        cited |= {path.parent / link for link in LINK.findall(text) if "://" not in link}
    missing = sorted(str(c.relative_to(ROOT)) for c in cited if not c.exists())
    assert not missing, f"{path.relative_to(ROOT)} cites {missing}"
