"""Cost of keyframe selection per frame (issue 22, item 4), per stage and mode, decode excluded.

Targets, on a host without VNNI at 2 threads: the base trigger (the tracking image and the
visual trigger: what a V-SLAM front end pays anyway) <= 2 ms of CPU per frame, and selection
(everything `full` adds: the quality copy and scores, the model and its preparation, the choice)
<= 3 ms per frame beyond it. A second verdict line uses the issue's own split, where "resize" (the
halvings and the tracking image) is a stage apart from the base trigger and counts with selection.

The shared text video is decoded into memory first (decode excluded), then every mode runs over it
side by side in this one run, with ONNX Runtime on 2 intra-op threads, spinning off, one inter-op
thread. CPU is process CPU time (all threads), so the model's 2 threads both count; it is less
inflated by other jobs than wall time, not immune (the load average is printed). Per-stage figures
are CPU ms per frame, amortised over all frames. Each mode runs with both visual-trigger rules:
``orb-slam2`` (the default; on this nearly static video it keyframes 3 times, so the model hardly
runs) and ``timer`` (a keyframe at least every second: the model's load of a busier flight).

    python bench/keyframes.py [--model M.onnx] [--compare OTHER.onnx] [--video V] [--threads 2] [--repeat 2]

Without --model it uses models/mininet-text/selection.int8.onnx, else build/selection/model.int8.onnx,
else models/*/model.int8.onnx, else says how to make one. The selection model the docs recommend
(docs/keyframes.md, "Cost") is the shipped checkpoint exported as INT8 at 256×128 with a dynamic
batch, behind the accuracy gate (``--val``: the fast SELU lookup only where it keeps the IoU):

    edge-export models/mininet-text/mininet-text.pt -o build/selection --input-size 256x128 \
        --batch dynamic --int8 --calib edge/samples/text_sign.mp4 \
        --val ../shared/data/icdar2015_train --val-ids 901-1000
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.host_cpu import host_line  # noqa: E402
from edge.keyframes import STAGES, VISUAL_RULES, KeyframeSelector, SelectorConfig, VisualTriggerConfig  # noqa: E402
from edge.segmenter import Segmenter  # noqa: E402

VIDEO = REPO.parent / "shared" / "data" / "videos" / "pexels_sample_video_for_text.mp4"
TARGET_SELECTION_MS = 3.0
TARGET_BASE_TRIGGER_MS = 2.0


def verdict(value: float, target: float) -> str:
    return "MET" if value <= target else "NOT met"


def find_model() -> str | None:
    for pattern in ("models/mininet-text/selection.int8.onnx", "build/selection/model.int8.onnx", "models/*/model.int8.onnx",
                    "models/*/*/model.int8.onnx", "models/*/model.onnx", "models/*/*/model.onnx"):
        hits = sorted(glob.glob(str(REPO / pattern)))
        if hits:
            return hits[0]
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="ONNX model (default: the shipped INT8, else FP32)")
    ap.add_argument("--compare", help="a second model run side by side (e.g. the FP32 of an INT8)")
    ap.add_argument("--video", default=str(VIDEO))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="passes per mode; the best is reported")
    ap.add_argument("--limit", type=int, default=0, help="frames to use (0 = all)")
    ap.add_argument("--rules", default=",".join(VISUAL_RULES), help="visual-trigger rules to run (comma-separated)")
    ap.add_argument("--json", help="write the figures here too")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    model = args.model or find_model()
    if model is None:
        print("no model given and none in build/selection/ or models/: pass --model M.onnx (see this "
              "script's docstring for the export command)", file=sys.stderr)
        return 2
    cap = cv2.VideoCapture(args.video)
    if not cap.isOpened():
        print(f"cannot open {args.video}", file=sys.stderr)
        return 2
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
        if args.limit and len(frames) >= args.limit:
            break
    cap.release()
    models = [model] + ([args.compare] if args.compare else [])
    print(f"host: {host_line()}")
    print(f"video {Path(args.video).name}: {len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]} "
          f"@ {fps:g} fps (decoded beforehand, not timed)")
    results = {}
    for mpath in models:
        seg = Segmenter(mpath, intra_op_threads=args.threads, inter_op_threads=1, spinning=False)
        info = seg.info
        print(f"model {mpath}: {info.precision}, input {info.input_size[0]}x{info.input_size[1]}, "
              f"ORT intra-op {args.threads} threads, spinning off, inter-op 1")
        seg.masks(frames[:3])  # warm-up (ORT allocates on first run)
        for rule in args.rules.split(","):
            print(f" visual trigger rule {rule}:")
            for mode in ("base", "quality", "semantic", "full"):
                best = None
                for _ in range(args.repeat):
                    cfg = SelectorConfig(mode=mode, fps=fps, visual=VisualTriggerConfig(rule=rule, max_frames=None))
                    sel = KeyframeSelector(cfg, seg if mode in ("semantic", "full") else None)
                    c0, w0 = time.process_time(), time.perf_counter()
                    for i, f in enumerate(frames):
                        sel.push(f, i / fps)
                    sel.finish()
                    cpu = 1000 * (time.process_time() - c0) / len(frames)
                    wall = 1000 * (time.perf_counter() - w0) / len(frames)
                    if best is None or cpu < best["cpu_ms"]:
                        best = {"cpu_ms": cpu, "wall_ms": wall, "stages": sel.cost_per_frame_ms(),
                                "base": sel.base_count, "model_frames": sel.model_frames,
                                "model_calls": sel.model_calls}
                results[f"{Path(mpath).name}:{rule}:{mode}"] = best
                st = best["stages"]
                split = ", ".join(f"{s} {st[s]:.2f}" for s in STAGES if st[s] >= 0.005)
                per_model = (sum(st[s] for s in ("semantic_prep", "semantic_model")) * len(frames)
                             / best["model_frames"]) if best["model_frames"] else 0.0
                print(f"  {mode:8s} CPU {best['cpu_ms']:6.2f} ms/frame (wall {best['wall_ms']:5.2f}) | base trigger "
                      f"{st['base_trigger']:.2f}, selection {st['selection']:.2f} | {split} | {best['base']} base keyframes"
                      + (f" | model on {best['model_frames']} frames in {best['model_calls']} batches, "
                         f"{per_model:.1f} ms CPU per model frame" if best["model_frames"] else ""))
                if mode == "full":
                    # Ours counts the tracking image (resize) in the base trigger; the issue's own
                    # stage list names "resize" apart from it, so there it counts with selection.
                    for label, trig, sel_ms in (
                            ("targets", st["base_trigger"], st["selection"]),
                            ("by the issue's split (resize with selection)", st["trigger"],
                             st["selection"] + st["resize"])):
                        print(f"  {label}: base trigger {trig:.2f} <= {TARGET_BASE_TRIGGER_MS:g} ms: "
                              f"{verdict(trig, TARGET_BASE_TRIGGER_MS)}; selection beyond it {sel_ms:.2f} <= "
                              f"{TARGET_SELECTION_MS:g} ms: {verdict(sel_ms, TARGET_SELECTION_MS)}")
    print(f"load average after: {' / '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
