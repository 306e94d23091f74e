"""``edge-export CHECKPOINT -o OUTDIR [--int8] ...``: see docs/export.md and docs/cli.md.

Every option and input (the checkpoint, the calibration source, the validation folder, the
output folder) is checked before the slow FP32 export starts. Progress and notes go to stderr;
the result (a summary, or the whole report with ``--json``) to stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from edge import cli

__all__ = ["main", "build_parser"]

PROG = "edge-export"
TRAIN_EXTRA = ("torch", "onnx", "onnxscript")


def size_arg(text: str) -> tuple[int, int]:
    """argparse type for ``WxH`` (e.g. 512x256)."""
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH like 512x256, got {text!r}") from None


def _selu_modes() -> tuple[str, ...]:
    try:
        from quantize.gated import SELU_MODES  # needs onnx: absent on the drone install

        return SELU_MODES
    except ImportError:
        return ("auto", "approx", "exact")


def build_parser() -> cli.Parser:
    p = cli.make_parser(PROG, (
        "Export a MiniNet Edge checkpoint to ONNX (model.onnx), optionally INT8 (model.int8.onnx), "
        "with parity, coverage and accuracy checks in export-report.{json,md}. Needs the [train] extra."))
    p.add_argument("checkpoint", type=Path, help="training checkpoint (.pt)")
    cli.add_out(p, "output folder (required)", type=Path)
    cli.add_alias(p, "--outdir", dest="out", type=Path)  # the spelling before -o/--out
    p.add_argument("--int8", action="store_true", help="also write a statically quantized model.int8.onnx")
    p.add_argument("--calib", type=Path, help="calibration images: a folder of images or a video file "
                                              "(required with --int8)")
    p.add_argument("--calib-count", type=int, default=200,
                   help="calibration images/frames, spread over the source (default 200)")
    p.add_argument("--calib-method", choices=["minmax", "percentile", "entropy"],
                   help="activation range calibration (default: the preset's, minmax)")
    p.add_argument("--calib-percentile", type=float,
                   help="with --calib-method percentile: share of values kept inside the range (default 99.99)")
    p.add_argument("--preset", default="avx2", help="quantization preset (quantize.presets; default avx2)")
    p.add_argument("--max-iou-drop", type=float, default=1.0,
                   help="accuracy gate: largest allowed FP32->INT8 text IoU drop in points, applied to the upper end "
                        "of its 95 %% paired bootstrap interval over the --val images (default 1.0)")
    p.add_argument("--batch", default="1", help="static batch size, or 'dynamic' (default 1)")
    p.add_argument("--input-size", type=size_arg, metavar="WxH", help="input size, default: the checkpoint's training size")
    p.add_argument("--val", type=Path, help="ICDAR-2015-layout folder (images/, gt/) for the INT8 accuracy gate "
                                            "(without it the gate does not run and the report says so)")
    p.add_argument("--val-ids", default=None,
                   help="image ids of --val to use, e.g. 901-1000 (default: all; use validation images, "
                        "never the test images)")
    p.add_argument("--exclude-nodes", default="", help="comma-separated node names to keep FP32 in INT8")
    p.add_argument("--auto-exclude", type=int, default=4, metavar="N",
                   help="while the accuracy gate fails, keep up to N more nodes FP32, the node whose FP32 form "
                        "alone raises the INT8 logits' SQNR most first, re-checking the gate each time "
                        "(default 4; 0: off)")
    p.add_argument("--selu", choices=_selu_modes(),
                   help="INT8 SELU: 'approx' replaces each SELU (FP32 between Q/DQ) by a per-node fitted LeakyRelu "
                        "that ORT runs as one uint8 lookup (~1.7x faster INT8; an approximation), 'exact' keeps the "
                        "float Selu; 'auto' (default) takes the approximation when --val is given and it passes the "
                        "accuracy gate, else exact")
    cli.add_alias(p, "--approx-selu", dest="selu", action="store_const", const="approx")  # = --selu approx
    p.add_argument("--no-rewrites", action="store_true", help="ship the raw export (no graph rewrites)")
    p.add_argument("--runs", type=int, default=30, help="timed runs per model for the quick latency (default 30)")
    cli.add_alias(p, "--latency-runs", dest="runs", type=int)  # the spelling before --runs
    cli.add_json(p, "the whole export report")
    return p


def validate(args: argparse.Namespace) -> None:
    """Everything about the options and inputs that can be wrong, before the slow export."""
    if args.out is None:
        raise cli.UsageError("give the output folder: -o/--out DIR")
    if not args.checkpoint.is_file():
        raise cli.UsageError(f"checkpoint not found: {args.checkpoint}")
    from quantize.presets import get_preset
    from quantize.static import QuantizationError, calibration_options

    try:
        get_preset(args.preset)
        if args.selu is not None and not args.int8:
            raise ValueError(f"--selu {args.selu} changes the INT8 model: it needs --int8")
        if args.auto_exclude < 0:
            raise ValueError(f"--auto-exclude must be >= 0, got {args.auto_exclude}")
        if args.runs < 1:
            raise ValueError(f"--runs must be >= 1, got {args.runs}")
        if args.calib_percentile is not None:
            calibration_options(args.calib_method or "percentile", args.calib_percentile, False)
        b = str(args.batch).strip().lower()
        if b not in ("dynamic", "dyn", "n", "-1") and not (b.isdigit() and int(b) >= 1):
            raise ValueError(f"--batch must be a positive integer or 'dynamic', got {args.batch!r}")
        if args.input_size is not None:
            from export.onnx_export import check_input_size

            check_input_size(*args.input_size)
        if args.int8:
            if args.calib is None:
                raise ValueError("--int8 needs --calib DIR_OR_VIDEO (real images to calibrate on)")
            from quantize.calibration import check_calibration_source

            check_calibration_source(args.calib, args.calib_count)
        if args.val is not None:
            if not args.int8:
                raise ValueError("--val is the INT8 accuracy gate's data: it needs --int8")
            from mininet.data.icdar2015 import icdar_pairs, parse_id_ranges

            icdar_pairs(args.val, parse_id_ranges(args.val_ids))
    except (ValueError, QuantizationError) as e:
        raise cli.UsageError(str(e)) from None
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cli.UsageError(f"cannot create the output folder {args.out}: {e.strerror or e}") from None
    if not os.access(args.out, os.W_OK):
        raise cli.UsageError(f"output folder {args.out} is not writable")


def _summary(report: dict) -> str:
    from export.report import gates_line

    lines = [f"{PROG}: wrote {report['fp32']['path']} ({report['fp32']['size_mb']} MB)"]
    if "int8" in report:
        lines.append(f"{PROG}: wrote {report['int8']['path']} ({report['int8']['size_mb']} MB)")
    lat = report.get("latency", {})
    if "int8_over_fp32_p50" in lat:
        lines.append(f"{PROG}: quick latency, 2 threads: INT8/FP32 p50 {lat['int8_over_fp32_p50']:.2f}x "
                     f"({lat['fp32']['p50_ms']:.2f} -> {lat['int8']['p50_ms']:.2f} ms)")
    lines.append(f"{PROG}: gates: {gates_line(report)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    # --help works on the drone install; running says in one line what is missing.
    args = build_parser().parse_args(argv)

    def body() -> int:
        cli.require_extra(PROG, "train", TRAIN_EXTRA)
        validate(args)
        from export.onnx_export import ExportError
        from export.pipeline import ExportOptions, GateFailed, run_export
        from mininet.checkpoint import CheckpointError
        from quantize.calibration import CalibrationError
        from quantize.static import QuantizationError

        with cli.Progress(PROG, enabled=args.verbosity >= 0) as progress:  # the stages' log lines
            opts = ExportOptions(
                checkpoint=args.checkpoint, outdir=args.out, int8=args.int8, calib=args.calib,
                calib_count=args.calib_count, preset=args.preset, max_iou_drop=args.max_iou_drop, batch=args.batch,
                input_size=args.input_size, val=args.val, val_ids=args.val_ids, latency_runs=args.runs,
                exclude_nodes=[n.strip() for n in args.exclude_nodes.split(",") if n.strip()],
                auto_exclude=args.auto_exclude, selu=args.selu or "auto", calib_method=args.calib_method,
                calib_percentile=args.calib_percentile,
                rewrites=[] if args.no_rewrites else None, int8_rewrites=[] if args.no_rewrites else None,
                log=(lambda msg: progress.message(f"{PROG}: {msg}")) if args.verbosity >= 0 else (lambda msg: None),
            )
            try:
                report = run_export(opts)
            except GateFailed as e:
                progress.close()
                if args.json:
                    print((args.out / "export-report.json").read_text().rstrip())
                raise cli.CheckFailed(str(e)) from None
            except (CheckpointError, ExportError, CalibrationError, QuantizationError, ValueError) as e:
                raise cli.UsageError(str(e)) from None
        print(json.dumps(report, indent=2, default=str) if args.json else _summary(report))
        return cli.EXIT_OK

    return cli.run_command(PROG, body, runtime=(OSError,))


if __name__ == "__main__":
    sys.exit(main())
