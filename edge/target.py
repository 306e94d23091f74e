"""Target profiles: one TOML file per CPU the model must run on, validated on load.

A profile says what the target CPU is (instruction-set tier, cores), how much of it MiniNet may
use (``threads``: the rest belongs to V-SLAM and the flight stack), which INT8 preset suits it,
and the budgets a model must fit. Files live in ``edge/targets/<name>.toml``; a path to any
other ``.toml`` works too. Every problem is a :class:`TargetError` with a one-line message.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from edge.tomlfile import read_toml

__all__ = [
    "TargetError", "Target", "ISA_TIERS", "TARGETS_DIR", "list_targets", "load_target", "parse_target",
]

TARGETS_DIR = Path(__file__).resolve().parent / "targets"

# Ordered weakest to strongest within x86; "neon" is the ARM64 tier. Each tier names its INT8
# preset in quantize.presets, and those are all the presets there are (a test keeps them equal),
# so a profile's quantization_preset is checked here without importing quantize.
ISA_TIERS = ("avx2", "avx-vnni", "avx512-vnni", "amx", "neon")
X86_TIERS = ISA_TIERS[:4]
ARCHES = ("x86_64", "aarch64")
# "host" in cpu_model / isa_tier / arch / core counts means "whatever this machine is", resolved
# at load time: that is how host-2t profiles the machine it runs on.
HOST = "host"


class TargetError(ValueError):
    """A target profile that is missing or invalid; the message is one line."""


@dataclass(frozen=True)
class Target:
    name: str
    description: str
    cpu_model: str
    arch: str
    isa_tier: str
    physical_cores: int
    logical_cpus: int
    threads: int                # intra-op threads MiniNet may use
    quantization_preset: str
    frame_rate_hz: float        # frames per second the selector must keep up with
    latency_budget_ms: float    # one forward pass, judged on p90
    memory_budget_mib: float    # resident memory the model may add (session + buffers)
    is_host: bool = False       # resolved from this machine ("host" values)
    source: str = ""

    @property
    def frame_period_ms(self) -> float:
        return 1000.0 / self.frame_rate_hz

    def to_dict(self) -> dict:
        return asdict(self)


# key -> (python types accepted, required, accepts "host")
_FIELDS: dict[str, tuple[tuple[type, ...], bool, bool]] = {
    "name": ((str,), True, False),
    "description": ((str,), False, False),
    "cpu_model": ((str,), True, True),
    "arch": ((str,), True, True),
    "isa_tier": ((str,), True, True),
    "physical_cores": ((int,), True, True),
    "logical_cpus": ((int,), True, True),
    "threads": ((int,), True, False),
    "quantization_preset": ((str,), False, True),
    "frame_rate_hz": ((int, float), True, False),
    "latency_budget_ms": ((int, float), True, False),
    "memory_budget_mib": ((int, float), True, False),
}


def list_targets(directory: Path = TARGETS_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def load_target(name_or_path: str, directory: Path = TARGETS_DIR) -> Target:
    """Load ``edge/targets/<name>.toml``, or the file at a path ending in ``.toml``."""
    if name_or_path.endswith(".toml") or os.sep in name_or_path:
        path = Path(name_or_path)
    else:
        path = directory / f"{name_or_path}.toml"
        if not path.is_file():
            known = ", ".join(list_targets(directory)) or "none"
            raise TargetError(f"unknown target {name_or_path!r}; known: {known}")
    data = read_toml(path, TargetError, "target profile")
    return parse_target(data, source=str(path))


def parse_target(data: dict, source: str = "<dict>") -> Target:
    """Validate a profile dict (as read from TOML) and resolve its "host" values."""
    where = source

    def fail(msg: str) -> TargetError:
        return TargetError(f"{where}: {msg}")

    unknown = sorted(set(data) - set(_FIELDS))
    if unknown:
        raise fail(f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(_FIELDS)}")
    missing = [k for k, (_, req, _) in _FIELDS.items() if req and k not in data]
    if missing:
        raise fail(f"missing key(s) {', '.join(missing)}")
    for key, value in data.items():
        types, _, host_ok = _FIELDS[key]
        if host_ok and value == HOST:
            continue
        # TOML booleans are ints to Python; a budget of `true` is a mistake, not 1.
        if isinstance(value, bool) or not isinstance(value, types):
            want = " or ".join(t.__name__ for t in types) + (' or "host"' if host_ok else "")
            raise fail(f"{key} must be {want}, got {type(value).__name__} {value!r}")

    uses_host = any(data.get(k) == HOST for k in _FIELDS)
    if uses_host:
        from edge.host_cpu import host_cpu  # local: it reads /proc, only needed here

        cpu = host_cpu()
        data = dict(data)
        resolved = {"cpu_model": cpu["model"], "arch": cpu["arch"], "isa_tier": cpu["isa_tier"],
                    "physical_cores": cpu["physical_cores"], "logical_cpus": cpu["logical_cpus"],
                    "quantization_preset": cpu["isa_tier"]}
        for k, v in resolved.items():
            if data.get(k) == HOST:
                if v is None:
                    raise fail(f'{k} = "host" but this machine\'s {k} could not be determined')
                data[k] = v

    name = data["name"]
    if not name or any(c.isspace() for c in name):
        raise fail(f"name must be a non-empty word, got {name!r}")
    if data["arch"] not in ARCHES:
        raise fail(f"arch must be one of {', '.join(ARCHES)}, got {data['arch']!r}")
    tier = data["isa_tier"]
    if tier not in ISA_TIERS:
        raise fail(f"isa_tier must be one of {', '.join(ISA_TIERS)}, got {tier!r}")
    if (tier == "neon") != (data["arch"] == "aarch64"):
        raise fail(f"isa_tier {tier!r} does not exist on arch {data['arch']!r}")
    for key in ("physical_cores", "logical_cpus", "threads"):
        if data[key] < 1:
            raise fail(f"{key} must be >= 1, got {data[key]}")
    if data["logical_cpus"] < data["physical_cores"]:
        raise fail(f"logical_cpus ({data['logical_cpus']}) < physical_cores ({data['physical_cores']})")
    if data["threads"] > data["logical_cpus"]:
        raise fail(f"threads ({data['threads']}) > logical_cpus ({data['logical_cpus']})")
    for key in ("frame_rate_hz", "latency_budget_ms", "memory_budget_mib"):
        v = data[key]
        if not math.isfinite(v) or v <= 0:
            raise fail(f"{key} must be a positive number, got {v}")

    preset = data.get("quantization_preset", tier)
    if preset not in ISA_TIERS:
        raise fail(f"quantization_preset {preset!r} is not a known preset ({', '.join(sorted(ISA_TIERS))})")

    return Target(
        name=name, description=data.get("description", ""), cpu_model=data["cpu_model"],
        arch=data["arch"], isa_tier=tier, physical_cores=data["physical_cores"],
        logical_cpus=data["logical_cpus"], threads=data["threads"], quantization_preset=preset,
        frame_rate_hz=float(data["frame_rate_hz"]), latency_budget_ms=float(data["latency_budget_ms"]),
        memory_budget_mib=float(data["memory_budget_mib"]), is_host=uses_host, source=source,
    )
