"""``edge-export``: checkpoint -> model.onnx (+ model.int8.onnx) + export-report.{json,md}.

Stages, each recorded in the report: export (torch dynamo exporter, opset 18, inline weights,
metadata) -> numerics-preserving graph rewrites (each checked against the raw export) -> parity
against PyTorch on real images -> optional INT8 (calibration on real images, preset, coverage
after ORT optimisation, per-layer error, accuracy gate on a validation folder) -> a quick
2-thread latency of both.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from export.onnx_export import (
    INPUT_NAME, ExportError, build_metadata, check_input_size, export_onnx, random_input, save_model,
    set_metadata,
)
from export.parity import ARGMAX_AGREEMENT_MIN, as_reference_of, compare_logits, onnx_logits, torch_logits
from export.rewrites import apply_rewrites
from quantize.gated import SELU_MODES  # --selu (quantize.gated: what each mode does)

__all__ = ["ExportOptions", "GateFailed", "run_export", "FP32_REWRITES", "INT8_REWRITES", "REWRITE_TOLERANCE",
           "SELU_MODES"]

# Rewrites kept for each precision, each measured side by side (docs/export.md, bench/export.py).
# FP32: folding the crop into ConvTranspose pads pays; fusing the 3-channel separable conv is
# neutral in FP32 (within +-2 %) and the sub-pixel form costs more (NCHWc reorders and
# DepthToSpace eat what col2im saves), so neither ships in FP32. INT8: the sub-pixel phases turn
# the upsamplings into QLinearConvs (all but the full-resolution logits layer, where it loses),
# interleaved by a channels-last reshape instead of DepthToSpace (ORT runs QLinearConv NHWC), and
# the fused first conv saves ~4 %. In mininet-relu the interleave's Relu moves back onto the phase
# Convs, where INT8 fuses it (5 % there; nothing to move in MiniNet v1's Selu graph).
# A two-class model ships its output layer as one binary-logit channel (binary_margin_output):
# the same decisions and probabilities for half that layer's work. bench/export.py: FP32 0.95-0.96x
# the p50; the gated text release's INT8 (first conv FP32) 0.93-0.95x (bench/peers.py --also); an
# all-INT8 graph about even (p50 1.015, CPU 0.98).
FP32_REWRITES = ["fold_crop_into_convtranspose", "binary_margin_output"]
INT8_REWRITES = ["fold_crop_into_convtranspose", "binary_margin_output", "fuse_separable",
                 "convtranspose_to_row_phases_hidden", "relu_before_data_movement"]
# Rewrites only reorder float sums; the bound is relative to the largest logit.
REWRITE_TOLERANCE = 1e-4


class GateFailed(RuntimeError):
    """A parity or accuracy gate failed: outputs and report are written, exit status non-zero."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class ExportOptions:
    checkpoint: Path
    outdir: Path
    int8: bool = False
    calib: Path | None = None
    calib_count: int = 200
    preset: str = "avx2"
    max_iou_drop: float = 1.0
    batch: str = "1"                    # "1", "4", ... or "dynamic"
    input_size: tuple[int, int] | None = None
    val: Path | None = None
    val_ids: str | None = None          # None: every image of --val
    parity_images: int = 8
    latency_runs: int = 30
    exclude_nodes: list[str] = field(default_factory=list)
    auto_exclude: int = 4               # at most this many more nodes kept FP32 while the gate fails
    calib_method: str | None = None     # None: the preset's
    calib_percentile: float | None = None
    selu: str = "auto"                  # INT8 only: one of SELU_MODES
    rewrites: list[str] | None = None   # None: FP32_REWRITES
    int8_rewrites: list[str] | None = None
    log: Any = print


def _batch(spec: str) -> tuple[int, bool]:
    s = str(spec).strip().lower()
    if s in ("dynamic", "dyn", "n", "-1"):
        return 1, True
    try:
        b = int(s)
    except ValueError:
        raise ExportError(f"--batch must be a positive integer or 'dynamic', got {spec!r}") from None
    if b < 1:
        raise ExportError(f"--batch must be >= 1, got {b}")
    return b, False


