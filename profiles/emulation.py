"""Host vs target: is this run "emulated", what that means, and how torch is capped to the target ISA."""

from __future__ import annotations

from edge.target import X86_TIERS, Target

__all__ = ["emulation_notes", "torch_isa_env", "ONEDNN_ISA", "ATEN_CAPABILITY"]

# oneDNN's dispatcher cap (ONEDNN_MAX_CPU_ISA) and ATen's vectorised-kernel level per tier.
ONEDNN_ISA = {"avx2": "AVX2", "avx-vnni": "AVX2_VNNI", "avx512-vnni": "AVX512_CORE_VNNI",
              "amx": "AVX512_CORE_AMX"}
ATEN_CAPABILITY = {"avx2": "avx2", "avx-vnni": "avx2", "avx512-vnni": "avx512", "amx": "avx512"}

_INT8_KERNELS = {"avx2": "AVX2 (VPMADDUBSW, saturating int16 sums)", "avx-vnni": "AVX-VNNI",
                 "avx512-vnni": "AVX-512 VNNI", "amx": "AMX tiles", "neon": "NEON"}


def torch_isa_env(target: Target, host_arch: str) -> tuple[dict[str, str], str]:
    """Environment for a torch reference run on this host, and a sentence saying what it does."""
    if target.is_host:
        return {}, "torch runs uncapped (the target is this host)"
    if target.arch != host_arch or target.isa_tier not in X86_TIERS:
        return {}, (f"no ISA cap exists for a {target.arch} target on a {host_arch} host: torch runs "
                    "the host's kernels")
    env = {"ONEDNN_MAX_CPU_ISA": ONEDNN_ISA[target.isa_tier], "ATEN_CPU_CAPABILITY": ATEN_CAPABILITY[target.isa_tier]}
    return env, (f"torch runs with ONEDNN_MAX_CPU_ISA={env['ONEDNN_MAX_CPU_ISA']} and "
                 f"ATEN_CPU_CAPABILITY={env['ATEN_CPU_CAPABILITY']}, so oneDNN/ATen use {target.isa_tier} kernels")


def emulation_notes(target: Target, host: dict, cpus: list[int]) -> tuple[bool, list[str]]:
    """(emulated?, explanations). ``host`` is :func:`edge.host_cpu.host_cpu`."""
    if target.is_host:
        return False, []
    if host.get("model") == target.cpu_model and host.get("isa_tier") == target.isa_tier:
        return False, []
    notes = [f"emulated: this host ({host.get('model')}) is not the target ({target.cpu_model})."]
    h_tier, t_tier = host.get("isa_tier"), target.isa_tier
    if host.get("arch") != target.arch:
        notes.append(f"The host is {host.get('arch')} and the target {target.arch}: ONNX Runtime runs "
                     f"{host.get('arch')} kernels here, so absolute times say nothing about the target; "
                     "only the operator mix and FP32/INT8 structure carry over.")
    elif h_tier != t_tier:
        stronger = (h_tier in X86_TIERS and t_tier in X86_TIERS
                    and X86_TIERS.index(h_tier) > X86_TIERS.index(t_tier))
        notes.append(
            f"ONNX Runtime's MLAS picks kernels from the host's CPUID and cannot be capped: INT8 runs on "
            f"{_INT8_KERNELS.get(h_tier, h_tier)} here but {_INT8_KERNELS[t_tier]} on the target, so the "
            f"INT8-vs-FP32 ratio is {'overstated' if stronger else 'not representative'} and INT8 numerics "
            "may differ slightly.")
    notes.append(f"Thread count ({target.threads}) and pinning (CPUs {cpus}) follow the target's share, but "
                 "clock speed, turbo and power limits, cache sizes, memory bandwidth and thermal throttling "
                 "are the host's: treat the figures as an estimate, not the target's latency.")
    return True, notes
