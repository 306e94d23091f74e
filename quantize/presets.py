"""Quantization presets per target instruction-set tier, looked up by name.

Target profiles (``profiles/*.toml``) name one with ``quantization_preset = "avx2"``. The
choice follows what ONNX Runtime's CPU kernels (MLAS) do on each tier:

- x86 QDQ fusion only accepts uint8 activations, and the S8->U8 rewrite skips tensors with
  more than one consumer, so S8S8 leaves every skip/fan-out tensor in FP32 islands: all x86
  presets use U8S8 (uint8 activations, int8 per-channel weights).
- AVX2 without VNNI multiplies u8 x s8 with VPMADDUBSW, which saturates int16 sums; 7-bit
  weights (``reduce_range``) avoid that. VNNI / AMX accumulate in int32 and need no reduction.
- ARM (NEON): ORT's documentation recommends S8S8 QDQ there, and its QDQ fusion accepts int8
  activations on ARM builds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["QuantPreset", "PRESETS", "get_preset", "list_presets", "DEFAULT_PRESET"]


@dataclass(frozen=True)
class QuantPreset:
    name: str
    description: str
    activation_type: str = "uint8"      # "uint8" (QUInt8) or "int8" (QInt8)
    weight_type: str = "int8"
    per_channel: bool = True
    reduce_range: bool = False
    calibration_method: str = "minmax"  # "minmax" | "percentile" | "entropy"
    calibration_percentile: float = 99.99  # used by "percentile" (two-sided: half the rest cut each side)
    # Op types left in FP32 by the quantizer (no fused INT8 kernel on the CPU EP; a QDQ pair
    # around them only adds work).
    op_types_to_exclude: tuple[str, ...] = ("ConvTranspose", "Selu")
    # Keep the convolution that reads the graph input FP32: with 3 input channels its INT8 form
    # pays a quantize of the frame and reorders for little arithmetic. Measured on MiniNet
    # (mininet-relu) side by side, 2 threads: 5-7 % lower p50 and CPU at 512x256 and 256x128 on
    # an AMD EPYC Zen 3 without VNNI, 6 % at 512x256 on an AMD EPYC with AVX-512 VNNI; the gate's
    # sensitivity search picked that node first whenever all-INT8 failed. Not for models with
    # SELU (MiniNet v1): the SELU after it would stay a float island.
    input_conv_fp32: bool = False
    extra_options: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["op_types_to_exclude"] = list(self.op_types_to_exclude)
        return d


_X86_EXTRA = {"ActivationSymmetric": False, "WeightSymmetric": True}

PRESETS: dict[str, QuantPreset] = {
    p.name: p
    for p in (
        QuantPreset("avx2", "x86 AVX2 without VNNI (e.g. NUC8/NUC10 i5): U8S8, per-channel, "
                    "reduce_range against VPMADDUBSW saturation; input conv FP32", reduce_range=True,
                    input_conv_fp32=True, extra_options=dict(_X86_EXTRA)),
        QuantPreset("avx-vnni", "x86 AVX2 + AVX-VNNI (Alder Lake and later NUCs): U8S8, per-channel",
                    extra_options=dict(_X86_EXTRA)),
        QuantPreset("avx512-vnni", "x86 AVX-512 VNNI (Tiger Lake, Xeon Cascade Lake+): U8S8, per-channel; "
                    "input conv FP32", input_conv_fp32=True, extra_options=dict(_X86_EXTRA)),
        QuantPreset("amx", "x86 with AMX (Sapphire Rapids+): U8S8, per-channel",
                    extra_options=dict(_X86_EXTRA)),
        QuantPreset("neon", "ARM64 NEON (Raspberry Pi 4/5 class): S8S8 QDQ, per-channel, as ORT "
                    "recommends for ARM", activation_type="int8",
                    extra_options={"ActivationSymmetric": False, "WeightSymmetric": True}),
    )
}

# Safe everywhere on x86: reduce_range costs a little accuracy but never saturates.
DEFAULT_PRESET = "avx2"


def list_presets() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> QuantPreset:
    try:
        return PRESETS[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown quantization preset {name!r}; known: {', '.join(list_presets())}") from None
