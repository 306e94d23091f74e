"""``edge-eval-seg``: text IoU / precision / recall of a checkpoint or ONNX model on an ICDAR folder.

An ONNX model (FP32 or INT8) is scored with onnxruntime only, so this runs on the drone install
too; a ``.pt`` checkpoint needs torch (the ``[train]`` extra).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from edge import cli
from edge.text_regions import SHAPES

PROG = "edge-eval-seg"
TORCH_SUFFIXES = (".pt", ".pth")


def build_parser() -> cli.Parser:
    ap = cli.make_parser(
        PROG, "Evaluate a MiniNet checkpoint (.pt) or ONNX model (FP32 or INT8) on an ICDAR-2015-layout folder "
              "(DIR/images/img_N.jpg, DIR/gt/gt_img_N.txt). Values in percent.")
    ap.add_argument("model", help="checkpoint (.pt; needs the [train] extra), ONNX file, or 'ppocr-det' (PP-OCRv4's "
                                  "text detector from the [eval] extra, fed the same input size, default 512x256, "
                                  "scored by the same rule)")
    ap.add_argument("folder", help="ICDAR-2015-layout folder")
    ap.add_argument("--input-size", metavar="WxH", help="model input size (default: the model's own)")
    ap.add_argument("--ids", metavar="RANGES", help="image ids to use, e.g. 201-250 (default: all)")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads for inference (default: the runtime's)")
    ap.add_argument("--compare", metavar="MODEL_B",
                    help="also evaluate MODEL_B on the same images and print B - A text IoU with a 95 %% "
                         "paired bootstrap interval over images (is a new checkpoint really better?)")
    ap.add_argument("--verifier", metavar="ONNX",
                    help="pass MODEL's text regions through this text verifier (edge-train-verifier makes one; "
                         "models/mininet-text/text-verifier.onnx is the shipped one)")
    ap.add_argument("--compare-verifier", metavar="ONNX", help="the same for MODEL_B (e.g. MODEL_B = MODEL: what the "
                                                              "verifier buys, paired)")
    ap.add_argument("--region-shape", choices=SHAPES, default="nearest",
                    help="how MODEL's text regions are drawn at the image's size (edge.text_regions): the map "
                         "nearest-neighbour (default), its logits bilinear, each region's convex hull, or its "
                         "rotated rectangle")
    ap.add_argument("--compare-region-shape", choices=SHAPES, default="nearest", help="the same for MODEL_B")
    ap.add_argument("--bootstrap", type=int, default=4000, metavar="N", help="bootstrap resamples for --compare")
    cli.add_json(ap, "the whole result (one object)")
    cli.add_alias(ap, "--progress", dest="old_progress", action="store_true")  # progress is on by default now
    return ap


def _check_model(name: str) -> None:
    from mininet.evaluation import is_peer

    if is_peer(name):
        return
    p = Path(name)
    if not p.is_file():
        raise cli.UsageError(f"model not found: {name}")
    if p.suffix.lower() in TORCH_SUFFIXES:
        cli.require_extra(PROG, "train", ["torch"])


def _human(result: dict) -> str:
    def one(r: dict) -> str:
        m = r.get("model", {})
        name = m.get("path") or m.get("name") or "model"
        if m.get("verifier"):
            name += f" + verifier {m['verifier']}"
        if m.get("region_shape"):
            name += f" ({m['region_shape']} regions)"
        return (f"{name}: text IoU {r['iou']:.2f} %, precision {r['precision']:.2f} %, recall {r['recall']:.2f} % "
                f"on {r['images']} images at {r['input_size']}")
    if "delta" in result:
        d = result["delta"]
        lo, hi = d["iou_95"]
        return "\n".join([one(result["a"]), one(result["b"]),
                          f"B - A text IoU {d['iou']:+.2f} points (95 % paired bootstrap interval {lo:+.2f} to "
                          f"{hi:+.2f}, {d['bootstrap']} resamples)"])
    return one(result)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from mininet.data.icdar2015 import parse_id_ranges
        from mininet.evaluation import compare_folder, evaluate_folder, parse_size

        try:  # everything about the input, before the first image is scored
            size = parse_size(args.input_size) if args.input_size else None
            ids = parse_id_ranges(args.ids)
            if args.bootstrap < 100:
                raise ValueError(f"--bootstrap {args.bootstrap}: use at least 100 resamples")
            if args.threads is not None and args.threads < 1:
                raise ValueError(f"--threads must be >= 1, got {args.threads}")
            for m in [args.model] + ([args.compare] if args.compare else []):
                _check_model(m)
            if args.compare_verifier and not args.compare:
                raise ValueError("--compare-verifier needs --compare MODEL_B")
            if args.compare_region_shape != "nearest" and not args.compare:
                raise ValueError("--compare-region-shape needs --compare MODEL_B")
            for v in (args.verifier, args.compare_verifier):
                if v and not Path(v).is_file():
                    raise ValueError(f"text verifier not found: {v}")
            if not Path(args.folder).is_dir():
                raise ValueError(f"ICDAR folder not found: {args.folder}")
        except ValueError as e:
            raise cli.UsageError(str(e)) from None
        with cli.Progress(PROG, enabled=args.verbosity >= 0, unit="images") as bar:
            bar.stage("scoring")
            prog = lambda i, n: bar.update(i, n)  # noqa: E731
            try:
                if args.compare:
                    result = compare_folder(args.model, args.compare, args.folder, size, ids=ids,
                                            threads=args.threads, boot=args.bootstrap, progress=prog,
                                            verifiers=(args.verifier, args.compare_verifier),
                                            region_shapes=(args.region_shape, args.compare_region_shape))
                else:
                    result = evaluate_folder(args.model, args.folder, size, ids=ids, threads=args.threads,
                                             progress=prog, verifier=args.verifier,
                                             region_shape=args.region_shape)
            except (ValueError, TypeError, RuntimeError) as e:
                raise cli.UsageError(str(e)) from None
        print(json.dumps(result, indent=2) if args.json else _human(result))
        return cli.EXIT_OK

    return cli.run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
