"""Per-layer quantization error with ONNX Runtime's ``qdq_loss_debug`` tools.

For every quantized activation tensor: SQNR (dB, higher is better) of the INT8 model's value
against the FP32 model's value on the same inputs (``xmodel_err``, error accumulated up to that
layer) and of the tensor against its own Q->DQ round trip (``qdq_err``, the error this layer's
quantization adds). Weights get their own SQNR. The worst layers are the candidates for
``nodes_to_exclude``.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

__all__ = ["layer_errors", "exclusion_candidates"]


def _finite(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return round(v, 2) if math.isfinite(v) else None


def exclusion_candidates(fp32_path: str | Path, rows: list[dict], quantized_op_types=None,
                         already: set[str] | frozenset = frozenset()) -> list[dict]:
    """Quantized nodes ranked by how much their tensors lose to their own Q/DQ round trip
    (lowest ``qdq_sqnr_db`` first): keeping such a node FP32 removes that rounding.

    A tensor maps to its producer when the producer is quantized (a Conv/Add/Concat output), else
    to its quantized consumers (a Selu output is quantized only for the Conv reading it): naming
    a node that was never quantized would change nothing. Each node appears once, with its worst
    tensor. ``already``: nodes excluded before (left out)."""
    import onnx

    graph = onnx.load(str(fp32_path), load_external_data=False).graph
    op_types = set(quantized_op_types) if quantized_op_types is not None else None
    quantizable = {n.name: n.op_type for n in graph.node
                   if n.name and (op_types is None or n.op_type in op_types)}
    producer = {o: n.name for n in graph.node for o in n.output}
    consumers: dict[str, list[str]] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n.name)
    out, seen = [], set(already)
    for r in sorted((r for r in rows if r.get("qdq_sqnr_db") is not None), key=lambda r: r["qdq_sqnr_db"]):
        t = r["tensor"]
        nodes = [producer[t]] if producer.get(t) in quantizable else [c for c in consumers.get(t, []) if c in quantizable]
        for name in nodes:
            if name in seen:
                continue
            seen.add(name)
            out.append({"node": name, "op_type": quantizable[name], "tensor": t, "qdq_sqnr_db": r["qdq_sqnr_db"],
                        "xmodel_sqnr_db": r.get("xmodel_sqnr_db")})
    return out


def layer_errors(fp32_path: str | Path, int8_path: str | Path, inputs, input_name: str = "input",
                 worst: int = 12, quantized_op_types=None, excluded: list[str] | None = None) -> dict:
    """``fp32_path`` must be the float model the INT8 one was quantized from (same tensor names).
    ``quantized_op_types``: the op types the quantizer was given (exclusion candidates are only
    nodes of these types); all when None. ``excluded``: nodes already kept FP32 (not candidates)."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations, compute_activation_error, compute_weight_error, create_activation_matching,
        create_weight_matching, modify_model_output_intermediate_tensors,
    )

    from quantize.calibration import ArrayReader

    with tempfile.TemporaryDirectory(prefix="edge-qdqdbg-") as td:
        fa, qa = Path(td) / "fp32_aug.onnx", Path(td) / "int8_aug.onnx"
        modify_model_output_intermediate_tensors(str(fp32_path), str(fa))
        modify_model_output_intermediate_tensors(str(int8_path), str(qa))
        f_acts = collect_activations(str(fa), ArrayReader(list(inputs), input_name))
        q_acts = collect_activations(str(qa), ArrayReader(list(inputs), input_name))
    matched = create_activation_matching(q_acts, f_acts)
    act = compute_activation_error(matched)
    rows = []
    for name, errs in act.items():
        rows.append({"tensor": name, "xmodel_sqnr_db": _finite(errs.get("xmodel_err")),
                     "qdq_sqnr_db": _finite(errs.get("qdq_err"))})
    rows.sort(key=lambda r: (r["xmodel_sqnr_db"] is None, r["xmodel_sqnr_db"] if r["xmodel_sqnr_db"] is not None else 0))
    candidates = exclusion_candidates(fp32_path, rows, quantized_op_types, set(excluded or ()))
    suggest = [c["node"] for c in candidates[:3]]
    w = compute_weight_error(create_weight_matching(str(fp32_path), str(int8_path)))
    wrows = sorted(({"weight": k, "sqnr_db": _finite(v)} for k, v in w.items()),
                   key=lambda r: (r["sqnr_db"] is None, r["sqnr_db"] or 0))
    return {"activations": len(rows), "worst_activations": rows[:worst], "weights": len(wrows),
            "suggested_exclude_nodes": suggest, "exclusion_candidates": candidates[:worst],
            "worst_weights": wrows[:worst],
            "median_xmodel_sqnr_db": _finite(_median([r["xmodel_sqnr_db"] for r in rows]))}


def _median(vals):
    vals = sorted(v for v in vals if v is not None)
    return vals[len(vals) // 2] if vals else None
