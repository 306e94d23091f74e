"""Which nodes of an INT8 model really run in INT8 once ONNX Runtime has optimised it.

A QDQ file only says what the quantizer intended; the CPU EP decides at load time which Q/DQ
groups it fuses into QLinear* kernels. So the model is loaded with the ALL optimisation level,
the optimised graph is saved (a temporary file, never shipped: it holds host-specific NCHWc
layouts) and every compute node is classified.
"""

from __future__ import annotations

import collections
import tempfile
from pathlib import Path

import onnx

from quantize.ops import rule

__all__ = ["int8_coverage"]

def _elem_types(model: onnx.ModelProto) -> dict[str, int]:
    """Element type of every tensor. ORT's contrib ops (NHWC QLinearConv, NCHWc) have no ONNX
    shape inference, so types are propagated through the (topologically sorted) graph here."""
    T = onnx.TensorProto
    types = {}
    for vi in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
        if vi.type.tensor_type.elem_type:
            types[vi.name] = vi.type.tensor_type.elem_type
    for t in model.graph.initializer:
        types[t.name] = t.data_type
    for n in model.graph.node:
        op = n.op_type
        if op == "QuantizeLinear":
            t = types.get(n.input[2], T.UINT8) if len(n.input) > 2 and n.input[2] else T.UINT8
        elif op == "DequantizeLinear":
            t = T.FLOAT
        elif rule(op).int8_kernel:
            t = T.UINT8
            # the output zero point is the last input of QLinear* ops
            zp = n.input[-1] if n.op_type in ("QLinearConv", "QLinearAdd", "QLinearMul") else None
            if zp and zp in types:
                t = types[zp]
        elif rule(op).layout and n.input and n.input[0] in types:
            t = types[n.input[0]]
        else:
            t = types.get(n.output[0], T.FLOAT) if n.output else T.FLOAT
        for o in n.output:
            types[o] = t
    return types


def int8_coverage(model_path: str | Path, threads: int = 2) -> dict:
    """Counts and names: ``int8`` (QLinear kernels and 8-bit data movement), ``fp32`` (compute
    nodes running in float, with the reason), ``conversions`` (Q/DQ nodes left at run time)."""
    from edge.onnx_session import make_session

    with tempfile.TemporaryDirectory(prefix="edge-cov-") as td:
        opt = Path(td) / "optimized.onnx"
        make_session(model_path, threads=threads, optimized_path=str(opt))
        model = onnx.load(str(opt))
    types = _elem_types(model)
    u8 = {onnx.TensorProto.UINT8, onnx.TensorProto.INT8}
    int8_nodes, fp32_nodes, conv_nodes = [], [], []
    for n in model.graph.node:
        op = n.op_type
        if rule(op).conversion:
            conv_nodes.append(n.name)
        elif rule(op).int8_kernel:
            int8_nodes.append((op, n.name))
        elif rule(op).layout:
            if types.get(n.input[0]) in u8:
                int8_nodes.append((op, n.name))
            elif op not in ("ReorderInput", "ReorderOutput"):
                fp32_nodes.append((op, n.name))
        else:
            fp32_nodes.append((op, n.name))
    fp32_by_op = collections.Counter(op for op, _ in fp32_nodes)
    int8_by_op = collections.Counter(op for op, _ in int8_nodes)
    compute = len(int8_nodes) + len(fp32_nodes)
    return {
        "int8_nodes": len(int8_nodes), "fp32_nodes": len(fp32_nodes), "qdq_conversion_nodes": len(conv_nodes),
        "int8_share": round(len(int8_nodes) / compute, 4) if compute else 0.0,
        "int8_by_op": dict(int8_by_op.most_common()), "fp32_by_op": dict(fp32_by_op.most_common()),
        "fp32_reasons": {op: rule(op).fp32_reason for op in fp32_by_op},
        "fp32_node_names": {op: [name for o, name in fp32_nodes if o == op][:20] for op in fp32_by_op},
    }
