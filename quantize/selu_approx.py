"""Opt-in INT8 speed-up: each SELU island becomes one uint8 lookup (QLinearLeakyRelu), approximately.

ORT's CPU EP has no INT8 SELU: in the QDQ model every ``DQ -> Selu -> Q`` runs as three float
passes (a quarter to a third of the INT8 model's kernel time). It does fuse ``DQ -> LeakyRelu ->
Q`` into ``com.microsoft.QLinearLeakyRelu``, a 256-entry table on the 8-bit codes. SELU is

    selu(x) = g * x                      for x > 0
            = g * a * (exp(x) - 1)       for x <= 0, saturating at -g*a ~ -1.758

and ``g * LeakyRelu(x, s) = LeakyRelu(g * x, s)``, so folding ``g`` into the input
DequantizeLinear scale makes the positive side exact. The negative side becomes a line of slope
``g * s`` that the following Q's calibrated range floors at the tensor's observed minimum (code 0):
a piecewise-linear stand-in for the exponential. Per node, ``s`` and the floor are fitted: the
floor may be raised by lowering the output zero point (same scale, so the range only gains
headroom above; the Q and every DQ of that tensor get the new zero point), and the table's
output values are compared with the float SELU, squared error in output codes weighted by how
often each input code occurs on the calibration images. On the shipped text model the fitted
floor brought the mean RMS error from 1.9 to 1.4 codes and the argmax agreement with FP32 from
99.0 to 99.5 % (exact INT8: 99.8 %). The result is an approximation of the trained network, so
the accuracy gate decides whether it ships.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from quantize.ops import rule

__all__ = ["selu_sites", "fit_slope", "approximate_selu", "SELU_ALPHA", "SELU_GAMMA"]

SELU_ALPHA = 1.67326319217681884765625   # ONNX Selu defaults
SELU_GAMMA = 1.05070102214813232421875
_FACTORS = np.round(np.arange(0.05, 1.0001, 0.01), 2)  # s / alpha tried per node


def _scalar(init: dict, name: str):
    t = init.get(name)
    if t is None:
        return None
    a = numpy_helper.to_array(t)
    return a if a.size == 1 else None


def selu_sites(model: onnx.ModelProto) -> list[dict]:
    """Every ``DequantizeLinear -> Selu -> QuantizeLinear`` with per-tensor (scalar) parameters."""
    g = model.graph
    init = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    consumers: dict[str, list] = collections.defaultdict(list)
    for n in g.node:
        for i in n.input:
            consumers[i].append(n)
    outputs = {o.name for o in g.output}
    sites = []
    for n in g.node:
        if n.op_type != "Selu" or n.output[0] in outputs:
            continue
        dq, qs = producer.get(n.input[0]), consumers[n.output[0]]
        if dq is None or dq.op_type != "DequantizeLinear" or len(qs) != 1 or qs[0].op_type != "QuantizeLinear":
            continue
        q = qs[0]
        if len(dq.input) < 3 or len(q.input) < 3:
            continue
        vals = [_scalar(init, dq.input[1]), _scalar(init, dq.input[2]), _scalar(init, q.input[1]),
                _scalar(init, q.input[2])]
        if any(v is None for v in vals):
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        sites.append({"node": n.name, "dq": dq.name, "quant": q.name, "codes": dq.input[0], "in_scale": float(vals[0]),
                      "in_zero": int(vals[1]), "out_scale": float(vals[2]), "out_zero": int(vals[3]),
                      "dtype": vals[1].dtype, "alpha": float(attrs.get("alpha", SELU_ALPHA)),
                      "gamma": float(attrs.get("gamma", SELU_GAMMA))})
    return sites


def _code_range(dtype) -> np.ndarray:
    info = np.iinfo(dtype)
    return np.arange(info.min, info.max + 1)


def fit_slope(site: dict, weights: np.ndarray | None = None, fit_floor: bool = False) -> tuple[float, float, float, int]:
    """(s, rms error with s, rms error with s = alpha, output zero point) for one site, errors in
    output codes against the float SELU; ``weights``: the input code histogram (uniform when None).
    ``fit_floor``: also try raising the floor (a lower output zero point: the Q range keeps its
    scale and gains headroom above), which lets the line bend off earlier like the exponential.

    Every (zero point, factor) pair is scored at once: the rounded line does not depend on the
    zero point, only its clipping does (a Python loop over the pairs took 0.6 s a site)."""
    info = np.iinfo(site["dtype"])
    c = _code_range(site["dtype"])
    lo = int(info.min)
    w = np.ones(c.size) if weights is None or weights.sum() <= 0 else np.asarray(weights, dtype=np.float64)
    x = site["in_scale"] * (c - site["in_zero"])
    g, a = site["gamma"], site["alpha"]
    exact = np.where(x > 0, g * x, g * a * np.expm1(np.minimum(x, 0.0))) / site["out_scale"]
    z0 = site["out_zero"]
    zeros = np.arange(z0, max(lo, z0 - (z0 - lo) // 2) - 1, -1) if fit_floor else np.array([z0])

    def rms(factors: np.ndarray, zs: np.ndarray) -> np.ndarray:
        """(len(zs), len(factors)) rms errors; z-major like the search order (ties: the first)."""
        line = np.rint(np.where(x > 0, g * x, g * a * factors[:, None] * x) / site["out_scale"])
        z = zs[:, None, None]
        y = np.clip(line[None] + z, info.min, info.max) - z
        return np.sqrt((w * (y - exact) ** 2).sum(axis=-1) / w.sum())

    err = rms(_FACTORS, zeros)
    zi, fi = np.unravel_index(int(np.argmin(err)), err.shape)
    return (float(a * _FACTORS[fi]), float(err[zi, fi]), float(rms(np.array([1.0]), np.array([z0]))[0, 0]),
            int(zeros[zi]))


def _code_histograms(model: onnx.ModelProto, sites: list[dict], inputs, input_name: str) -> dict[str, np.ndarray]:
    from edge.onnx_session import make_session

    m = onnx.ModelProto()
    m.CopyFrom(model)
    have = {o.name for o in m.graph.output}
    names = list(dict.fromkeys(s["codes"] for s in sites))
    for s in sites:
        if s["codes"] not in have:
            have.add(s["codes"])
            m.graph.output.append(helper.make_tensor_value_info(
                s["codes"], helper.np_dtype_to_tensor_dtype(np.dtype(s["dtype"])), None))
    sess = make_session(m.SerializeToString(), 2, optimization="disable")  # the codes as the QDQ file has them
    offset = {s["codes"]: -int(np.iinfo(s["dtype"]).min) for s in sites}
    size = {s["codes"]: _code_range(s["dtype"]).size for s in sites}
    hist = {n: np.zeros(size[n]) for n in names}
    for x in inputs:
        for n, v in zip(names, sess.run(names, {input_name: x})):
            hist[n] += np.bincount(v.ravel().astype(np.int64) + offset[n], minlength=size[n])
    return hist




def _set_zero_point(g, q_name: str, zero: int, dtype, new_name: str) -> None:
    """Give the tensor quantized by node ``q_name`` a new zero point, in its Q and every DQ reading it.

    A data-movement op between that DQ and a Q with the old scale and zero point (e.g. the slice
    of a residual) gets the new zero point on its Q too: with the pair unequal ORT could not drop
    it, and the op would run in float between two conversions. The values are the same (they are
    already floored at the new code 0)."""
    init = {t.name: t for t in g.initializer}
    g.initializer.append(numpy_helper.from_array(np.array(zero, dtype=dtype), new_name))
    consumers: dict[str, list] = collections.defaultdict(list)
    for n in g.node:
        for i in n.input:
            consumers[i].append(n)

    def params(node):
        return tuple(float(numpy_helper.to_array(init[i])) if i in init else None for i in node.input[1:3])

    todo, done = [next(n for n in g.node if n.name == q_name)], set()
    while todo:
        q = todo.pop()
        if q.name in done:
            continue
        done.add(q.name)
        old = params(q)
        q.input[2] = new_name
        for dq in consumers[q.output[0]]:
            if dq.op_type != "DequantizeLinear":
                continue
            dq.input[2] = new_name
            for op in consumers[dq.output[0]]:
                after = consumers[op.output[0]] if rule(op.op_type).drop_qdq else []
                if after and all(n.op_type == "QuantizeLinear" and len(n.input) > 2 and params(n) == old for n in after):
                    todo += after


def approximate_selu(in_path: str | Path, out_path: str | Path, inputs, input_name: str = "input",
                     max_inputs: int = 16, fit_floor: bool = True) -> dict:
    """Rewrite every SELU island of the QDQ model ``in_path`` into ``DQ(scale * gamma) -> LeakyRelu(s)
    -> Q`` with ``s`` fitted on up to ``max_inputs`` of ``inputs``; returns the per-node fit."""
    model = onnx.load(str(in_path))
    sites = selu_sites(model)
    if not sites:
        onnx.save(model, str(out_path))
        return {"nodes": 0, "sites": []}
    hist = _code_histograms(model, sites, list(inputs)[:max_inputs], input_name)
    g = model.graph
    by_name = {n.name: n for n in g.node}
    report = []
    for s in sites:
        slope, err, err_alpha, zero = fit_slope(s, hist[s["codes"]], fit_floor and bool(s["quant"]))
        if zero != s["out_zero"] and s["quant"]:
            _set_zero_point(g, s["quant"], zero, s["dtype"], f"{s['node']}_out_zero_raised_floor")
        selu, dq = by_name[s["node"]], by_name[s["dq"]]
        scale = numpy_helper.from_array(np.array(s["in_scale"] * s["gamma"], dtype=np.float32),
                                        f"{s['node']}_in_scale_x_gamma")
        g.initializer.append(scale)
        new_dq = helper.make_node("DequantizeLinear", [s["codes"], scale.name, dq.input[2]],
                                  [f"{s['node']}_in_x_gamma"], name=f"{s['node']}_dq_x_gamma")
        new_dq.attribute.extend(a for a in dq.attribute)
        leaky = helper.make_node("LeakyRelu", [new_dq.output[0]], [selu.output[0]],
                                 name=f"{s['node']}_as_leakyrelu", alpha=slope)
        i = list(g.node).index(selu)
        g.node.remove(selu)
        g.node.insert(i, leaky)
        g.node.insert(i, new_dq)
        report.append({"node": s["node"], "slope": round(slope, 4), "slope_over_alpha": round(slope / s["alpha"], 2),
                       "rms_code_error": round(err, 3), "rms_code_error_at_alpha": round(err_alpha, 3),
                       **({"floor_raised_codes": s["out_zero"] - zero} if zero != s["out_zero"] else {})})
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    for n in [n for n in g.node if n.op_type == "DequantizeLinear" and n.output[0] not in used]:
        g.node.remove(n)
    live = {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name not in live]:
        g.initializer.remove(t)
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))
    errs = [r["rms_code_error"] for r in report]
    return {"nodes": len(report), "mean_rms_code_error": round(float(np.mean(errs)), 3),
            "max_rms_code_error": round(float(np.max(errs)), 3), "sites": report}