def _file_mb(path: Path) -> float:
    return round(path.stat().st_size / 2**20, 3)


def _real_inputs(opts: ExportOptions, input_size, count: int) -> tuple[list[np.ndarray], str]:
    """Real images for parity: the validation folder, else the calibration source; random last."""
    from quantize.calibration import CalibrationError, load_calibration_images

    for src in (opts.val, opts.calib):
        if src is None:
            continue
        try:
            folder = Path(src)
            if folder.is_dir() and (folder / "images").is_dir():
                folder = folder / "images"
            return load_calibration_images(folder, count, input_size), str(folder)
        except CalibrationError:
            continue
    return [random_input(input_size, seed=i) for i in range(min(count, 2))], "random (no --val/--calib given)"


def _rewrite_checked(raw: onnx.ModelProto, names: list[str], x: np.ndarray, ref: np.ndarray) -> tuple[onnx.ModelProto, dict]:
    from edge.onnx_session import make_session

    model = onnx.ModelProto()
    model.CopyFrom(raw)
    sites = apply_rewrites(model, names)
    onnx.checker.check_model(model, full_check=True)
    got = make_session(model.SerializeToString()).run(None, {INPUT_NAME: x})[0]
    ref = as_reference_of(ref, got)
    if got.shape != ref.shape:
        raise ExportError(f"graph rewrites {names} changed the output shape {ref.shape} to {got.shape}; please report this model")
    err = float(np.abs(got - ref).max())
    rel = err / max(float(np.abs(ref).max()), 1e-12)
    if rel > REWRITE_TOLERANCE:
        raise ExportError(f"graph rewrites {names} changed the outputs (max |d|={err:.3g}, rel {rel:.3g} > "
                          f"{REWRITE_TOLERANCE}); please report this model")
    return model, {"passes": names, "sites": sites, "max_abs_diff_vs_raw_export": float(f"{err:.3g}"),
                   "relative": float(f"{rel:.3g}"), "tolerance_relative": REWRITE_TOLERANCE,
                   "nodes_before": len(raw.graph.node), "nodes_after": len(model.graph.node)}


