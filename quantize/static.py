"""Static INT8 quantization (QDQ) of an exported FP32 model with a named preset.

The FP32 input is first run through ``quant_pre_process`` (ORT basic optimisation + ONNX shape
inference; symbolic shape inference is skipped because it fails on this CNN with a dynamic
batch). Only op types that ORT's CPU EP runs as fused INT8 kernels are quantized: wrapping an
op with no INT8 kernel (ConvTranspose, Selu) in Q/DQ only adds two conversion passes.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import onnx

from quantize.calibration import ArrayReader
from quantize.ops import op_types
from quantize.presets import QuantPreset

__all__ = ["QuantizationError", "INT8_OP_TYPES", "CALIBRATION_METHODS", "calibration_options", "input_convs",
           "preprocess_for_quantization", "quantize_model"]

# The op types quantize_static is given (quantize.ops: the ones the CPU EP runs on 8-bit data).
INT8_OP_TYPES = tuple(sorted(op_types(quantize=True)))


class QuantizationError(RuntimeError):
    """Quantization failed; one-line message."""


def preprocess_for_quantization(fp32_path: str | Path, out_path: str | Path) -> Path:
    from onnxruntime.quantization.shape_inference import quant_pre_process

    try:
        quant_pre_process(str(fp32_path), str(out_path), skip_symbolic_shape=True)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise QuantizationError(f"quant_pre_process failed on {fp32_path}: {first}") from None
    return Path(out_path)


CALIBRATION_METHODS = ("minmax", "percentile", "entropy")
# The calibrator keeps every intermediate tensor of the inputs it has run before it reduces them
# to ranges/histograms (the percentile histograms of 200 MiniNet inputs at 512x256 took 12 GB).
# ``CalibStridedMinMax`` makes quantize_static reduce every ``stride`` inputs and merge, for every
# method. Not ``CalibMaxIntermediateOutputs``: in ORT 1.32 the MinMax calibrator *discards* the
# collected outputs when that limit is reached (calibrate.py, collect_data), so only the last
# N mod limit inputs would set the ranges.
_MAX_STRIDE = 16


def calibration_stride(n: int) -> int:
    """Largest stride <= 16 that divides ``n`` (quantize_static requires n % stride == 0)."""
    return max(d for d in range(1, min(_MAX_STRIDE, max(1, n)) + 1) if n % d == 0) if n > 0 else 1


def calibration_options(method: str, percentile: float, activation_symmetric: bool, n_inputs: int = 0) -> dict:
    """``extra_options`` for the calibrator. ORT's percentile calibrator defaults to a symmetric
    range (-t, t); with asymmetric uint8 activations (post-SELU tensors lie in [-1.76, +big])
    that would waste the codes below the tensor's minimum, so the range follows the activations."""
    if method not in CALIBRATION_METHODS:
        raise QuantizationError(f"unknown calibration method {method!r}; known: {', '.join(CALIBRATION_METHODS)}")
    opts: dict = {"CalibStridedMinMax": calibration_stride(n_inputs)} if n_inputs > 1 else {}
    if method in ("percentile", "entropy"):
        opts["CalibTensorRangeSymmetric"] = bool(activation_symmetric)
    if method == "percentile":
        if not 50.0 < percentile <= 100.0:
            raise QuantizationError(f"calibration percentile must be in (50, 100], got {percentile}")
        opts["CalibPercentile"] = float(percentile)
    return opts


def input_convs(model: onnx.ModelProto) -> list[str]:
    """Names of the Conv nodes that read a graph input directly (the first convolution)."""
    inputs = {i.name for i in model.graph.input} - {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "Conv" and n.input and n.input[0] in inputs]


def quantize_model(fp32_path: str | Path, out_path: str | Path, calibration_inputs, preset: QuantPreset,
                   nodes_to_exclude: list[str] | None = None, input_name: str = "input",
                   preprocessed: str | Path | None = None, calibration_method: str | None = None,
                   percentile: float | None = None, calibration_cache: str | Path | None = None) -> dict:
    """Write the QDQ INT8 model to ``out_path``; returns what was done (for the report).

    ``preprocessed``: where to keep the pre-processed FP32 model (the float reference for the
    per-layer error report); a temporary file when None. ``calibration_method`` /
    ``percentile`` override the preset's. ``calibration_cache``: a JSON file of tensor ranges;
    written on the first call and reused (no calibration run) when it exists, so re-quantizing
    with other ``nodes_to_exclude`` costs seconds (the ranges depend only on the float model, the
    inputs and the method).
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    method_name = calibration_method or preset.calibration_method
    pct = float(percentile if percentile is not None else preset.calibration_percentile)
    cached = calibration_cache is not None and Path(calibration_cache).is_file()
    calib_opts = calibration_options(method_name, pct, bool(preset.extra_options.get("ActivationSymmetric", False)),
                                     0 if cached else len(calibration_inputs or ()))
    if not calibration_inputs and not cached:
        raise QuantizationError("no calibration inputs")
    tmpdir = tempfile.TemporaryDirectory(prefix="edge-quant-")
    try:
        pre = Path(preprocessed) if preprocessed else Path(tmpdir.name) / "pre.onnx"
        preprocess_for_quantization(fp32_path, pre)
        model = onnx.load(str(pre))
        present = {n.op_type for n in model.graph.node}
        # not with SELU: the SELU after an FP32 input conv would stay a float island (no INT8 SELU)
        by_preset = input_convs(model) if preset.input_conv_fp32 and "Selu" not in present else []
        exclude = list(dict.fromkeys([*(nodes_to_exclude or []), *by_preset]))
        ops = sorted((present & set(INT8_OP_TYPES)) - set(preset.op_types_to_exclude))
        qtype = {"uint8": QuantType.QUInt8, "int8": QuantType.QInt8}
        method = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                  "entropy": CalibrationMethod.Entropy}[method_name]
        try:
            quantize_static(
                str(pre), str(out_path), None if cached else ArrayReader(list(calibration_inputs), input_name),
                quant_format=QuantFormat.QDQ, op_types_to_quantize=ops, per_channel=preset.per_channel,
                reduce_range=preset.reduce_range, activation_type=qtype[preset.activation_type],
                weight_type=qtype[preset.weight_type], nodes_to_exclude=exclude,
                calibrate_method=method, extra_options={**preset.extra_options, **calib_opts},
                calibration_cache_path=str(calibration_cache) if calibration_cache is not None else None,
            )
        except Exception as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise QuantizationError(f"quantize_static failed: {first}") from None
    finally:
        tmpdir.cleanup()
    return {"preset": preset.to_dict(), "op_types_quantized": ops, "nodes_excluded": list(nodes_to_exclude or []),
            "nodes_kept_fp32_by_preset": by_preset, "nodes_fp32": exclude,
            "calibration_images": len(calibration_inputs), "calibration_method": method_name,
            **({"calibration_percentile": pct} if method_name == "percentile" else {})}
