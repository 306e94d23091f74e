"""--approx-selu: DQ -> Selu -> Q becomes DQ(scale*gamma) -> LeakyRelu(fitted) -> Q, which ORT
fuses into one QLinearLeakyRelu; exact for x > 0, a fitted line floored by the Q range below."""

from __future__ import annotations

import collections

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge.onnx_session import make_session
from quantize.selu_approx import SELU_ALPHA, SELU_GAMMA, approximate_selu, fit_slope, selu_sites


def _island_model(path, in_scale=0.03, in_zero=170, out_scale=0.02, out_zero=85):
    """input (float) -> Q -> DQ -> Selu -> Q -> DQ -> output: one SELU island as the quantizer writes it
    (output range [-1.70, 3.4]: a calibrated SELU output's minimum lies above -1.758)."""
    inits = [numpy_helper.from_array(np.array(v, dtype=dt), n) for n, v, dt in (
        ("s_in", in_scale, np.float32), ("z_in", in_zero, np.uint8),
        ("s_out", out_scale, np.float32), ("z_out", out_zero, np.uint8))]
    nodes = [helper.make_node("QuantizeLinear", ["input", "s_in", "z_in"], ["xq"], name="q_in"),
             helper.make_node("DequantizeLinear", ["xq", "s_in", "z_in"], ["x"], name="dq_in"),
             helper.make_node("Selu", ["x"], ["y"], name="selu"),
             helper.make_node("QuantizeLinear", ["y", "s_out", "z_out"], ["yq"], name="q_out"),
             helper.make_node("DequantizeLinear", ["yq", "s_out", "z_out"], ["output"], name="dq_out")]
    g = helper.make_graph(nodes, "island", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 4, 8, 8])],
                          [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 4, 8, 8])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 10
    onnx.save(m, str(path))
    return path


def test_fitted_slope_beats_the_derivative_at_zero_and_keeps_the_positive_side_exact():
    site = {"in_scale": 0.03, "in_zero": 170, "out_scale": 0.02, "out_zero": 85, "dtype": np.uint8,
            "alpha": SELU_ALPHA, "gamma": SELU_GAMMA}
    slope, err, err_alpha, zero = fit_slope(site)
    assert 0 < slope < SELU_ALPHA and err < err_alpha and zero == 85
    # weights only on the positive codes: the slope does not matter there, only rounding is left
    w = np.zeros(256)
    w[171:] = 1
    _, err_pos, err_pos_alpha, _ = fit_slope(site, w)
    assert err_pos == err_pos_alpha < 0.5


def test_island_becomes_one_fused_lookup_close_to_selu(tmp_path):
    src = _island_model(tmp_path / "island.onnx")
    rng = np.random.default_rng(0)
    inputs = [(rng.standard_normal((1, 4, 8, 8)) * 1.5).astype(np.float32) for _ in range(4)]
    assert len(selu_sites(onnx.load(str(src)))) == 1
    info = approximate_selu(src, tmp_path / "leaky.onnx", inputs)
    assert info["nodes"] == 1 and 0 < info["sites"][0]["slope_over_alpha"] < 1
    m = onnx.load(str(tmp_path / "leaky.onnx"))
    ops = collections.Counter(n.op_type for n in m.graph.node)
    assert ops["Selu"] == 0 and ops["LeakyRelu"] == 1
    # ORT fuses the DQ -> LeakyRelu -> Q group into its uint8 table kernel
    opt = tmp_path / "opt.onnx"
    make_session(tmp_path / "leaky.onnx", optimized_path=str(opt))
    fused = collections.Counter(n.op_type for n in onnx.load(str(opt)).graph.node)
    assert fused["QLinearLeakyRelu"] == 1 and fused["LeakyRelu"] == 0
    x = np.linspace(-6, 4, 256, dtype=np.float32).reshape(1, 4, 8, 8)
    exact = make_session(src).run(None, {"input": x})[0]
    approx = make_session(tmp_path / "leaky.onnx").run(None, {"input": x})[0]
    xq = np.clip(np.rint(x / 0.03) + 170, 0, 255)
    pos = xq > 170
    np.testing.assert_array_equal(approx[pos], exact[pos])  # x > 0: bit-exact codes
    # floored like SELU: at the calibrated minimum, or higher where the fit raised the floor
    raised = info["sites"][0].get("floor_raised_codes", 0)
    assert exact.min() == pytest.approx(-1.70) and 0 <= raised < 85 / 2
    assert approx.min() == pytest.approx(-1.70 + 0.02 * raised)
    # the worst gap of the two-segment stand-in, near its knee (0.28 with the floor left at -1.70)
    assert np.abs(approx - exact).max() <= 0.25
    # on inputs distributed like the calibration ones the mean gap is ~2 codes (0.02 each); the
    # slope of SELU at 0- (s = alpha) gives ~0.13, the fitted slope without the floor ~0.059
    xs = (rng.standard_normal((1, 4, 8, 8)) * 1.5).astype(np.float32)
    gap = make_session(tmp_path / "leaky.onnx").run(None, {"input": xs})[0] - make_session(src).run(None, {"input": xs})[0]
    assert np.abs(gap).mean() <= 0.05


