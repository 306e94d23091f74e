"""``edge-train-verifier``: train the text verifier (``edge.text_verifier``) for one MiniNet model
and export it to ONNX.

The verifier learns from the regions that this model finds on labelled images, so it belongs to
the model it was trained with: its metadata names that model's SHA-256. Give it training images
only; the validation images are for ``edge-eval-seg --compare … --compare-verifier``.

``--seeds 0,1,2`` trains one verifier per seed, each exactly as ``--seed N`` would, and writes
their ensemble (``export.verifier.ensemble_verifiers``): the seed moves a single verifier's
validation IoU by up to 2 points, and an ensemble does not hang on one draw.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

from edge import cli
from export.cli import size_arg

PROG = "edge-train-verifier"


def seeds_arg(text: str) -> list[int]:
    try:
        seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"want comma-separated integers, e.g. 0,1,2; got {text!r}") from None
    if len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"want two or more different seeds, got {text!r}")
    return seeds


def build_parser() -> cli.Parser:
    ap = cli.make_parser(PROG, "Train the text verifier for a MiniNet text model on labelled ICDAR-2015-layout "
                               "folders and export it to ONNX (needs the [train] extra).")
    ap.add_argument("model", help="the MiniNet text model whose regions it verifies (.pt checkpoint or ONNX)")
    ap.add_argument("--data", action="append", required=True, metavar="DIR[:IDS]",
                    help="labelled training folder, optionally with image ids, e.g. "
                         "../shared/data/icdar2015_train:1-900 (repeatable)")
    ap.add_argument("-o", "--out", required=True, metavar="ONNX", help="where to write the verifier")
    ap.add_argument("--epochs", type=int, default=20, help="passes over the regions")
    ap.add_argument("--threshold", type=float, default=0.5, help="keep a region at this probability or more")
    ap.add_argument("--map-threshold", type=float, default=0.0,
                    help="regions are where the model's text logit is above this (below 0: more candidates, "
                         "for the verifier to sort out)")
    ap.add_argument("--width", type=int, default=8, help="channels of the first conv block (doubling twice after)")
    ap.add_argument("--views", type=int, default=4,
                    help="also learn from this many random views of each training image (zoomed crop, exposure, "
                         "blur, JPEG), on which the model makes other regions")
    ap.add_argument("--crop", type=size_arg, default="96x32", metavar="WxH",
                    help="size of the grey crop (and logit crop) the verifier looks at, per region")
    seed = ap.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=0,
                      help="seed of the random views and the network: the same seed and data give the same weights")
    seed.add_argument("--seeds", type=seeds_arg, metavar="N,N,...",
                      help="train one verifier per seed (each as --seed N would) and write their ensemble, "
                           "the mean of their probabilities")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    cli.add_json(ap, "the training summary")
    return ap


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cli.require_extra(PROG, "train", ["torch", "onnx"])
        from mininet.data.icdar2015 import parse_id_ranges

        try:
            model = Path(args.model)
            if not model.is_file():
                raise ValueError(f"model not found: {model}")
            folders, labels = [], []  # labels: what the file's metadata says it learnt from
            for spec in args.data:
                folder, _, ids = spec.partition(":") if not Path(spec).is_dir() else (spec, "", "")
                if not Path(folder).is_dir():
                    raise ValueError(f"training folder not found: {folder}")
                folders.append((folder, parse_id_ranges(ids) if ids else None))
                labels.append(f"{folder}:{ids or 'all'}")
            if min(args.epochs, args.threads, args.width) < 1 or not 0.0 < args.threshold < 1.0:
                raise ValueError("--epochs, --threads and --width must be >= 1 and --threshold in (0, 1)")
            if args.views < 0:
                raise ValueError("--views must be >= 0")
            crop_w, crop_h = args.crop
            if min(crop_w, crop_h) < 8:
                raise ValueError("--crop must be at least 8x8 (the network halves it three times)")
        except ValueError as e:
            raise cli.UsageError(str(e)) from None

        import torch

        from edge.text_verifier import CropSpec
        from export.verifier import ensemble_verifiers, export_verifier
        from mininet.evaluation import load_predictor
        from mininet.verifier import VerifierRecipe, collect_examples, train_verifier

        torch.set_num_threads(args.threads)
        try:
            predictor = load_predictor(str(model), threads=args.threads)
        except (ValueError, TypeError, RuntimeError) as e:
            raise cli.UsageError(str(e)) from None
        spec = CropSpec(crop_w, crop_h)
        model_sha = _sha256(model)
        extra = {"model_sha256": model_sha, "data": labels, "views": args.views}

        def train_one(seed: int, path: Path, tag: str) -> dict:
            recipe = VerifierRecipe(epochs=args.epochs, threshold=args.threshold, seed=seed, width=args.width)
            with cli.Progress(PROG, enabled=args.verbosity >= 0, unit="images") as bar:
                bar.stage(f"collecting regions{tag}")
                try:
                    examples = collect_examples(predictor.logit_map, folders, spec, args.map_threshold,
                                                progress=lambda i, n: bar.update(i, n), views=args.views,
                                                seed=seed)
                except (ValueError, TypeError) as e:
                    raise cli.UsageError(str(e)) from None
                bar.stage(f"training{tag}", unit="epochs")
                net, summary = train_verifier(examples, recipe, progress=lambda i, n: bar.update(i, n))
            try:
                export_verifier(net, path, spec, recipe, extra=extra, map_threshold=args.map_threshold)
            except OSError as e:
                raise cli.RuntimeFailure(f"cannot write {path}: {e.strerror or e}") from None
            return summary

        out = Path(args.out)
        if args.seeds is None:
            summary = train_one(args.seed, out, "")
        else:
            # members go to a scratch folder: only the ensemble is the product, and each member is
            # what --seed N writes, so the file's member SHA-256s can be checked against those
            with tempfile.TemporaryDirectory(prefix="verifier-members-") as scratch:
                paths = [Path(scratch) / f"seed{s}.onnx" for s in args.seeds]
                runs = [train_one(s, p, f" (seed {s}, {k + 1} of {len(args.seeds)})")
                        for k, (s, p) in enumerate(zip(args.seeds, paths))]
                try:
                    ensemble_verifiers(paths, out)
                except OSError as e:
                    raise cli.RuntimeFailure(f"cannot write {out}: {e.strerror or e}") from None
            recipe = {**runs[0]["recipe"], "seed": None}  # per member below
            summary = {**runs[0], "recipe": recipe, "train_seconds": round(sum(r["train_seconds"] for r in runs), 1),
                       "regions": sum(r["regions"] for r in runs), "text_regions": sum(r["text_regions"] for r in runs),
                       "parameters": sum(r["parameters"] for r in runs), "seeds": args.seeds,
                       "members": [{"seed": s, **{k: r[k] for k in ("regions", "text_regions", "train_seconds")}}
                                   for s, r in zip(args.seeds, runs)]}
        summary.update({"model": str(model), **extra, "out": str(out)})
        what = "" if args.seeds is None else f" in {len(args.seeds)} members (seeds {','.join(map(str, args.seeds))})"
        print(json.dumps(summary, indent=2) if args.json else
              f"{PROG}: {summary['regions']} regions ({summary['text_regions']} text) from "
              f"{len(folders)} folder(s), {summary['parameters']} parameters{what}, "
              f"{summary['train_seconds']:.0f} s of training; wrote {out}")
        return cli.EXIT_OK

    return cli.run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
