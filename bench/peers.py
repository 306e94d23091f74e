"""MiniNet against the text detector a user would pick instead (PP-OCRv4 det), side by side.

One run measures, for MiniNet FP32, MiniNet INT8 and PP-OCRv4's mobile detector (rapidocr-
onnxruntime 1.4.4, the [eval] extra), all fed the same input size:

- text IoU / precision / recall on the validation images (ICDAR 2015 training images 901-1000) and
  the test images (ICDAR 2015 test images 201-250), by edge-eval-seg's rule (prediction at the
  input size, compared at image size, ``###`` ignored, pixels summed);
- latency at 2 intra-op threads (spinning off), interleaved round-robin so a noisy machine slows
  all three alike: p50 / min wall ms and process CPU ms per run;
- the ratios: peer p50 / MiniNet p50 (how many times faster MiniNet is), MiniNet - peer IoU.

    python bench/peers.py --fp32 build/export/model.onnx --int8 build/export/model.int8.onnx \
        [--data ../shared/data] [--input-size 512x256] [--rounds 8] [--json out.json] \
        [--also LABEL=PATH ...] [--verifier models/mininet-text/text-verifier.onnx]
        [--also-verifier LABEL=PATH ...] [--also-pipeline LABEL=MODEL,VERIFIER ...]

``--also`` times more ONNX models in the same interleaved rounds (latency only), e.g. the previous
release's INT8 beside a new export, so a change is measured against the peer in one run.

``--verifier V`` adds MiniNet FP32 + V and INT8 + V (the text verifier, ``edge.text_verifier``)
to the accuracy table, and an end-to-end table: per real image (the scored sets' images), the
whole path from the BGR frame to the text mask, interleaved per image: MiniNet INT8 alone, INT8 +
verifier, and the peer with its own DB box post-processing. There the verifier's cost depends on
how many regions each image has, so a random input would not do. ``--also-verifier LABEL=V2``
adds INT8 + V2 to both tables (scored, and timed end to end in the same interleaved rounds), so a
new verifier is measured against the shipped one in one run. ``--also-pipeline LABEL=M,V`` adds
another INT8 model with its own verifier (e.g. the shipped release's pair beside a candidate's) to
both tables the same way, so two releases are timed end to end in the same rounds.

The host line says what the figures hold for (CPU model, ISA tier, VNNI or not).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.evaluation.ppocr import peer_model_path  # noqa: E402
from export.timing import measure_side_by_side  # noqa: E402
from mininet.data.icdar2015 import IcdarFolder, parse_id_ranges  # noqa: E402
from mininet.evaluation import PeerPredictor, evaluate_folder, load_predictor, parse_size  # noqa: E402
from profiles.hostinfo import host_cpu  # noqa: E402

SETS = {"val": ("icdar2015_train", "901-1000"), "test": ("icdar2015", "201-250")}


def end_to_end(images: list[np.ndarray], rounds: int, predictors: dict) -> dict[str, dict]:
    """Per image, each predictor's whole ``predict`` (preprocess, model, post-processing) in turn,
    the order rotated per image; wall p50 / mean and process CPU ms per image."""
    names = list(predictors)
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu = {k: 0.0 for k in names}
    for p in predictors.values():  # warm-up: first-run allocations are not the steady state
        p.predict(images[0])
    for r in range(rounds):
        for i, image in enumerate(images):
            k = (i + r) % len(names)
            for name in names[k:] + names[:k]:
                c, t = time.process_time(), time.perf_counter()
                predictors[name].predict(image)
                wall[name].append(time.perf_counter() - t)
                cpu[name] += time.process_time() - c
    n = rounds * len(images)
    return {k: {"p50_ms": round(float(np.median(wall[k])) * 1e3, 3), "mean_ms": round(float(np.mean(wall[k])) * 1e3, 3),
                "cpu_ms_per_image": round(cpu[k] / n * 1e3, 3), "images": len(images), "rounds": rounds}
            for k in names}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fp32", type=Path, required=True, help="MiniNet FP32 ONNX (edge-export's model.onnx)")
    ap.add_argument("--int8", type=Path, required=True, help="MiniNet INT8 ONNX (model.int8.onnx)")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                    help="folder holding icdar2015_train/ and icdar2015/ (default ../shared/data)")
    ap.add_argument("--input-size", default="512x256", help="one input size for all three (default 512x256)")
    ap.add_argument("--sets", default="val,test", help="which of val,test to score (default both)")
    ap.add_argument("--rounds", type=int, default=8, help="interleaved latency rounds (default 8)")
    ap.add_argument("--per-round", type=int, default=5, help="runs per model per round (default 5)")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads (default 2)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--verifier", type=Path, help="text verifier ONNX: also score and time MiniNet + verifier")
    ap.add_argument("--e2e-rounds", type=int, default=3, help="rounds over the images for the end-to-end table")
    ap.add_argument("--also", action="append", default=[], metavar="LABEL=PATH",
                    help="another ONNX model timed in the same rounds, latency only (repeatable)")
    ap.add_argument("--also-verifier", action="append", default=[], metavar="LABEL=PATH",
                    help="another text verifier on the INT8 model, scored and timed end to end beside "
                         "--verifier's (repeatable)")
    ap.add_argument("--also-pipeline", action="append", default=[], metavar="LABEL=MODEL,VERIFIER",
                    help="another INT8 model with its own text verifier, scored and timed end to end beside "
                         "--verifier's (repeatable)")
    args = ap.parse_args(argv)
    also: dict[str, Path] = {}
    also_verifiers: dict[str, Path] = {}
    for option, table, specs in (("--also", also, args.also), ("--also-verifier", also_verifiers, args.also_verifier)):
        for spec in specs:
            label, sep, path = spec.partition("=")
            if not sep or not label.strip() or not path:
                print(f"peers: error: {option} wants LABEL=PATH, got {spec!r}", file=sys.stderr)
                return 2
            table[label.strip()] = Path(path)
    also_pipelines: dict[str, tuple[Path, Path]] = {}
    for spec in args.also_pipeline:
        label, sep, paths = spec.partition("=")
        model, comma, verifier = paths.rpartition(",")
        if not sep or not label.strip() or not comma or not model or not verifier:
            print(f"peers: error: --also-pipeline wants LABEL=MODEL,VERIFIER, got {spec!r}", file=sys.stderr)
            return 2
        also_pipelines[label.strip()] = (Path(model), Path(verifier))
    if (also_verifiers or also_pipelines) and not args.verifier:
        print("peers: error: --also-verifier and --also-pipeline need --verifier (the pair they are compared with)",
              file=sys.stderr)
        return 2
    for p in (args.fp32, args.int8, *also.values(), *([args.verifier] if args.verifier else []),
              *also_verifiers.values(), *(p for pair in also_pipelines.values() for p in pair)):
        if not p.is_file():
            print(f"peers: error: model not found: {p}", file=sys.stderr)
            return 2
    try:
        size = parse_size(args.input_size)
        sets = [s.strip() for s in args.sets.split(",") if s.strip()]
        unknown = set(sets) - set(SETS)
        if unknown:
            raise ValueError(f"unknown set(s) {', '.join(sorted(unknown))}; use val, test")
        peer = PeerPredictor(size, threads=args.threads)
    except (ValueError, RuntimeError) as e:
        print(f"peers: error: {e}", file=sys.stderr)
        return 2

    host = host_cpu()
    vnni = any("vnni" in f for f in host["isa_flags"])
    out: dict = {"host": {**host, "vnni": vnni}, "input_size": list(size), "threads": args.threads,
                 "intra_op_spinning": False}
    print(f"host: {host['model']}, {host['isa_tier']}, VNNI {'yes' if vnni else 'no'}; "
          f"{args.threads} threads, spinning off, input {size[0]}x{size[1]}")

    models = {"mininet fp32": str(args.fp32), "mininet int8": str(args.int8), "ppocr-det fp32": peer}
    verified = {}
    if args.verifier:
        int8_verified = {f"int8 + {label}": load_predictor(str(args.int8), size, args.threads, verifier=path)
                         for label, path in {"verifier": args.verifier, **also_verifiers}.items()}
        int8_verified.update({label: load_predictor(str(m), size, args.threads, verifier=v)
                              for label, (m, v) in also_pipelines.items()})
        verified = {"fp32 + verifier": load_predictor(str(args.fp32), size, args.threads, verifier=args.verifier),
                    **int8_verified}
        models.update(verified)
    accuracy: dict = {}
    images: list[np.ndarray] = []
    for name in sets:
        folder, ids = SETS[name]
        path = args.data / folder
        if not path.is_dir():
            print(f"peers: {name} set skipped: {path} not found", file=sys.stderr)
            continue
        accuracy[name] = {}
        if verified:
            data = IcdarFolder(path, parse_id_ranges(ids))
            images += [data[k][0] for k in range(len(data))]
        for label, model in models.items():
            r = evaluate_folder(model, path, size, ids=parse_id_ranges(ids), threads=args.threads)
            accuracy[name][label] = {k: r[k] for k in ("iou", "precision", "recall", "images")}
    out["accuracy"] = accuracy

    x = np.random.default_rng(0).random((1, 3, size[1], size[0]), np.float32) - 0.5
    lat = measure_side_by_side({"mininet fp32": args.fp32, "mininet int8": args.int8,
                                "ppocr-det fp32": peer_model_path("det"), **also}, x, rounds=args.rounds,
                               per_round=args.per_round, threads=args.threads, spinning=False)
    out["latency"] = lat
    peer_p50 = lat["ppocr-det fp32"]["p50_ms"]
    out["ratios"] = {
        "peer_p50_over_int8_p50": round(peer_p50 / lat["mininet int8"]["p50_ms"], 3),
        "peer_p50_over_fp32_p50": round(peer_p50 / lat["mininet fp32"]["p50_ms"], 3),
        "peer_cpu_over_int8_cpu": round(lat["ppocr-det fp32"]["cpu_ms_per_run"] / lat["mininet int8"]["cpu_ms_per_run"], 3),
        "int8_p50_over_fp32_p50": round(lat["mininet int8"]["p50_ms"] / lat["mininet fp32"]["p50_ms"], 3),
        **{f"peer_p50_over_{label}_p50": round(peer_p50 / lat[label]["p50_ms"], 3) for label in also},
        **{f"peer_cpu_over_{label}_cpu": round(lat["ppocr-det fp32"]["cpu_ms_per_run"] / lat[label]["cpu_ms_per_run"], 3)
           for label in also},
    }
    if verified and images:
        pipelines = {"mininet int8": load_predictor(str(args.int8), size, args.threads),
                     **int8_verified, "ppocr-det fp32": peer}
        out["end_to_end"] = end_to_end(images, args.e2e_rounds, pipelines)
        e = out["end_to_end"]
        for label in also_verifiers:
            out["ratios"][f"end_to_end_{label}_p50_over_verifier_p50"] = round(
                e[f"int8 + {label}"]["p50_ms"] / e["int8 + verifier"]["p50_ms"], 3)
            out["ratios"][f"end_to_end_{label}_cpu_over_verifier_cpu"] = round(
                e[f"int8 + {label}"]["cpu_ms_per_image"] / e["int8 + verifier"]["cpu_ms_per_image"], 3)
        for label in also_pipelines:
            out["ratios"][f"end_to_end_{label}_p50_over_int8_verifier_p50"] = round(
                e[label]["p50_ms"] / e["int8 + verifier"]["p50_ms"], 3)
            out["ratios"][f"end_to_end_{label}_cpu_over_int8_verifier_cpu"] = round(
                e[label]["cpu_ms_per_image"] / e["int8 + verifier"]["cpu_ms_per_image"], 3)
        out["ratios"]["end_to_end_peer_p50_over_int8_verifier_p50"] = round(
            e["ppocr-det fp32"]["p50_ms"] / e["int8 + verifier"]["p50_ms"], 3)
        out["ratios"]["end_to_end_peer_cpu_over_int8_verifier_cpu"] = round(
            e["ppocr-det fp32"]["cpu_ms_per_image"] / e["int8 + verifier"]["cpu_ms_per_image"], 3)
    out["load_average_1min"] = round(os.getloadavg()[0], 2)

    print(f"\n{'model':16s} " + " ".join(f"{s + ' IoU (P/R)':>22s}" for s in accuracy)
          + f" {'p50 ms':>8s} {'min ms':>8s} {'CPU ms':>8s}")
    for label in [*models, *also]:
        cells = [f"{a[label]['iou']:6.1f} ({a[label]['precision']:4.1f}/{a[label]['recall']:4.1f})"
                 if label in a else "(latency only)" for a in accuracy.values()]
        lv = lat.get(label)
        timing = (f" {lv['p50_ms']:8.2f} {lv['min_ms']:8.2f} {lv['cpu_ms_per_run']:8.2f}" if lv
                  else "  (end to end below)")
        print(f"{label:16s} " + " ".join(f"{c:>22s}" for c in cells) + timing)
    if "end_to_end" in out:
        print(f"\nend to end, BGR frame to text mask, {len(images)} real images x {args.e2e_rounds} rounds, interleaved:")
        print(f"{'pipeline':16s} {'p50 ms':>8s} {'mean ms':>8s} {'CPU ms':>8s}")
        for label, v in out["end_to_end"].items():
            print(f"{label:16s} {v['p50_ms']:8.2f} {v['mean_ms']:8.2f} {v['cpu_ms_per_image']:8.2f}")
    print()
    for k, v in out["ratios"].items():
        print(f"{k}: {v}")
    for name, a in accuracy.items():
        for label in ("mininet fp32", "mininet int8", *verified):
            print(f"{name}: {label} - peer IoU: {a[label]['iou'] - a['ppocr-det fp32']['iou']:+.2f} points")
        print(f"{name}: int8 - fp32 IoU: {a['mininet int8']['iou'] - a['mininet fp32']['iou']:+.2f} points")
    print(f"load average (1 min): {out['load_average_1min']} (above 2 on a 2-core host, p50 ratios are noise)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
