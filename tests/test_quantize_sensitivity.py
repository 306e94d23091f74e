"""quantize.sensitivity: the one-node FP32 edit matches what quantize_static writes for
nodes_to_exclude=[node], and the ranking finds the node whose quantization hurts the output."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge.onnx_session import make_session
from quantize.presets import get_preset
from quantize.sensitivity import _excluded_like_ort, node_sensitivity, output_sqnr_db
from quantize.static import quantize_model

OPS = ["Add", "Conv"]


def _net(path):
    """conv_a -> Selu -> conv_b -> add(+ Selu skip) -> conv_c; conv_a's output range is set by a
    rare huge activation, so its uint8 rounding is coarse everywhere else."""
    rng = np.random.default_rng(0)
    w = {k: numpy_helper.from_array(rng.standard_normal(s).astype(np.float32) * 0.5, k) for k, s in (
        ("wa", (4, 2, 3, 3)), ("wb", (4, 4, 1, 1)), ("wc", (2, 4, 3, 3)))}
    b = {k: numpy_helper.from_array(np.zeros(n, np.float32), k) for k, n in (("ba", 4), ("bb", 4), ("bc", 2))}
    nodes = [
        helper.make_node("Conv", ["input", "wa", "ba"], ["a"], name="conv_a", pads=[1, 1, 1, 1]),
        helper.make_node("Selu", ["a"], ["sa"], name="selu_a"),
        helper.make_node("Conv", ["sa", "wb", "bb"], ["b"], name="conv_b"),
        helper.make_node("Add", ["b", "sa"], ["s"], name="add_skip"),
        helper.make_node("Conv", ["s", "wc", "bc"], ["output"], name="conv_c", pads=[1, 1, 1, 1]),
    ]
    g = helper.make_graph(nodes, "net", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 2, 8, 8])],
                          [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2, 8, 8])],
                          list(w.values()) + list(b.values()))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 10
    onnx.save(m, str(path))
    return path


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    d = tmp_path_factory.mktemp("sens")
    src = _net(d / "net.onnx")
    rng = np.random.default_rng(1)
    calib = [(rng.random((1, 2, 8, 8), dtype=np.float32) - 0.5) for _ in range(16)]
    calib[3] = calib[3].copy()
    calib[3][0, :, 4, 4] = 60.0  # one outlier pixel stretches conv_a's output range
    pre, cache = d / "pre.onnx", d / "ranges.json"
    quantize_model(src, d / "q.onnx", calib, get_preset("avx-vnni"), preprocessed=pre, calibration_cache=cache)
    return {"d": d, "src": src, "pre": pre, "cache": cache, "q": d / "q.onnx", "calib": calib}


@pytest.mark.parametrize("node", ["conv_a", "conv_b", "add_skip", "conv_c"])
def test_one_node_edit_matches_requantizing_with_that_node_excluded(quantized, node):
    q = quantized
    quantize_model(q["src"], q["d"] / f"ex-{node}.onnx", [], get_preset("avx-vnni"), nodes_to_exclude=[node],
                   calibration_cache=q["cache"])
    fm, qm = onnx.load(str(q["pre"])), onnx.load(str(q["q"]))
    edited = _excluded_like_ort(qm, fm, node, {n.name for n in fm.graph.node if n.op_type in OPS})
    x = [c for c in q["calib"][:8] if c.max() < 1]
    a = make_session(edited.SerializeToString())
    b = make_session(q["d"] / f"ex-{node}.onnx")
    base = make_session(q["q"])
    ya, yb, y0 = ([s.run(None, {"input": v})[0] for v in x] for s in (a, b, base))
    ref = [make_session(q["pre"]).run(None, {"input": v})[0] for v in x]
    # the same graph (bit-exact on MiniNet; here conv_b differs by 0.07 dB: quant_pre_process merged
    # the two equal zero biases, which the quantizer then splits differently)
    assert output_sqnr_db(ref, ya) == pytest.approx(output_sqnr_db(ref, yb), abs=0.1)
    assert any(not np.array_equal(p, r) for p, r in zip(ya, y0)) or node == "add_skip"


def test_ranking_puts_the_coarsely_rounded_node_first(quantized):
    q = quantized
    x = [c for c in q["calib"] if c.max() < 1][:4]
    r = node_sensitivity(q["pre"], q["q"], x, OPS)
    assert [e["node"] for e in r["ranking"]][0] == "conv_a"
    assert r["ranking"][0]["gain_db"] > 3 and r["ranking"][0]["sqnr_db"] > r["baseline_sqnr_db"]
    gains = [e["gain_db"] for e in r["ranking"]]
    assert gains == sorted(gains, reverse=True)
    skipped = node_sensitivity(q["pre"], q["q"], x, OPS, excluded=["conv_a"])
    assert "conv_a" not in {e["node"] for e in skipped["ranking"]}


def test_output_sqnr():
    r = [np.ones((2, 2), np.float32)]
    assert output_sqnr_db(r, [r[0].copy()]) == float("inf")
    assert output_sqnr_db(r, [r[0] * 1.1]) == pytest.approx(20.0, abs=1e-4)
