"""The drone install: `edge` imports and runs without torch and never imports the training side."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from helpers import BLOCK_TORCH

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"torch", "mininet", "export", "quantize", "torchvision", "onnx"}

# Imports every edge module with torch made unimportable, then checks that nothing forbidden loaded.
_BLOCK_AND_IMPORT = BLOCK_TORCH + r"""
import importlib, pkgutil
import edge
failed = []
for mod in pkgutil.walk_packages(edge.__path__, "edge."):
    if mod.name.endswith(".__main__"):  # running it would start the program
        continue
    try:
        importlib.import_module(mod.name)
    except ImportError as e:
        failed.append(f"{mod.name}: {e}")
loaded = sorted({m.split(".")[0] for m in sys.modules} & FORBIDDEN)
print("FAILED", failed)
print("LOADED", loaded)
sys.exit(1 if failed or loaded else 0)
"""


def test_edge_imports_without_torch():
    code = f"FORBIDDEN = {FORBIDDEN!r}\n" + _BLOCK_AND_IMPORT
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr


def test_edge_sources_never_import_training_side():
    offenders = []
    for path in (REPO / "edge").rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path.relative_to(REPO)}:{node.lineno} imports {n}"
                          for n in names if n.split(".")[0] in FORBIDDEN]
    assert not offenders, "\n".join(offenders)


@pytest.mark.slow
def test_pip_install_without_torch_then_import_edge(tmp_path):
    """A real `pip install .` into a fresh venv (no torch), as on the drone."""
    env_dir = tmp_path / "drone-venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "VIRTUAL_ENV"}}
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", str(REPO)], capture_output=True, text=True,
                       env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    r = subprocess.run([str(py), "-c", "import importlib.util as u, edge, edge.contract; "
                        "print(u.find_spec('torch') is None, edge.__file__)"],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    no_torch, location = r.stdout.split()
    assert no_torch == "True"
    assert str(env_dir) in location  # the installed copy, not the checkout
