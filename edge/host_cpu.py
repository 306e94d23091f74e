"""What CPU this host has: model, architecture, the instruction-set tier really present, cores.

ONNX Runtime's MLAS picks its kernels from the host's CPUID (there is no switch to cap it), so
a target profile that says ``"host"`` resolves here, and so does the profiler's record of where
it ran. Everything reads /proc and /sys (Linux) and degrades to None elsewhere.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import psutil

__all__ = ["cpu_flags", "isa_tier_from_flags", "host_cpu", "host_line", "physical_core_cpus", "read_text"]

_SYS_CPU = Path("/sys/devices/system/cpu")


def read_text(path: str | Path) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _cpuinfo() -> list[dict[str, str]]:
    """/proc/cpuinfo as one dict per processor (the ARM summary block counts as one too)."""
    text = read_text("/proc/cpuinfo") or ""
    blocks, cur = [], {}
    for line in text.splitlines():
        if not line.strip():
            if cur:
                blocks.append(cur)
            cur = {}
            continue
        key, _, value = line.partition(":")
        cur[key.strip()] = value.strip()
    if cur:
        blocks.append(cur)
    return blocks


def cpu_flags() -> set[str]:
    for block in _cpuinfo():
        flags = block.get("flags") or block.get("Features")
        if flags:
            return set(flags.split())
    return set()


def isa_tier_from_flags(flags: set[str], arch: str) -> str | None:
    """The strongest tier whose INT8 kernels this CPU has, as the kernel reports its flags.

    (A ``clearcpuid=`` boot option removes flags here and in XCR0, which is what MLAS checks.)
    """
    if arch == "aarch64":
        return "neon" if ("asimd" in flags or not flags) else None
    if {"amx_int8", "amx_tile"} <= flags:
        return "amx"
    if {"avx512f", "avx512_vnni"} <= flags:
        return "avx512-vnni"
    if {"avx2", "avx_vnni"} <= flags:
        return "avx-vnni"
    if "avx2" in flags:
        return "avx2"
    return None


def _arch() -> str:
    m = platform.machine().lower()
    return {"amd64": "x86_64", "arm64": "aarch64"}.get(m, m)


def _cpu_model() -> str | None:
    for block in _cpuinfo():
        for key in ("model name", "Model", "Hardware"):
            if block.get(key):
                return block[key]
    return platform.processor() or None


def _topology() -> dict[int, tuple[str, str]]:
    """logical CPU -> (package id, core id), for the CPUs this process may run on."""
    topo = {}
    for cpu in sorted(os.sched_getaffinity(0)):
        base = _SYS_CPU / f"cpu{cpu}" / "topology"
        topo[cpu] = (read_text(base / "physical_package_id") or "0", read_text(base / "core_id") or str(cpu))
    return topo


def physical_core_cpus(n: int) -> list[int]:
    """Up to ``n`` allowed logical CPUs on distinct physical cores (SMT siblings only if needed).

    Two threads on one core's SMT siblings share its execution units: that is not 2 cores.
    """
    seen, first, rest = set(), [], []
    for cpu, core in _topology().items():
        (rest if core in seen else first).append(cpu)
        seen.add(core)
    return (first + rest)[:n]


def host_cpu() -> dict:
    flags = cpu_flags()
    arch = _arch()
    return {
        "model": _cpu_model(),
        "arch": arch,
        "isa_tier": isa_tier_from_flags(flags, arch),
        "isa_flags": sorted(f for f in flags if f.startswith(("avx", "amx", "asimd", "sve", "fma")) or f in ("vnni",)),
        "physical_cores": psutil.cpu_count(logical=False) or len(set(_topology().values())) or None,
        "logical_cpus": psutil.cpu_count(logical=True),
        "hypervisor": "hypervisor" in flags,
    }


def host_line() -> str:
    """One line for a benchmark's header: CPU model, ISA tier, VNNI or not, cores, load average
    (timings beside other jobs are inflated; process CPU time less so than wall time)."""
    h = host_cpu()
    vnni = any("vnni" in f for f in h["isa_flags"])
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return (f"{h['model'] or h['arch']}, ISA {h['isa_tier']}, VNNI {'yes' if vnni else 'no'}, "
            f"{h['physical_cores']} cores / {h['logical_cpus']} CPUs, load average {load}")
