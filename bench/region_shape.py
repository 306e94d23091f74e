"""What drawing MiniNet's text regions at frame size costs, beside the model's own run.

For real frames (the demo video, at its own size and scaled to 1280×720, the ICDAR frame size),
one run times, interleaved per frame: the text model's ONNX run (preprocess + session, the
threads given) and each of ``edge.text_regions.SHAPES`` turning that frame's logit map into a
frame-size mask (one thread, as on the drone after the model). Prints p50 ms and the ratio of
each shape's p50 to the model's.

    python bench/region_shape.py [--model build/text/model.int8.onnx] [--video edge/samples/text_sign.mp4]
        [--frames 60] [--rounds 5] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.text_regions import SHAPES, frame_mask  # noqa: E402
from edge.text_verifier import find_regions  # noqa: E402
from mininet.data.synthtext import video_frames  # noqa: E402
from mininet.evaluation import OnnxPredictor  # noqa: E402
from profiles.hostinfo import host_cpu  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=REPO / "build" / "text" / "model.int8.onnx",
                    help="text model ONNX (default build/text/model.int8.onnx, the README's export)")
    ap.add_argument("--video", type=Path, default=REPO / "edge" / "samples" / "text_sign.mp4")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2, help="the model's intra-op threads (default 2)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for p in (args.model, args.video):
        if not p.is_file():
            print(f"region_shape: error: not found: {p}", file=sys.stderr)
            return 2
    cv2.setNumThreads(1)
    model = OnnxPredictor(args.model, threads=args.threads)
    frames = video_frames(args.video, args.frames)
    if not frames:
        print(f"region_shape: error: no frames read from {args.video}", file=sys.stderr)
        return 2
    host = host_cpu()
    vnni = any("vnni" in f for f in host["isa_flags"])
    print(f"host: {host['model']}, {host['isa_tier']}, VNNI {'yes' if vnni else 'no'}; model {args.model.name} "
          f"at {model.input_size[0]}x{model.input_size[1]}, {args.threads} threads; {len(frames)} frames x "
          f"{args.rounds} rounds")
    out: dict = {"host": {**host, "vnni": vnni}, "model": str(args.model), "threads": args.threads, "sizes": {}}
    for label, size in (("demo", None), ("1280x720", (1280, 720))):
        imgs = [f if size is None else cv2.resize(f, size, interpolation=cv2.INTER_LINEAR) for f in frames]
        fsize = (imgs[0].shape[1], imgs[0].shape[0])
        names = ["model", *SHAPES]
        wall: dict[str, list[float]] = {k: [] for k in names}
        regions = []
        model.logit_map(imgs[0])  # warm-up
        for r in range(args.rounds):
            for i, img in enumerate(imgs):
                t = time.perf_counter()
                logits = model.logit_map(img)
                wall["model"].append(time.perf_counter() - t)
                if r == 0:
                    regions.append(find_regions(logits).count)
                order = SHAPES[(i + r) % len(SHAPES):] + SHAPES[:(i + r) % len(SHAPES)]
                for shape in order:
                    t = time.perf_counter()
                    frame_mask(logits, fsize, shape)
                    wall[shape].append(time.perf_counter() - t)
        p50 = {k: float(np.median(v)) * 1e3 for k, v in wall.items()}
        out["sizes"][label] = {"frame_size": list(fsize), "regions_per_frame_mean": round(float(np.mean(regions)), 2),
                               "p50_ms": {k: round(v, 3) for k, v in p50.items()},
                               "p50_over_model_p50": {k: round(p50[k] / p50["model"], 3) for k in SHAPES}}
        print(f"\nframes at {fsize[0]}x{fsize[1]} ({np.mean(regions):.1f} text regions per frame):")
        print(f"{'':10s} {'p50 ms':>8s} {'÷ model':>8s}")
        for k in names:
            print(f"{k:10s} {p50[k]:8.3f} {p50[k] / p50['model']:8.3f}")
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(f"load average (1 min): {out['load_average_1min']}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
