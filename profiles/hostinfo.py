"""What machine a profile ran on: its CPU (edge.host_cpu), clocks, throttling, temperatures, libraries.

Latency numbers are meaningless without it: an AVX-512/AMX host does not run the kernels an
AVX2 NUC runs, and a throttled or turbo-less CPU is slower. Everything here reads /proc and /sys
(Linux) and degrades to None elsewhere.
"""

from __future__ import annotations

import glob
import os
import platform
import sys
from importlib import metadata
from pathlib import Path

import psutil

from edge.host_cpu import host_cpu, read_text

__all__ = ["throttle_counters", "frequency", "fingerprint", "library_versions", "dynamic_state"]

_SYS_CPU = Path("/sys/devices/system/cpu")


def throttle_counters() -> dict[str, int] | None:
    """Thermal throttle event counters per CPU (Intel, /sys/.../thermal_throttle), or None."""
    counts = {}
    for path in sorted(glob.glob(str(_SYS_CPU / "cpu[0-9]*" / "thermal_throttle" / "*_throttle_count"))):
        v = read_text(path)
        if v is not None and v.isdigit():
            p = Path(path)
            counts[f"{p.parent.parent.name}/{p.name}"] = int(v)
    return counts or None


def frequency() -> dict:
    freq = None
    try:
        per_cpu = psutil.cpu_freq(percpu=True)
        if per_cpu:
            freq = [round(f.current, 1) for f in per_cpu]
            lims = per_cpu[0]
    except (OSError, NotImplementedError, AttributeError):
        per_cpu = None
    governor = read_text(_SYS_CPU / "cpu0" / "cpufreq" / "scaling_governor")
    no_turbo = read_text(_SYS_CPU / "intel_pstate" / "no_turbo")
    boost = read_text(_SYS_CPU / "cpufreq" / "boost")
    return {
        "current_mhz": freq,
        "min_mhz": round(lims.min, 1) if per_cpu and lims.min else None,
        "max_mhz": round(lims.max, 1) if per_cpu and lims.max else None,
        "governor": governor,
        "turbo": None if no_turbo is None and boost is None else (no_turbo == "0" if no_turbo is not None else boost == "1"),
    }


def _temperatures() -> dict[str, float] | None:
    try:
        temps = psutil.sensors_temperatures()
    except (AttributeError, OSError):
        return None
    out = {}
    for chip, entries in (temps or {}).items():
        for e in entries:
            out[f"{chip}/{e.label or 'temp'}"] = e.current
    return out or None


def _cgroup_cpu() -> dict:
    """CPU quota vs cpuset: a quota (docker --cpus) throttles in bursts, it does not pin."""
    quota = read_text("/sys/fs/cgroup/cpu.max")
    cpuset = read_text("/sys/fs/cgroup/cpuset.cpus.effective")
    q = None
    if quota and quota.split()[0] != "max":
        parts = quota.split()
        q = round(int(parts[0]) / int(parts[1]), 2) if len(parts) == 2 else None
    return {"cpu_quota_cpus": q, "cpuset": cpuset}


def library_versions() -> dict[str, str | None]:
    """Installed versions, read from package metadata (importing torch here would cost seconds)."""
    out = {"python": platform.python_version()}
    for dist in ("onnxruntime", "numpy", "onnx", "torch", "psutil", "mininet-edge"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def dynamic_state() -> dict:
    """The part of the environment that changes during a run: taken before and after."""
    return {
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "throttle_counters": throttle_counters(),
        "frequency_mhz": frequency()["current_mhz"],
        "temperatures_c": _temperatures(),
    }


def fingerprint() -> dict:
    import onnxruntime as ort

    cpu = host_cpu()
    return {
        "cpu": cpu,
        "frequency": frequency(),
        "allowed_cpus": sorted(os.sched_getaffinity(0)),
        "cgroup": _cgroup_cpu(),
        "os": f"{platform.system()} {platform.release()}",
        "hostname": platform.node(),
        "libraries": library_versions(),
        "onnxruntime_providers": ort.get_available_providers(),
        "python_executable": sys.executable,
    }
