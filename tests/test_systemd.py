"""systemd/: the unit passes `systemd-analyze verify` silently and scores ≤ 2.5 exposure; the
example config and the install script are consistent with the code."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from dataclasses import fields

from edge.daemon.config import SECTIONS, ServiceSection, load_config

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "edge-daemon.service"
EXAMPLE = REPO / "systemd" / "daemon.toml"
INSTALL = REPO / "systemd" / "install.sh"


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (Debian package 'systemd', listed in scripts/system-packages.txt)")
    return exe


@pytest.fixture()
def unit_copy(tmp_path: Path) -> Path:
    # verify checks that ExecStart exists and is executable: point it at this interpreter.
    text = UNIT.read_text().replace("/opt/mininet-edge/venv/bin/edge-daemon", sys.executable)
    p = tmp_path / "edge-daemon.service"
    p.write_text(text)
    return p


def _unit_keys() -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            keys.setdefault(k, []).append(v)
    return keys


def test_unit_has_the_required_settings():
    k = _unit_keys()
    assert k["Type"] == ["notify"]
    assert k["Restart"] == ["on-failure"] and k["RestartSec"] == ["2s"]
    assert k["StartLimitIntervalSec"] == ["0"]
    assert "WatchdogSec" in k and k["User"] == ["mininet-edge"]
    assert k["StateDirectory"] == ["mininet-edge"]
    assert "char-video4linux rw" in k["DeviceAllow"] and "char-ttyACM rw" in k["DeviceAllow"]
    assert k["SupplementaryGroups"] == ["video dialout"]
    assert "CPUQuota" in k and "MemoryMax" in k
    assert "MAVLINK20=1" in " ".join(k["Environment"])
    assert "PrivateDevices" not in k  # would hide /dev/video* and serial ports
    # The daemon's stop timeout must fit inside the unit's.
    stop = float(re.match(r"(\d+)s", k["TimeoutStopSec"][0]).group(1))
    assert ServiceSection().stop_timeout_s < stop


def test_verify_prints_nothing(unit_copy):
    exe = _analyze()
    r = subprocess.run([exe, "verify", str(unit_copy)], capture_output=True, text=True, timeout=60)
    if "offline" in r.stderr.lower() and "fail" in r.stderr.lower() and r.returncode:
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    # verify exits 0 on unknown keys; any output at all is a problem.
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r.stdout + r.stderr


def test_verify_catches_a_bad_key(unit_copy):
    """The check above can fail: a misspelt key is reported."""
    exe = _analyze()
    unit_copy.write_text(unit_copy.read_text().replace("RestartSec=2s", "RestartSecs=2s"))
    r = subprocess.run([exe, "verify", str(unit_copy)], capture_output=True, text=True, timeout=60)
    assert "RestartSecs" in r.stdout + r.stderr


def test_security_exposure_at_most_2_5(unit_copy):
    exe = _analyze()
    r = subprocess.run([exe, "security", "--offline=yes", str(unit_copy)], capture_output=True, text=True,
                       timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout + r.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze security gave no score here: {(r.stdout + r.stderr).strip()[:200]}")
    assert float(m.group(1)) <= 2.5, r.stdout


def test_example_config_is_valid_and_shows_every_key():
    cfg = load_config(EXAMPLE)
    assert cfg.camera.source == "/dev/video0"
    data = tomllib.loads(EXAMPLE.read_text())
    for section, cls in SECTIONS.items():
        if section in ("outbox", "uplink"):
            continue
        keys = [f.name for f in fields(cls)]
        shown = set(data.get(section, {}))
        missing = set(keys) - shown
        assert not missing, f"[{section}] example lacks {sorted(missing)}"


def test_install_script_dry_run(tmp_path):
    r = subprocess.run(["bash", str(INSTALL), "--dry-run", "--no-start", "--venv", str(tmp_path / "venv")],
                       capture_output=True, text=True, timeout=60)
    out = r.stdout
    assert "pip install" in out and "edge-daemon.service" in out
    assert "systemctl daemon-reload" in out and "systemctl enable edge-daemon.service" in out
    bad = subprocess.run(["bash", str(INSTALL), "--dry-run", "--model", str(tmp_path / "none.onnx")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "does not exist" in bad.stderr
