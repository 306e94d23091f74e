"""``edge-export CHECKPOINT -o OUTDIR [--int8] ...``: see docs/export.md."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH like 512x256, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-export", description=(
        "Export a MiniNet Edge checkpoint to ONNX (model.onnx), optionally INT8 (model.int8.onnx), "
        "with parity, coverage and accuracy checks in export-report.{json,md}."))
    p.add_argument("checkpoint", type=Path, help="training checkpoint (.pt)")
    p.add_argument("-o", "--outdir", type=Path, required=True, help="output folder")
    p.add_argument("--int8", action="store_true", help="also write a statically quantized model.int8.onnx")
    p.add_argument("--calib", type=Path, help="calibration images: a folder of images or a video file")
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
    p.add_argument("--input-size", type=_size, help="WxH, default: the checkpoint's training size")
    p.add_argument("--val", type=Path, help="ICDAR-2015-layout folder (images/, gt/) for the accuracy gate")
    p.add_argument("--val-ids", default=None,
                   help="image ids of --val to use, e.g. 901-1000 (default: all; use validation images, "
                        "never the test images)")
    p.add_argument("--exclude-nodes", default="", help="comma-separated node names to keep FP32 in INT8")
    p.add_argument("--auto-exclude", type=int, default=4, metavar="N",
                   help="while the accuracy gate fails, keep up to N more nodes FP32, worst per-layer "
                        "quantization error first, re-checking the gate each time (default 4; 0: off)")
    from export.pipeline import SELU_MODES

    p.add_argument("--selu", choices=SELU_MODES,
                   help="INT8 SELU: 'approx' replaces each SELU (FP32 between Q/DQ) by a per-node fitted LeakyRelu "
                        "that ORT runs as one uint8 lookup (~1.7x faster INT8; an approximation), 'exact' keeps the "
                        "float Selu; 'auto' (default) takes the approximation when --val is given and it passes the "
                        "accuracy gate, else exact")
    p.add_argument("--approx-selu", dest="selu", action="store_const", const="approx",
                   help=argparse.SUPPRESS)  # the name before --selu; same as --selu approx
    p.add_argument("--no-rewrites", action="store_true", help="ship the raw export (no graph rewrites)")
    p.add_argument("--latency-runs", type=int, default=30, help="runs per model for the quick latency (default 30)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from quantize.presets import get_preset

    try:
        get_preset(args.preset)  # fail before the slow export
    except ValueError as e:
        print(f"edge-export: error: {e}", file=sys.stderr)
        return 2
    from quantize.static import QuantizationError, calibration_options

    try:  # option values that would otherwise only fail after the slow export
        if args.selu is not None and not args.int8:
            raise ValueError(f"--selu {args.selu} changes the INT8 model: it needs --int8")
        if args.auto_exclude < 0:
            raise ValueError(f"--auto-exclude must be >= 0, got {args.auto_exclude}")
        if args.calib_percentile is not None:
            calibration_options(args.calib_method or "percentile", args.calib_percentile, False)
    except (ValueError, QuantizationError) as e:
        print(f"edge-export: error: {e}", file=sys.stderr)
        return 1
    from export.onnx_export import ExportError
    from export.pipeline import ExportOptions, GateFailed, run_export
    from mininet.checkpoint import CheckpointError
    from quantize.calibration import CalibrationError

    opts = ExportOptions(
        checkpoint=args.checkpoint, outdir=args.outdir, int8=args.int8, calib=args.calib,
        calib_count=args.calib_count, preset=args.preset, max_iou_drop=args.max_iou_drop, batch=args.batch,
        input_size=args.input_size, val=args.val, val_ids=args.val_ids, latency_runs=args.latency_runs,
        exclude_nodes=[n.strip() for n in args.exclude_nodes.split(",") if n.strip()],
        auto_exclude=args.auto_exclude, selu=args.selu or "auto", calib_method=args.calib_method, calib_percentile=args.calib_percentile,
        rewrites=[] if args.no_rewrites else None, int8_rewrites=[] if args.no_rewrites else None,
        log=lambda msg: print(f"edge-export: {msg}", flush=True),
    )
    try:
        run_export(opts)
    except GateFailed as e:
        print(f"edge-export: error: {e}", file=sys.stderr)
        return e.exit_code
    except (CheckpointError, ExportError, CalibrationError, QuantizationError, ValueError) as e:
        print(f"edge-export: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"edge-export: error: {e.strerror or e}: {getattr(e, 'filename', '') or ''}".rstrip(": "), file=sys.stderr)
        return 1
    except Exception as e:  # a bug, not bad input: one line, the traceback on request
        if os.environ.get("EDGE_EXPORT_DEBUG"):
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"edge-export: internal error (please report; EDGE_EXPORT_DEBUG=1 shows the traceback): "
              f"{type(e).__name__}: {first}", file=sys.stderr)
        return 70
    return 0


if __name__ == "__main__":
    sys.exit(main())
