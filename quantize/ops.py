"""The per-op decisions of the INT8 tools, in one table (the counterpart of ORT's quantization ``registry.py``).

One row per op type says what the tools do with it: whether the quantizer is given it, whether
its INT8 form rounds (a candidate for keeping FP32), whether it only moves values, how it runs in
an optimised graph, and why it stays FP32 there. An op type not in the table gets
:data:`DEFAULT`, like ORT's registry falls back to its base operator. The readers:
``static`` (``quantize_ops``), ``sensitivity`` (``rounds``), ``selu_approx`` (``drop_qdq``) and
``coverage`` (``int8_kernel``, ``layout``, ``conversion``, ``fp32_reason``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["OpRule", "OPS", "DEFAULT", "rule", "op_types"]


@dataclass(frozen=True)
class OpRule:
    # Handed to quantize_static: the x86/ARM CPU EP fuses it into a QLinear* kernel, or runs it
    # directly on 8-bit data once the Q/DQ around it are dropped (qdq_selector_action_transformer.cc).
    quantize: bool = False
    # Its INT8 form does arithmetic on the codes; data movement (DepthToSpace, Transpose) adds no
    # rounding, so keeping it FP32 only adds conversions (quantize.sensitivity skips it).
    rounds: bool = False
    # Only moves values: ORT runs it on the codes when the DQ before and the Q after match
    # (DropQDQ), so a zero-point change must follow through it (quantize.selu_approx).
    drop_qdq: bool = False
    # In an optimised graph, runs in the precision of its input (quantize.coverage).
    layout: bool = False
    # An optimised-graph kernel that executes on 8-bit data.
    int8_kernel: bool = False
    conversion: bool = False  # QuantizeLinear / DequantizeLinear
    # Why it stays FP32 on ORT's CPU EP when it does (from the QDQ fusion rules).
    fp32_reason: str = "no INT8 kernel for this op on the CPU EP"


DEFAULT = OpRule()

_MOVES = OpRule(quantize=True, drop_qdq=True, layout=True)
_EXCLUDED_OR_S8S8 = "Q/DQ did not fuse: excluded, or S8S8 activations on x86 (use a U8S8 preset)"

OPS: dict[str, OpRule] = {
    # source-graph ops the quantizer is given
    "Conv": OpRule(quantize=True, rounds=True, fp32_reason=(
        "Q/DQ did not fuse: the node was excluded, or int8 (S8S8) activations on x86 where only a "
        "single-consumer tensor is converted to uint8 (use a U8S8 preset)")),
    "Add": OpRule(quantize=True, rounds=True, fp32_reason=(
        "inputs not both 8-bit in one type (S8S8 fan-out on x86, or an excluded producer)")),
    "Mul": OpRule(quantize=True, rounds=True),
    "Concat": OpRule(quantize=True, rounds=True, fp32_reason=(
        "an input is FP32 (S8S8 fan-out on x86, or an excluded producer)")),
    "MatMul": OpRule(quantize=True, rounds=True),
    "Gemm": OpRule(quantize=True, rounds=True),
    "AveragePool": OpRule(quantize=True, rounds=True),
    "GlobalAveragePool": OpRule(quantize=True, rounds=True),
    "Sigmoid": OpRule(quantize=True, rounds=True),
    "LeakyRelu": OpRule(quantize=True, rounds=True),
    "Resize": OpRule(quantize=True, rounds=True, layout=True),
    "Relu": OpRule(quantize=True),
    "Clip": OpRule(quantize=True),
    "MaxPool": OpRule(quantize=True, layout=True),
    "DepthToSpace": OpRule(quantize=True, layout=True, fp32_reason="layout op between FP32 tensors"),
    "Reshape": _MOVES,
    "Transpose": OpRule(quantize=True, drop_qdq=True, layout=True, fp32_reason=(
        "layout op between FP32 tensors (around a node that stayed FP32)")),
    "Slice": OpRule(quantize=True, drop_qdq=True, layout=True, fp32_reason=(
        "crop left in the graph; kept in the precision of its producer")),
    # data movement the quantizer is not given (it keeps its input's precision)
    "Squeeze": OpRule(drop_qdq=True, layout=True),
    "Unsqueeze": OpRule(drop_qdq=True, layout=True),
    "Flatten": OpRule(drop_qdq=True, layout=True),
    "Identity": OpRule(drop_qdq=True, layout=True),
    "SpaceToDepth": OpRule(layout=True),
    "Gather": OpRule(layout=True),
    # no INT8 kernel on the CPU EP: wrapping them in Q/DQ only adds two conversion passes
    "Selu": OpRule(fp32_reason="no INT8 Selu kernel on the CPU EP (not in any QDQ fusion rule): runs FP32 between DQ "
                               "and Q"),
    "ConvTranspose": OpRule(fp32_reason="no fused INT8 ConvTranspose on the CPU EP (only in the XNNPACK EP): runs FP32"),
    # ops of the ORT-optimised graph
    "FusedConv": OpRule(fp32_reason=_EXCLUDED_OR_S8S8),
    "ReorderInput": OpRule(layout=True),
    "ReorderOutput": OpRule(layout=True),
    "QuantizeLinear": OpRule(conversion=True),
    "DequantizeLinear": OpRule(conversion=True),
    **{op: OpRule(int8_kernel=True) for op in (
        "QLinearConv", "QLinearAdd", "QLinearMul", "QLinearConcat", "QLinearMatMul", "QGemm", "QLinearAveragePool",
        "QLinearGlobalAveragePool", "QLinearSigmoid", "QLinearLeakyRelu", "QLinearSoftmax", "ConvInteger",
        "MatMulInteger", "DynamicQuantizeLinear")},
}


def rule(op_type: str) -> OpRule:
    return OPS.get(op_type, DEFAULT)


def op_types(**wanted: bool) -> frozenset[str]:
    """The op types whose rule has every given attribute, e.g. ``op_types(quantize=True)``."""
    return frozenset(op for op, r in OPS.items() if all(getattr(r, k) == v for k, v in wanted.items()))
