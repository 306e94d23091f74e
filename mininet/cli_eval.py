"""``edge-eval-seg``: text IoU / precision / recall of a checkpoint or ONNX model on an ICDAR folder."""

from __future__ import annotations

import argparse
import json
import sys

from mininet.data.icdar2015 import parse_id_ranges
from mininet.evaluation import compare_folder, evaluate_folder, parse_size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="edge-eval-seg",
        description="Evaluate a MiniNet checkpoint (.pt) or ONNX model (FP32 or INT8) on an ICDAR-2015-layout "
                    "folder (DIR/images/img_N.jpg, DIR/gt/gt_img_N.txt). Prints one JSON object; values in percent.")
    ap.add_argument("model", help="checkpoint (.pt), ONNX file, or 'ppocr-det' (PP-OCRv4's text detector from the "
                                  "[eval] extra, fed the same input size, default 512x256, scored by the same rule)")
    ap.add_argument("folder", help="ICDAR-2015-layout folder")
    ap.add_argument("--input-size", metavar="WxH", help="model input size (default: the model's own)")
    ap.add_argument("--ids", metavar="RANGES", help="image ids to use, e.g. 201-250 (default: all)")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads for inference")
    ap.add_argument("--compare", metavar="MODEL_B",
                    help="also evaluate MODEL_B on the same images and print B - A text IoU with a 95 %% "
                         "paired bootstrap interval over images (is a new checkpoint really better?)")
    ap.add_argument("--bootstrap", type=int, default=4000, metavar="N", help="bootstrap resamples for --compare")
    ap.add_argument("--progress", action="store_true", help="print progress to stderr")
    args = ap.parse_args(argv)
    try:
        size = parse_size(args.input_size) if args.input_size else None
        ids = parse_id_ranges(args.ids)
        prog = (lambda i, n: print(f"\r{i}/{n}", end="" if i < n else "\n", file=sys.stderr, flush=True)) \
            if args.progress else None
        if args.bootstrap < 100:
            raise ValueError(f"--bootstrap {args.bootstrap}: use at least 100 resamples")
        if args.compare:
            result = compare_folder(args.model, args.compare, args.folder, size, ids=ids, threads=args.threads,
                                    boot=args.bootstrap, progress=prog)
        else:
            result = evaluate_folder(args.model, args.folder, size, ids=ids, threads=args.threads, progress=prog)
    except (ValueError, TypeError, RuntimeError) as e:
        print(f"edge-eval-seg: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
