"""Which quantized node costs the most accuracy: measured, one node at a time.

The per-layer SQNR tables (``layer_error``) say where a tensor is rounded coarsely, not whether
the network's output cares: on the shipped MiniNet text model the node whose quantization hurt
the output most (the first convolution, on the image) was not among the ten lowest-SQNR
tensors. So each quantized node is tried in FP32 alone: the QDQ model is edited the way
``nodes_to_exclude`` would have written it (float weights, and the Q/DQ pairs only that node
needed removed; cheaper than re-quantizing per node) and its logits are compared with the FP32
model's on a few calibration images (never the validation images: the accuracy gate is judged
on those). Rank = output SQNR gained, highest first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx

from quantize.ops import rule

__all__ = ["output_sqnr_db", "node_sensitivity"]

def output_sqnr_db(reference: list[np.ndarray], outputs: list[np.ndarray]) -> float:
    """10 log10(signal / error) over all inputs (inf when equal)."""
    sig = sum(float(np.square(r, dtype=np.float64).sum()) for r in reference)
    err = sum(float(np.square(r.astype(np.float64) - o).sum()) for r, o in zip(reference, outputs))
    return float("inf") if err == 0 else 10.0 * np.log10(max(sig, 1e-30) / err)


def _excluded_like_ort(qdq: onnx.ModelProto, float_model: onnx.ModelProto, name: str,
                       quantized: set[str]) -> onnx.ModelProto | None:
    """A copy of ``qdq`` as ``quantize_static(nodes_to_exclude=[name])`` would write it, by graph
    surgery (seconds saved per candidate). ORT's QDQ quantizer rules, observed on 1.32: an excluded
    node gets float weights; a tensor keeps its Q/DQ pair while any other quantized node produces
    or reads it, else it is float; so only the excluded node's private inputs and outputs lose
    their rounding. ``quantized``: names of the nodes the quantizer handles (op types it was given).
    None when ``name`` is not in both models."""
    fnode = next((n for n in float_model.graph.node if n.name == name), None)
    if fnode is None:
        return None
    m = onnx.ModelProto()
    m.CopyFrom(qdq)
    g = m.graph
    qnode = next((n for n in g.node if n.name == name), None)
    if qnode is None or len(qnode.input) != len(fnode.input) or len(qnode.output) != len(fnode.output):
        return None
    fg = float_model.graph
    finits = {t.name: t for t in fg.initializer}
    fprod = {o: n.name for n in fg.node for o in n.output}
    fcons: dict[str, list[str]] = {}
    for n in fg.node:
        for i in n.input:
            fcons.setdefault(i, []).append(n.name)
    others = quantized - {name}
    have_init = {t.name for t in g.initializer}
    values = {o for n in g.node for o in n.output} | {i.name for i in g.input}

    def still_quantized(t: str) -> bool:
        return fprod.get(t) in others or any(c in others for c in fcons.get(t, []))

    producer = {o: n for n in g.node for o in n.output}
    taken = have_init | values
    for k, fi in enumerate(fnode.input):
        p = producer.get(qnode.input[k])
        if not fi or p is None or p.op_type != "DequantizeLinear":
            continue  # already float
        if fi in finits:  # a weight or bias: float (pre-processing may have merged equal ones, so a
            fresh = fi    # quantized copy can carry the float name: give the float one its own)
            while fresh in taken:
                fresh += "_float"
            t = onnx.TensorProto()
            t.CopyFrom(finits[fi])
            t.name = fresh
            g.initializer.append(t)
            taken.add(fresh)
            qnode.input[k] = fresh
        elif fi in values and not still_quantized(fi):
            qnode.input[k] = fi
    # Outputs no other quantized node reads: their readers take the float tensor (skip Q -> DQ).
    q_of = {n.input[0]: n for n in g.node if n.op_type == "QuantizeLinear"}
    graph_outputs = {o.name for o in g.output}
    for k, fo in enumerate(fnode.output):
        t = qnode.output[k]
        q = q_of.get(t)
        if q is None or any(c in others for c in fcons.get(fo, [])):
            continue
        dqs = [n for n in g.node if n.op_type == "DequantizeLinear" and n.input[0] == q.output[0]]
        for dq in dqs:
            if dq.output[0] in graph_outputs:  # the model output itself: the node writes it again
                qnode.output[k] = dq.output[0]
        for dq in dqs:
            for n in g.node:
                for j, i in enumerate(n.input):
                    if i == dq.output[0] and n is not q:
                        n.input[j] = qnode.output[k]
        if qnode.output[k] != t:
            for n in [q, *dqs]:
                g.node.remove(n)
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    while True:  # drop the Q/DQ nodes nothing reads any more
        dead = [n for n in g.node if n.op_type in ("QuantizeLinear", "DequantizeLinear") and n.output[0] not in used]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
        used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    return m


def node_sensitivity(float_path: str | Path, int8_path: str | Path, inputs, quantized_op_types,
                     excluded: list[str] | None = None, input_name: str = "input", threads: int = 2) -> dict:
    """Output SQNR of the INT8 model with each quantized node (of ``quantized_op_types``, not in
    ``excluded``) additionally kept FP32, one at a time.

    ``float_path``: the pre-processed float model the INT8 one was quantized from (same node
    names). Returns ``baseline_sqnr_db`` and ``ranking``: [{node, op_type, sqnr_db, gain_db}],
    largest gain first.
    """
    from edge.onnx_session import make_session

    float_model = onnx.load(str(float_path))
    qdq = onnx.load(str(int8_path))
    fs = make_session(float_model.SerializeToString(), threads=threads)
    ref = [fs.run(None, {input_name: x})[0] for x in inputs]

    def sqnr(model_bytes) -> float:
        s = make_session(model_bytes, threads=threads)
        return output_sqnr_db(ref, [s.run(None, {input_name: x})[0] for x in inputs])

    base = sqnr(qdq.SerializeToString())
    ops = set(quantized_op_types)
    skip = set(excluded or ())
    quantized = {n.name for n in float_model.graph.node if n.op_type in ops and n.name not in skip}
    op_type = {n.name: n.op_type for n in float_model.graph.node}
    ranking = []
    for name in sorted(quantized, key=[n.name for n in float_model.graph.node].index):
        if not rule(op_type[name]).rounds:  # data movement adds no rounding (quantize.ops)
            continue
        m = _excluded_like_ort(qdq, float_model, name, quantized)
        if m is None:
            continue
        v = sqnr(m.SerializeToString())
        ranking.append({"node": name, "op_type": op_type[name], "sqnr_db": round(v, 3), "gain_db": round(v - base, 3)})
    ranking.sort(key=lambda r: -r["gain_db"])
    return {"baseline_sqnr_db": round(base, 3), "images": len(inputs), "ranking": ranking}