def run_export(opts: ExportOptions) -> dict:
    from mininet.checkpoint import load_checkpoint

    log = opts.log
    t0 = time.perf_counter()
    model, meta = load_checkpoint(opts.checkpoint)
    input_size = tuple(opts.input_size) if opts.input_size else tuple(meta["input_size"])
    check_input_size(*input_size)
    batch, dynamic = _batch(opts.batch)
    if opts.selu not in SELU_MODES:
        raise ExportError(f"--selu must be one of {', '.join(SELU_MODES)}, got {opts.selu!r}")
    if opts.int8 and opts.calib is None:
        raise ExportError("--int8 needs --calib DIR_OR_VIDEO (real images to calibrate on)")
    if opts.int8 and not Path(opts.calib).exists():
        from quantize.calibration import CalibrationError
        raise CalibrationError(f"calibration source not found: {opts.calib}")
    opts.outdir.mkdir(parents=True, exist_ok=True)
    if not os.access(opts.outdir, os.W_OK):
        raise ExportError(f"output folder {opts.outdir} is not writable")
    report: dict[str, Any] = {
        "checkpoint": str(opts.checkpoint), "architecture": meta["arch"], "num_classes": meta["num_classes"],
        "class_names": meta["class_names"], "input_size": list(input_size),
        "batch": "dynamic" if dynamic else batch, "model_hash": meta["model_hash"],
        "config_hash": meta.get("config_hash"), "training_metrics": meta.get("metrics", {}),
    }
    import onnxruntime as ort
    import torch
    report["versions"] = {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": ort.__version__}

    # 1. export
    log(f"export: {meta['arch']} ({meta['num_classes']} classes) at {input_size[0]}x{input_size[1]}, "
        f"batch {'dynamic' if dynamic else batch}")
    props = build_metadata(meta, input_size, "fp32")
    raw = export_onnx(model, input_size, props, dynamic_batch=dynamic, batch=batch)
    from edge.onnx_session import make_session
    x_check = random_input(input_size, batch=batch)
    raw_ref = make_session(raw.SerializeToString()).run(None, {INPUT_NAME: x_check})[0]

    # 2. rewrites
    fp32_names = FP32_REWRITES if opts.rewrites is None else opts.rewrites
    fp32_model, rw = _rewrite_checked(raw, fp32_names, x_check, raw_ref)
    report["rewrites_fp32"] = rw
    report["opset"] = fp32_model.opset_import[0].version
    fp32_path = save_model(fp32_model, opts.outdir / "model.onnx")
    report["fp32"] = {"path": str(fp32_path), "size_mb": _file_mb(fp32_path), "nodes": len(fp32_model.graph.node),
                      "op_types": _op_counts(fp32_model)}
    log(f"wrote {fp32_path} ({report['fp32']['size_mb']} MB, rewrites {rw['sites']})")

    # 3. parity against torch on real images (batch 1 for a static batch>1 is tiled)
    inputs, source = _real_inputs(opts, input_size, opts.parity_images)
    feed = [np.repeat(x, batch, axis=0) for x in inputs] if batch > 1 else inputs
    par = compare_logits(torch_logits(model, feed), onnx_logits(make_session(fp32_path), feed))
    par["source"] = source
    par["gate_argmax_agreement_min_pct"] = ARGMAX_AGREEMENT_MIN
    par["passed"] = par["argmax_agreement_pct"] >= ARGMAX_AGREEMENT_MIN
    report["parity_fp32_vs_torch"] = par
    log(f"parity vs torch on {par['images']} images ({source}): max |dlogit| {par['max_abs_logit_diff']:.3g}, "
        f"argmax agreement {par['argmax_agreement_pct']:.3f} %")
    failures: list[tuple[str, int]] = []
    if not par["passed"]:
        failures.append((f"parity gate failed: argmax agreement {par['argmax_agreement_pct']:.3f} % < "
                         f"{ARGMAX_AGREEMENT_MIN} %", 4))

    latency_models = {"fp32": fp32_path}
    if opts.int8:
        _int8_stage(opts, meta, model, raw, x_check, raw_ref, input_size, batch, feed, report, failures,
                    latency_models, log)

    # 5. quick latency, 2 threads, side by side
    from export.timing import measure_side_by_side
    lat_x = random_input(input_size, batch=batch)
    rounds = max(1, opts.latency_runs // 10)
    lat = measure_side_by_side(latency_models, lat_x, rounds=rounds, per_round=10, threads=2, spinning=False)
    if "int8" in lat:
        lat["int8_over_fp32_p50"] = round(lat["int8"]["p50_ms"] / lat["fp32"]["p50_ms"], 3)
        lat["int8_over_fp32_cpu"] = round(lat["int8"]["cpu_ms_per_run"] / lat["fp32"]["cpu_ms_per_run"], 3)
    lat["load_average_1min"] = round(os.getloadavg()[0], 2)
    report["latency"] = lat
    log("latency (2 threads, intra-op spinning off): " + ", ".join(
        f"{k} p50 {v['p50_ms']:.2f} ms (min {v['min_ms']:.2f}, CPU {v['cpu_ms_per_run']:.2f} ms/run)"
        for k, v in lat.items() if isinstance(v, dict)) + f"; load average {lat['load_average_1min']}")
    report["seconds"] = round(time.perf_counter() - t0, 1)
    from export.report import gate_states, write_reports

    report["gates"] = gate_states(report)
    # True only when every gate ran and passed; None when none failed but one did not run.
    report["gates_passed"] = False if failures else (None if "not run" in report["gates"].values() else True)
    report["gate_failures"] = [m for m, _ in failures]

    jpath, mpath = write_reports(report, opts.outdir)
    log(f"wrote {jpath} and {mpath}")
    if failures:
        raise GateFailed("; ".join(m for m, _ in failures), max(c for _, c in failures))
    return report


def _batch_one(model: onnx.ModelProto) -> onnx.ModelProto:
    """The same graph for batch 1 (MiniNet has no shape-dependent ops besides the batch dim)."""
    for vi in list(model.graph.input) + list(model.graph.output):
        d = vi.type.tensor_type.shape.dim[0]
        d.ClearField("dim_param")
        d.dim_value = 1
    del model.graph.value_info[:]
    return model


def _held_out_names(opts: ExportOptions) -> set[str]:
    """Image file names of the validation images (all of --val without --val-ids), so calibrating
    on the same folder never sees them."""
    if opts.val is None:
        return set()
    from mininet.data.icdar2015 import icdar_pairs, parse_id_ranges
    if not opts.val_ids:
        try:
            return {p.name for _, p, _ in icdar_pairs(opts.val)}
        except ValueError:
            return set()
    return {f"img_{i}{ext}" for i in parse_id_ranges(opts.val_ids) for ext in (".jpg", ".png", ".jpeg")}


def _op_counts(model: onnx.ModelProto) -> dict[str, int]:
    import collections
    return dict(collections.Counter(n.op_type for n in model.graph.node).most_common())


def _int8_stage(opts, meta, model, raw, x_check, raw_ref, input_size, batch, feed, report, failures,
                latency_models, log) -> None:
    """Quantize behind the accuracy gate (quantize.gated: SELU approximation first with ``--selu
    auto``, then nodes kept FP32 by measured sensitivity up to ``--auto-exclude``), ship the best
    attempt, and report it: coverage, per-layer error, parity against FP32, the gate's verdict."""
    from edge.onnx_session import make_session
    from quantize.calibration import load_calibration_images
    from quantize.coverage import int8_coverage
    from quantize.gated import passes_gate, quantize_gated
    from quantize.layer_error import layer_errors
    from quantize.presets import get_preset

    preset = get_preset(opts.preset)
    calib = load_calibration_images(opts.calib, opts.calib_count, input_size, exclude=_held_out_names(opts))
    if batch > 1:
        calib = [np.repeat(x, batch, axis=0) for x in calib]
    method = opts.calib_method or preset.calibration_method
    log(f"int8: calibrating on {len(calib)} inputs from {opts.calib} with preset {preset.name}, {method}"
        + (f" {opts.calib_percentile if opts.calib_percentile is not None else preset.calibration_percentile}"
           if method == "percentile" else ""))
    names = INT8_REWRITES if opts.int8_rewrites is None else opts.int8_rewrites
    src_model, rw = _rewrite_checked(raw, names, x_check, raw_ref)
    report["rewrites_int8_source"] = rw
    int8_path = opts.outdir / "model.int8.onnx"
    fp32_path = opts.outdir / "model.onnx"
    if opts.selu == "auto" and opts.val is None:
        log("int8: SELU kept exact: the SELU approximation is only taken where the accuracy gate can accept it "
            "(give --val, or --selu approx)")
    int8_props = build_metadata(meta, input_size, "int8")
    with tempfile.TemporaryDirectory(prefix="edge-export-") as td:
        td = Path(td)
        src = save_model(src_model, td / "int8-source.onnx")
        gated = quantize_gated(
            src, td, calib, preset, float_path=fp32_path, stamp=lambda q, extra: set_metadata(q, int8_props | extra),
            evaluate=(lambda path, label: _evaluate(opts, path, batch, td, label)) if opts.val is not None else None,
            selu=opts.selu, exclude_nodes=opts.exclude_nodes, auto_exclude=opts.auto_exclude,
            max_iou_drop=opts.max_iou_drop, calib_method=opts.calib_method, calib_percentile=opts.calib_percentile,
            log=log)
        attempts, best = gated.attempts, gated.best
        save_model(onnx.load(str(best["path"])), int8_path)  # atomic, one-line error on a full disk
        # Per-layer error of the shipped model on a few real inputs (augmented models output every
        # tensor: memory).
        try:
            le = layer_errors(gated.preprocessed, int8_path, calib[: min(4, len(calib))],
                              quantized_op_types=best["qinfo"]["op_types_quantized"], excluded=best["qinfo"]["nodes_fp32"])
        except Exception as e:  # debugging aid: never fails the export
            le = {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}
    report["selu_mode"] = opts.selu
    report["int8"] = {"path": str(int8_path), "size_mb": _file_mb(int8_path), **best["qinfo"]}
    if opts.val is not None and (opts.auto_exclude or len(attempts) > 1):
        report["int8"]["auto_exclude"] = gated.report(opts.auto_exclude)
    report["layer_error"] = le
    log(f"wrote {int8_path} ({report['int8']['size_mb']} MB)")
    report["coverage"] = int8_coverage(int8_path)
    cov = report["coverage"]
    log(f"int8 coverage after ORT optimisation: {cov['int8_nodes']} nodes INT8, {cov['fp32_nodes']} FP32 "
        f"({', '.join(f'{k} {v}' for k, v in cov['fp32_by_op'].items())}), {cov['qdq_conversion_nodes']} Q/DQ")
    par = compare_logits(onnx_logits(make_session(fp32_path), feed), onnx_logits(make_session(int8_path), feed))
    report["parity_int8_vs_fp32"] = par
    log(f"int8 vs fp32 on {par['images']} images: argmax agreement {par['argmax_agreement_pct']:.2f} %, "
        f"label mIoU {par['label_miou_pct']:.2f} %")
    latency_models["int8"] = int8_path

    # accuracy gate
    if opts.val is None:
        report["accuracy"] = {"skipped": "no --val folder given: the INT8 accuracy gate did not run"}
        log("warning: no --val folder given: the INT8 accuracy gate did not run")
        return
    res = {"fp32": gated.fp32_accuracy, "int8": best["accuracy"]}
    drop, (lo, hi) = best["text_iou_drop_points"], best["text_iou_drop_95"]
    acc = {"folder": str(opts.val), "ids": opts.val_ids, **res, "text_iou_drop_points": drop,
           "text_iou_drop_95": [lo, hi], "rule": "upper end of the 95 % paired bootstrap interval <= max_iou_drop",
           "max_iou_drop": opts.max_iou_drop, "passed": passes_gate(hi, opts.max_iou_drop)}
    report["accuracy"] = acc
    log(f"accuracy: text IoU fp32 {res['fp32']['iou']:.2f} %, int8 {res['int8']['iou']:.2f} % on {res['int8']['images']} "
        f"images (drop {drop:.2f} points, 95 % interval {lo:.2f} to {hi:.2f}, limit {opts.max_iou_drop} on the upper end)")
    if not acc["passed"]:
        tried = len(attempts[-1]["excluded"]) - len(opts.exclude_nodes)
        hint = (f"--auto-exclude {opts.auto_exclude} tried {tried} node(s) in FP32, the shipped attempt keeps "
                f"{len(best['excluded']) - len(opts.exclude_nodes)}; try a larger --auto-exclude, more --calib-count "
                "or --calib-method percentile"
                if opts.auto_exclude else "try --auto-exclude 4, or see layer_error in export-report.md for nodes to exclude")
        failures.append((f"accuracy gate failed: INT8 text IoU drop {drop:.2f} points, 95 % interval up to "
                         f"{hi:.2f} > --max-iou-drop {opts.max_iou_drop} ({hint})", 1))


def _evaluate(opts, path: Path, batch: int, td: Path, label: str) -> dict:
    """Text IoU / precision / recall of one model on the validation images (batch-1 copy for the
    evaluator when the export has a static batch > 1)."""
    from mininet.data.icdar2015 import parse_id_ranges
    from mininet.evaluation import evaluate_folder

    if batch > 1:  # the evaluator feeds one image at a time
        path = save_model(_batch_one(onnx.load(str(path))), td / f"{label}.batch1.onnx")
    r = evaluate_folder(str(path), opts.val, ids=parse_id_ranges(opts.val_ids), threads=2, per_image=True)
    return {k: r[k] for k in ("iou", "precision", "recall", "images", "per_image_counts")}
