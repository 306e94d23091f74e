"""Target profiles: every shipped profile loads; bad ones fail with a one-line error naming the problem."""

from __future__ import annotations

import pytest

from profiles.emulation import emulation_notes, torch_isa_env
from edge.host_cpu import host_cpu, isa_tier_from_flags, physical_core_cpus
from edge.tomlfile import tomllib
from edge.target import ISA_TIERS, TARGETS_DIR, TargetError, list_targets, load_target, parse_target

REQUIRED_TARGETS = {"nuc-i5-6260u", "i5-8600k", "host-2t"}

GOOD = {
    "name": "t", "cpu_model": "Some CPU", "arch": "x86_64", "isa_tier": "avx2", "physical_cores": 2,
    "logical_cpus": 4, "threads": 2, "quantization_preset": "avx2", "frame_rate_hz": 20,
    "latency_budget_ms": 50, "memory_budget_mib": 512,
}


def test_shipped_targets_cover_the_issue_and_load():
    names = set(list_targets())
    assert REQUIRED_TARGETS <= names
    tiers = set()
    for name in names:
        t = load_target(name)
        assert t.name == name, f"{name}.toml declares name {t.name!r}"
        assert t.threads <= t.logical_cpus
        tiers.add(t.isa_tier)
    # an AVX-512 VNNI laptop-class CPU and an ARM (Pi 5 class) board are among them
    assert {"avx2", "avx512-vnni", "neon"} <= tiers


def test_presets_named_by_targets_exist_in_quantize():
    presets = pytest.importorskip("quantize.presets")
    for name in list_targets():
        assert load_target(name).quantization_preset in presets.list_presets()
    # edge.target checks preset names against the ISA tiers without importing quantize: the two
    # lists must stay the same.
    assert sorted(presets.list_presets()) == sorted(ISA_TIERS)


def test_host_target_resolves_to_this_machine():
    t = load_target("host-2t")
    cpu = host_cpu()
    assert t.is_host and t.threads == 2
    assert t.cpu_model == cpu["model"] and t.isa_tier == cpu["isa_tier"]
    assert t.logical_cpus == cpu["logical_cpus"]


def test_load_by_path(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("\n".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}" for k, v in GOOD.items()).replace("'", '"'))
    t = load_target(str(p))
    assert t.name == "t" and t.frame_period_ms == pytest.approx(50.0)


@pytest.mark.parametrize("change, needle", [
    ({"colour": "red"}, "unknown key(s) colour"),
    ({"threads": "two"}, "threads must be int"),
    ({"threads": True}, "threads must be int"),
    ({"latency_budget_ms": -1}, "latency_budget_ms must be a positive number"),
    ({"frame_rate_hz": float("nan")}, "frame_rate_hz must be a positive number"),
    ({"isa_tier": "sse4"}, "isa_tier must be one of"),
    ({"isa_tier": "neon"}, "does not exist on arch"),
    ({"arch": "riscv64"}, "arch must be one of"),
    ({"threads": 8}, "threads (8) > logical_cpus (4)"),
    ({"logical_cpus": 1}, "logical_cpus (1) < physical_cores (2)"),
    ({"name": "two words"}, "name must be a non-empty word"),
])
def test_invalid_profiles_fail_with_one_clear_line(change, needle):
    with pytest.raises(TargetError) as e:
        parse_target({**GOOD, **change}, source="x.toml")
    msg = str(e.value)
    assert needle in msg and msg.startswith("x.toml: ") and "\n" not in msg


def test_missing_key_is_named():
    data = dict(GOOD)
    del data["memory_budget_mib"]
    with pytest.raises(TargetError, match="missing key.*memory_budget_mib"):
        parse_target(data)


def test_unknown_preset_rejected():
    with pytest.raises(TargetError, match="not a known preset"):
        parse_target({**GOOD, "quantization_preset": "fp4-magic"})


def test_file_errors(tmp_path):
    with pytest.raises(TargetError, match="unknown target 'nope'; known: .*nuc-i5-6260u"):
        load_target("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(TargetError, match="not valid TOML"):
        load_target(str(bad))
    with pytest.raises(TargetError, match="no such target profile"):
        load_target(str(tmp_path / "missing.toml"))


def test_every_target_file_is_plain_toml_with_known_keys():
    # guards the files themselves (e.g. a typo'd key) independently of parse_target's defaults
    for path in TARGETS_DIR.glob("*.toml"):
        data = tomllib.loads(path.read_text())
        assert data["name"] == path.stem
        assert data["isa_tier"] in ISA_TIERS or data["isa_tier"] == "host"


@pytest.mark.parametrize("flags, arch, tier", [
    ({"sse4_2", "avx", "avx2", "fma"}, "x86_64", "avx2"),
    ({"avx2", "avx_vnni"}, "x86_64", "avx-vnni"),
    ({"avx2", "avx512f", "avx512_vnni", "avx_vnni"}, "x86_64", "avx512-vnni"),
    ({"avx2", "avx512f", "avx512_vnni", "amx_tile", "amx_int8"}, "x86_64", "amx"),
    ({"avx2", "avx512f"}, "x86_64", "avx2"),  # Skylake-X without VNNI: INT8 uses the AVX2-class path
    ({"sse4_2", "avx"}, "x86_64", None),
    ({"fp", "asimd", "asimddp"}, "aarch64", "neon"),
])
def test_isa_tier_from_flags(flags, arch, tier):
    assert isa_tier_from_flags(flags, arch) == tier


def test_physical_core_cpus_stay_within_affinity():
    import os

    allowed = os.sched_getaffinity(0)
    cpus = physical_core_cpus(2)
    assert set(cpus) <= allowed and len(cpus) == min(2, len(allowed)) and len(set(cpus)) == len(cpus)


def test_emulation_notes_for_a_weaker_target():
    nuc = load_target("nuc-i5-6260u")
    host = {"model": "Big Xeon", "arch": "x86_64", "isa_tier": "amx"}
    emulated, notes = emulation_notes(nuc, host, [0, 1])
    text = " ".join(notes)
    assert emulated and "emulated" in text and "overstated" in text and "cannot be capped" in text
    assert emulation_notes(nuc, {"model": nuc.cpu_model, "arch": "x86_64", "isa_tier": "avx2"}, [0, 1]) == (False, [])
    # an ARM target on an x86 host: a different warning, and no ISA cap for torch
    pi = load_target("rpi5")
    emulated, notes = emulation_notes(pi, host, [0, 1])
    assert emulated and "x86_64 kernels" in " ".join(notes)
    assert torch_isa_env(pi, "x86_64")[0] == {}
    env, note = torch_isa_env(nuc, "x86_64")
    assert env == {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"} and "AVX2" in note
    assert torch_isa_env(load_target("host-2t"), "x86_64")[0] == {}


def test_profiler_imports_without_torch():
    """edge-profile runs on the drone itself (CI on real targets): no torch at import time."""
    import subprocess
    import sys

    code = r"""
import importlib, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "torchvision", "mininet"}:
            raise ImportError(f"blocked: {name}")
sys.meta_path.insert(0, Block())
for m in ("profiles.cli", "profiles.measure", "profiles.html", "profiles.report", "edge.target"):
    importlib.import_module(m)
from edge.target import load_target
load_target("nuc-i5-6260u"); load_target("host-2t")
print(sorted({m.split(".")[0] for m in sys.modules} & {"torch", "mininet"}))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
