"""The arrows between packages (docs/architecture.md), checked on every import statement in the tree.

A package may import only the packages its row allows. ``edge`` is the bottom: it runs on the
drone without torch, so it imports none of the others. Imports inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("edge", "ground", "mininet", "quantize", "profiles", "export")

# package -> the project packages it may import (docs/architecture.md, "Arrows")
ALLOWED = {
    "edge": set(),
    "ground": {"edge"},
    "mininet": {"edge"},
    "quantize": {"edge"},
    "profiles": {"edge", "mininet"},  # mininet only to time a checkpoint in torch, in its own process
    "export": {"edge", "mininet", "quantize", "profiles"},
}


def imports_of(package: str) -> list[tuple[str, int, str]]:
    """(file, line, imported top-level project package) for every absolute import in ``package``."""
    found = []
    for path in sorted((REPO / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            else:
                continue
            found += [(str(path.relative_to(REPO)), node.lineno, n.split(".")[0]) for n in names
                      if n.split(".")[0] in PACKAGES]
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_follow_the_allowed_arrows(package):
    bad = [f"{f}:{line} imports {target}" for f, line, target in imports_of(package)
           if target != package and target not in ALLOWED[package]]
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_forbidden_import(tmp_path, monkeypatch):
    """The scan above can fail: an edge module importing quantize is reported."""
    pkg = tmp_path / "edge"
    pkg.mkdir()
    (pkg / "bad.py").write_text("def f():\n    from quantize.ops import rule\n")
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    assert imports_of("edge") == [("edge/bad.py", 2, "quantize")]


def test_every_package_is_listed():
    """A new top-level package needs its row (and its line in docs/architecture.md)."""
    found = {p.parent.name for p in REPO.glob("*/__init__.py")}
    assert found <= set(PACKAGES), f"packages without arrows: {sorted(found - set(PACKAGES))}"
    doc = (REPO / "docs" / "architecture.md").read_text()
    assert all(f"`{p}/`" in doc for p in PACKAGES)
