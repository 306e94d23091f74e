"""Calibration as quantize_model runs it: every input counts, memory-bounded strides, the
percentile range follows asymmetric activations, and cached ranges re-quantize without inputs."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from quantize.presets import get_preset
from quantize.static import QuantizationError, calibration_options, calibration_stride, quantize_model


def _tiny_conv_model(path):
    """input [1,2,4,4] -> Conv 1x1 (2->2) -> output: the input and output tensors get calibrated."""
    w = numpy_helper.from_array(np.array([[[[1.0]], [[0.5]]], [[[-0.25]], [[1.0]]]], dtype=np.float32), "w")
    b = numpy_helper.from_array(np.zeros(2, dtype=np.float32), "b")
    g = helper.make_graph([helper.make_node("Conv", ["input", "w", "b"], ["output"], name="conv")], "tiny",
                          [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 2, 4, 4])],
                          [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2, 4, 4])], [w, b])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 10
    onnx.save(m, str(path))
    return path


def _input_scale(path) -> float:
    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    q = next(n for n in m.graph.node if n.op_type == "QuantizeLinear" and n.input[0] == "input")
    return float(init[q.input[1]])


def _inputs(n, first_peak):
    rng = np.random.default_rng(0)
    xs = [(rng.random((1, 2, 4, 4), dtype=np.float32) - 0.5) for _ in range(n)]
    xs[0] = xs[0].copy()
    xs[0][0, 0, 0, 0] = first_peak  # only the first input reaches this value
    return xs


@pytest.mark.parametrize("n", [32, 17])  # stride 16 (two windows) and a prime count (stride 1)
def test_every_calibration_input_sets_the_range(tmp_path, n):
    # ORT 1.32's CalibMaxIntermediateOutputs drops the outputs collected before the limit; the
    # strided calibration used here must still see the first input's peak.
    src = _tiny_conv_model(tmp_path / "m.onnx")
    quantize_model(src, tmp_path / "q.onnx", _inputs(n, 10.0), get_preset("avx-vnni"))
    scale = _input_scale(tmp_path / "q.onnx")
    assert scale == pytest.approx((10.0 + 0.5) / 255, rel=0.02)


def test_calibration_stride_divides_the_count_and_is_bounded():
    assert calibration_stride(200) == 10
    assert calibration_stride(64) == 16
    assert calibration_stride(17) == 1
    assert calibration_stride(1) == 1
    for n in range(1, 300):
        s = calibration_stride(n)
        assert n % s == 0 and 1 <= s <= 16


def test_percentile_range_is_asymmetric_for_asymmetric_activations():
    opts = calibration_options("percentile", 99.99, activation_symmetric=False, n_inputs=64)
    assert opts["CalibTensorRangeSymmetric"] is False and opts["CalibPercentile"] == 99.99
    assert opts["CalibStridedMinMax"] == 16
    assert "CalibMaxIntermediateOutputs" not in opts
    assert "CalibTensorRangeSymmetric" not in calibration_options("minmax", 99.99, False, 8)
    with pytest.raises(QuantizationError, match="percentile"):
        calibration_options("percentile", 20.0, False)
    with pytest.raises(QuantizationError, match="unknown calibration method 'kl'"):
        calibration_options("kl", 99.9, False)


def test_percentile_clips_a_rare_peak_that_minmax_keeps(tmp_path):
    src = _tiny_conv_model(tmp_path / "m.onnx")
    xs = _inputs(32, 10.0)
    quantize_model(src, tmp_path / "mm.onnx", xs, get_preset("avx-vnni"))
    quantize_model(src, tmp_path / "pct.onnx", xs, get_preset("avx-vnni"), calibration_method="percentile",
                   percentile=99.0)  # 0.5 % cut per side: the single peak value goes
    assert _input_scale(tmp_path / "pct.onnx") < 0.5 * _input_scale(tmp_path / "mm.onnx")


def test_cached_ranges_requantize_without_inputs(tmp_path):
    # avx-vnni: the model's one conv reads the input, which the avx2 preset would keep FP32
    src = _tiny_conv_model(tmp_path / "m.onnx")
    cache = tmp_path / "ranges.json"
    first = quantize_model(src, tmp_path / "a.onnx", _inputs(8, 3.0), get_preset("avx-vnni"), calibration_cache=cache)
    assert cache.is_file() and first["calibration_method"] == "minmax"
    quantize_model(src, tmp_path / "b.onnx", [], get_preset("avx-vnni"), calibration_cache=cache)
    assert _input_scale(tmp_path / "b.onnx") == _input_scale(tmp_path / "a.onnx")
    with pytest.raises(QuantizationError, match="no calibration inputs"):
        quantize_model(src, tmp_path / "c.onnx", [], get_preset("avx-vnni"))


def test_avx2_preset_keeps_the_input_conv_fp32_and_quantizes_the_next(tmp_path):
    w = numpy_helper.from_array(np.array([[[[1.0]], [[0.5]]], [[[-0.25]], [[1.0]]]], dtype=np.float32), "w")
    w2 = numpy_helper.from_array(np.array([[[[0.5]], [[-1.0]]], [[[1.0]], [[0.25]]]], dtype=np.float32), "w2")
    def save(act, name):
        g = helper.make_graph([helper.make_node("Conv", ["input", "w"], ["mid"], name="first"),
                               helper.make_node(act, ["mid"], ["act"], name="act"),
                               helper.make_node("Conv", ["act", "w2"], ["output"], name="second")], "two",
                              [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 2, 4, 4])],
                              [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2, 4, 4])], [w, w2])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
        m.ir_version = 10
        onnx.save(m, str(tmp_path / name))
        return tmp_path / name

    src = save("Relu", "two.onnx")

    def quantized_weights(path):  # the float weights that reach a conv through a DequantizeLinear
        q = onnx.load(str(path))
        dq_of = {n.output[0]: n.input[0] for n in q.graph.node if n.op_type == "DequantizeLinear"}
        return {n.name: n.input[1] in dq_of for n in q.graph.node if n.op_type == "Conv"}

    info = quantize_model(src, tmp_path / "avx2.onnx", _inputs(4, 1.0), get_preset("avx2"))
    assert info["nodes_kept_fp32_by_preset"] == ["first"] and info["nodes_excluded"] == []
    assert quantized_weights(tmp_path / "avx2.onnx") == {"first": False, "second": True}
    info = quantize_model(src, tmp_path / "vnni.onnx", _inputs(4, 1.0), get_preset("avx-vnni"))
    assert info["nodes_kept_fp32_by_preset"] == []
    assert quantized_weights(tmp_path / "vnni.onnx") == {"first": True, "second": True}
    # with SELU after it (MiniNet v1) the input conv stays INT8: FP32 would leave the SELU a float island
    info = quantize_model(save("Selu", "selu.onnx"), tmp_path / "selu.q.onnx", _inputs(4, 1.0), get_preset("avx2"))
    assert info["nodes_kept_fp32_by_preset"] == []
