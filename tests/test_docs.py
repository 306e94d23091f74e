"""The command blocks of README.md and docs/*.md marked ``<!-- runnable -->`` run as written
(docs/cli.md, "Runnable commands in the docs"), so a stale command fails CI.

Each runs with bash in a scratch folder that links the repository's ``edge/``, ``models/`` and
``configs/`` (what a user's checkout has), with the venv's commands on PATH and ``$ICDAR2015`` (ids 201..) and ``$ICDAR2015_TRAIN`` (ids
901..) set to small generated folders in the ICDAR 2015 layout. A command may exit 0 or 1: 1 is a check that
failed on this host (a missed latency budget), not a stale command; 2 (bad usage or input) and 3
fail the block. ``<!-- runnable slow -->`` blocks run in document order in one folder per file, so
that a later block may use what an earlier one wrote (the selection model).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import make_icdar_folder

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
BLOCK = re.compile(r"^<!-- runnable( slow)? -->\n```(?:bash|sh)\n(.*?)^```", re.M | re.S)
# A command that exits 2 or more ends the block with that status; 1 (a check failed) goes on.
PRELUDE = """set -uo pipefail
trap 'rc=$?; if [ $rc -gt 1 ]; then echo "docs block: exit $rc from: $BASH_COMMAND" >&2; exit $rc; fi' ERR
"""


def runnable_blocks() -> list[tuple[str, int, bool, str]]:
    found = []
    for md in DOCS:
        text = md.read_text(encoding="utf-8")
        for m in BLOCK.finditer(text):
            found.append((md.name, text[: m.start()].count("\n") + 1, bool(m.group(1)), m.group(2)))
    return found


def test_marker_is_found_and_only_before_a_fence():
    blocks = runnable_blocks()
    assert any(not slow for _, _, slow, _ in blocks) and any(slow for _, _, slow, _ in blocks)
    for md in DOCS:
        lines = md.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            if line.startswith("<!-- runnable"):
                assert i + 1 < len(lines) and lines[i + 1].startswith("```"), f"{md.name}:{i + 1}: marker not before a fence"


def _scratch(tmp: Path) -> dict[str, str]:
    for name in ("edge", "models", "configs"):
        (tmp / name).symlink_to(REPO / name)
    icdar = make_icdar_folder(tmp / "data" / "icdar2015", n=3)
    for img in sorted((icdar / "images").iterdir()):  # ids 201.. as the docs' --ids use
        n = int(re.search(r"\d+", img.name).group())
        img.rename(img.with_name(img.name.replace(str(n), str(200 + n))))
        gt = icdar / "gt" / f"gt_img_{n}.txt"
        gt.rename(gt.with_name(f"gt_img_{200 + n}.txt"))
    train = make_icdar_folder(tmp / "data" / "icdar2015_train", n=3)
    for img in sorted((train / "images").iterdir()):  # ids 901.. as the validation --val-ids use
        n = int(re.search(r"\d+", img.name).group())
        img.rename(img.with_name(img.name.replace(str(n), str(900 + n))))
        gt = train / "gt" / f"gt_img_{n}.txt"
        gt.rename(gt.with_name(f"gt_img_{900 + n}.txt"))
    bin_dir = str(Path(sys.executable).parent)
    return {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""), "ICDAR2015": str(icdar),
            "ICDAR2015_TRAIN": str(train)}


def _run(code: str, where: str, cwd: Path, env: dict) -> None:
    r = subprocess.run(["bash", "-c", PRELUDE + code], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=1500)
    assert r.returncode in (0, 1), f"{where}: exit {r.returncode}\n{code}\n--- stderr ---\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr, f"{where}\n{r.stderr[-3000:]}"


FAST = [b for b in runnable_blocks() if not b[2]]


@pytest.mark.parametrize("name,line,slow,code", FAST, ids=[f"{b[0]}:{b[1]}" for b in FAST])
def test_runnable_block(tmp_path, name, line, slow, code):
    _run(code, f"{name}:{line}", tmp_path, _scratch(tmp_path))


@pytest.mark.slow
@pytest.mark.parametrize("doc", sorted({b[0] for b in runnable_blocks() if b[2]}))
def test_runnable_slow_blocks_in_order(tmp_path, doc):
    env = _scratch(tmp_path)
    for name, line, slow, code in runnable_blocks():
        if name == doc and slow:
            _run(code, f"{name}:{line}", tmp_path, env)