def test_model_without_islands_is_left_alone(tmp_path):
    g = helper.make_graph([helper.make_node("Selu", ["input"], ["output"], name="selu")], "plain",
                          [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 2])],
                          [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    onnx.save(m, str(tmp_path / "p.onnx"))
    assert approximate_selu(tmp_path / "p.onnx", tmp_path / "o.onnx", [np.zeros((1, 2), np.float32)])["nodes"] == 0
    assert [n.op_type for n in onnx.load(str(tmp_path / "o.onnx")).graph.node] == ["Selu"]


def test_a_raised_floor_follows_through_a_slice_so_ort_still_drops_its_qdq(tmp_path):
    """The residual slice of a SELU output (MiniNet's decoder module) reads the island's codes via
    DQ -> Slice -> Q with the same scale and zero point; when the fit lowers the island's zero point
    that Q must follow, else ORT keeps the Slice in float between two conversions."""
    from quantize.selu_approx import _set_zero_point

    inits = [numpy_helper.from_array(np.array(v, dtype=dt), n) for n, v, dt in (
        ("s", 0.02, np.float32), ("z", 85, np.uint8), ("s2", 0.05, np.float32),
        ("st", [0], np.int64), ("en", [2], np.int64), ("ax", [1], np.int64))]
    nodes = [helper.make_node("QuantizeLinear", ["input", "s", "z"], ["yq"], name="q_island"),
             helper.make_node("DequantizeLinear", ["yq", "s", "z"], ["y"], name="dq"),
             helper.make_node("Slice", ["y", "st", "en", "ax"], ["ys"], name="slice"),
             helper.make_node("QuantizeLinear", ["ys", "s", "z"], ["ysq"], name="q_slice"),
             helper.make_node("DequantizeLinear", ["ysq", "s", "z"], ["out_slice"], name="dq_slice"),
             helper.make_node("Slice", ["y", "st", "en", "ax"], ["yo"], name="slice_other"),
             helper.make_node("QuantizeLinear", ["yo", "s2", "z"], ["yoq"], name="q_other"),  # another scale
             helper.make_node("DequantizeLinear", ["yoq", "s2", "z"], ["out_other"], name="dq_other")]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 4, 8, 8])],
                          [helper.make_tensor_value_info(o, TensorProto.FLOAT, [1, 2, 8, 8])
                           for o in ("out_slice", "out_other")], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 10
    _set_zero_point(m.graph, "q_island", 80, np.uint8, "z_raised")
    zp = {n.name: n.input[2] for n in m.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")}
    assert zp["q_island"] == zp["dq"] == zp["q_slice"] == zp["dq_slice"] == "z_raised"
    assert zp["q_other"] == zp["dq_other"] == "z"  # a Q with another scale is a real requantization
    onnx.save(m, str(tmp_path / "m.onnx"))
    opt = tmp_path / "opt.onnx"
    make_session(tmp_path / "m.onnx", optimized_path=str(opt))
    ops = collections.Counter(n.op_type for n in onnx.load(str(opt)).graph.node)
    # the matched slice runs on the codes: only the other branch and the outputs still convert
    assert ops["QuantizeLinear"] == 2 and ops["Slice"] == 2
