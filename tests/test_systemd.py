"""systemd/: the unit passes `systemd-analyze verify` silently and scores ≤ 2.5 exposure; the
example config and the install script are consistent with the code."""

from __future__ import annotations

import os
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
    assert k["MemoryDenyWriteExecute"] == ["yes"] and k["UMask"] == ["0027"]
    assert "ProcSubset" not in k  # see test_onnx_runtime_reads_proc_cpuinfo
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


# -- hardening that must not break the daemon (issue 19) -----------------------------------------

# The kernel's own W^X switch (Linux 6.3+), what MemoryDenyWriteExecute=yes asks for: after it,
# no mapping may become writable and executable. The launcher proves it holds, then runs the daemon.
_MDWE_LAUNCHER = """
import ctypes, mmap, os, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit(77)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("W+X mapping still allowed")
except OSError:
    pass
os.execv(sys.executable, [sys.executable, *sys.argv[1:]])
"""


def _daemon_on_the_sample(tmp_path: Path) -> Path:
    sys.path.insert(0, str(REPO / "tests"))
    from helpers import make_red_text_model

    model = make_red_text_model(tmp_path / "m.onnx")
    conf = tmp_path / "daemon.toml"
    conf.write_text(f'[camera]\nrate = "fast"\n[model]\npath = "{model}"\n[mavlink]\nenabled = false\n'
                    f'[outbox]\nroot = "{tmp_path / "state" / "outbox"}"\n'
                    f'[service]\nstatus_file = "{tmp_path / "status.json"}"\nthreads = 2\n')
    return conf


@pytest.mark.slow
def test_daemon_runs_with_memory_deny_write_execute(tmp_path):
    """The full pipeline (ONNX Runtime inference, OpenCV decode, SQLite, JPEG) under W^X."""
    conf = _daemon_on_the_sample(tmp_path)
    r = subprocess.run([sys.executable, "-c", _MDWE_LAUNCHER, "-m", "edge.daemon", "-c", str(conf)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    if r.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux >= 6.3)")
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-3000:]
    assert "camera source ended" in log and "keyframes stored" in log
    assert len(os.listdir(tmp_path / "state" / "outbox" / "items")) >= 1


@pytest.mark.slow
def test_onnx_runtime_reads_proc_cpuinfo(tmp_path):
    """Why the unit has no ProcSubset=pid: under it /proc/cpuinfo is gone, and ONNX Runtime's cpuinfo
    fails (on ARM it then loses the core types it picks kernels by). If this ever stops failing,
    ProcSubset=pid can go in."""
    sys.path.insert(0, str(REPO / "tests"))
    from helpers import make_red_text_model

    model = make_red_text_model(tmp_path / "m.onnx")
    load = f"from edge.segmenter import Segmenter; Segmenter({str(model)!r}, intra_op_threads=1)"
    r = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t proc -o subset=pid proc /proc && "
                        f"exec {sys.executable} -c \"{load}\""], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    if "mount" in r.stderr and r.returncode:
        pytest.skip(f"cannot mount a subset=pid /proc here (needs root): {r.stderr.strip()[:200]}")
    assert r.returncode == 0, r.stderr
    assert "cpuinfo" in r.stderr and "failed" in r.stderr, r.stderr
