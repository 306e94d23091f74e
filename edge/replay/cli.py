"""edge-replay VIDEO_OR_IMAGE_DIR --model M.onnx --out DIR [--tlog FLIGHT.tlog] [--mode MODE] [--eval]

Runs :class:`edge.keyframes.KeyframeSelector` — the code path the daemon runs on live frames — over
a recording, as fast as possible or at its native rate (``--realtime``), and writes:

* ``DIR/keyframes.jsonl`` — one line per selected keyframe (frame, t, mode, base_frame, scores, pose)
* ``DIR/keyframes/NNNNNN.jpg`` — the selected frames
* ``DIR/frames.jsonl`` — per-frame raw scores (the timeline's data)
* ``DIR/report/timeline.png``, ``DIR/report/contact_sheet.jpg``, ``DIR/report.html``
* ``DIR/summary.json``; with ``--eval``, ``DIR/eval.json`` and the evaluation tables in the report.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

from edge.keyframes import (
    BRIGHTNESS_SCORES,
    DEFAULT_BRIGHTNESS,
    MODES,
    KeyframeSelector,
    PoseTriggerConfig,
    SelectorConfig,
    VisualTriggerConfig,
)
from edge.replay.report import contact_sheet, draw_timeline, write_html
from edge.replay.source import SourceError, open_recording

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-replay", description="Keyframe selection on a recorded flight.")
    p.add_argument("source", help="video file, or a folder of images (EuRoC/ASL layout understood)")
    p.add_argument("--model", help="segmentation model (.onnx); needed by modes semantic and full")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--tlog", help="MAVLink telemetry log of the flight: poses for the frames")
    p.add_argument("--time-offset", type=float, default=0.0,
                   help="seconds into the tlog at which the video starts (default 0)")
    p.add_argument("--mode", choices=MODES, default="full")
    p.add_argument("--trigger", choices=("visual", "pose", "both"), default="visual",
                   help="base keyframe trigger (pose needs --tlog)")
    p.add_argument("--t-min", type=float, default=0.15, help="pose trigger: metres since the last keyframe")
    p.add_argument("--r-min", type=float, default=0.15, help="pose trigger: radians since the last keyframe")
    p.add_argument("--fps", type=float, help="frame rate (default: the video's, EuRoC's stamps, or 25)")
    p.add_argument("--max-window", type=int, default=30, help="frames held and cap on a candidate window")
    p.add_argument("--border", type=float, default=0.05, help="border band for the semantic score (fraction)")
    p.add_argument("--paper-window", action="store_true",
                   help="let every frame of the candidate window compete, as the paper does, also those "
                        "that look more like the last selected keyframe than like the base one")
    p.add_argument("--brightness", choices=BRIGHTNESS_SCORES, default=DEFAULT_BRIGHTNESS,
                   help="brightness score: exposure (mean lightness only, the default) or eq3 (the paper's "
                        "formula, which also marks contrast down)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (spinning off)")
    p.add_argument("--realtime", action="store_true", help="deliver frames at the recording's own rate")
    p.add_argument("--limit", type=int, help="stop after this many frames")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--eval", action="store_true",
                   help="also evaluate all modes at equal budgets: Tesseract words and ORB place recognition")
    p.add_argument("--words", help="word list for text recall, e.g. 'BLACK LIVES MATTER' (or @file)")
    p.add_argument("--budgets", default="100,50,20", help="keyframe budgets in %% of the base count")
    p.add_argument("--query-every", type=int, default=10, help="eval: hold back every N-th frame as a place query")
    p.add_argument("--folds", type=int, default=1,
                   help="eval: repeat with this many disjoint held-back query sets (up to --query-every: "
                        "every frame a query once) and pool them")
    p.add_argument("--no-ocr", action="store_true", help="eval: skip the Tesseract part")
    return p


def _fail(msg: str) -> int:
    print(f"edge-replay: error: {msg}", file=sys.stderr)
    return 2


def _words(arg: str | None) -> list[str] | None:
    if not arg:
        return None
    if arg.startswith("@"):
        return Path(arg[1:]).read_text().split()
    return arg.split()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cv2.setNumThreads(1)  # small per-frame images: OpenCV's worker threads only add overhead

    try:
        rec = open_recording(args.source, args.fps)
    except SourceError as exc:
        return _fail(str(exc))
    segmenter = None
    if args.model:
        from edge.segmenter import Segmenter, SegmenterError

        try:
            segmenter = Segmenter(args.model, intra_op_threads=args.threads)
        except SegmenterError as exc:
            return _fail(str(exc))
    elif args.mode in ("semantic", "full"):
        return _fail(f"--mode {args.mode} needs --model (or use --mode base/quality)")
    poses = None
    if args.tlog:
        from edge.tlog import TlogError, read_tlog

        try:
            poses = read_tlog(args.tlog)
        except TlogError as exc:
            return _fail(str(exc))
    elif args.trigger != "visual":
        return _fail(f"--trigger {args.trigger} needs --tlog")
    try:
        budgets = [float(b) for b in args.budgets.split(",") if b.strip()]
        words = _words(args.words)
    except (ValueError, OSError) as exc:
        return _fail(f"bad --budgets/--words: {exc}")

    config = SelectorConfig(
        mode=args.mode, trigger=args.trigger, fps=rec.fps, max_window=args.max_window, border=args.border,
        visual=VisualTriggerConfig(max_frames=None), pose=PoseTriggerConfig(t_min=args.t_min, r_min=args.r_min),
        new_content_only=not args.paper_window, brightness=args.brightness,
    )
    out = Path(args.out)
    try:
        (out / "keyframes").mkdir(parents=True, exist_ok=True)
        (out / "report").mkdir(exist_ok=True)
        kf_file = open(out / "keyframes.jsonl", "w")
        frames_file = open(out / "frames.jsonl", "w")
    except OSError as exc:
        return _fail(f"cannot write to {out}: {exc}")

    frame_records: list[dict] = []

    def on_frame(rec_: dict) -> None:
        frame_records.append(rec_)

    selector = KeyframeSelector(config, segmenter, on_frame=on_frame)
    keyframes: list[dict] = []
    pairs = []
    keep = [] if args.eval else None
    cpu0, wall0 = time.process_time(), time.perf_counter()

    def emit(kfs) -> None:
        for k in kfs:
            d = k.to_dict()
            ok, buf = cv2.imencode(".jpg", k.image, [cv2.IMWRITE_JPEG_QUALITY, args.jpeg_quality])
            if not ok:
                raise OSError(f"cannot encode keyframe {k.frame}")
            (out / "keyframes" / f"{k.frame:06d}.jpg").write_bytes(buf.tobytes())
            kf_file.write(json.dumps(d) + "\n")
            kf_file.flush()  # a crash or a full disk later loses nothing already selected
            keyframes.append(d)
            pairs.append((d, _thumb(k.base_image), _thumb(k.image)))

    source_index: list[int] = []
    n = 0
    try:
        for i, t, img in rec.frames(realtime=args.realtime, limit=args.limit):
            pose = poses.at(t, args.time_offset) if poses is not None else None
            source_index.append(i)
            emit(selector.push(img, t, pose, source_frame=i))
            if keep is not None:
                keep.append((len(source_index) - 1, t, img, pose))
            n += 1
        emit(selector.finish())
        for r in frame_records:
            frames_file.write(json.dumps(r) + "\n")
    except OSError as exc:
        return _fail(f"writing results to {out} failed: {exc} ({len(keyframes)} keyframes were saved)")
    finally:
        kf_file.close()
        frames_file.close()
    if n == 0:
        return _fail(f"no frames could be read from {args.source}")
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0

    summary = {
        "source": str(args.source), "kind": rec.kind, "fps": rec.fps, "frames": n, "skipped_frames": rec.skipped,
        "mode": args.mode, "trigger": args.trigger, "base_keyframes": selector.base_count,
        "selected_keyframes": selector.selected_count,
        "selected_differs_from_base": sum(1 for k in keyframes if k["frame"] != k["base_frame"]),
        "model": None if segmenter is None else {
            "path": segmenter.info.path, "precision": segmenter.info.precision,
            "input_size": list(segmenter.info.input_size), "threads": segmenter.threads},
        "model_frames": selector.model_frames, "model_calls": selector.model_calls,
        "latency_bound_frames": selector.latency_bound_frames, "max_window": args.max_window,
        "brightness": args.brightness, "new_content_only": not args.paper_window,
        "cpu_ms_per_frame": round(1000 * cpu / n, 3), "wall_ms_per_frame": round(1000 * wall / n, 3),
        "stage_cpu_ms_per_frame": {k: round(v, 3) for k, v in selector.cost_per_frame_ms().items()},
        "tlog": None if poses is None else {"path": poses.path, "time_offset": args.time_offset,
                                            "counts": poses.counts, "sessions": poses.sessions},
        "frames_with_pose": sum(1 for k in keyframes if k.get("pose")),
    }
    evaluation = None
    if args.eval:
        from edge.evaluation.experiment import evaluate_recording
        from edge.evaluation.ocr import tesseract_available

        do_ocr = not args.no_ocr
        if do_ocr and not tesseract_available():
            print("edge-replay: tesseract not found (Debian tesseract-ocr): text evaluation skipped", file=sys.stderr)
            do_ocr = False
        evaluation = evaluate_recording(
            keep, config, segmenter, budgets=budgets, words=words, query_every=args.query_every, ocr=do_ocr,
            folds=args.folds,
            log=lambda m: print(m, file=sys.stderr),
        )
        (out / "eval.json").write_text(json.dumps(evaluation, indent=1))
    try:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        draw_timeline(frame_records, keyframes, out / "report" / "timeline.png")
        contact_sheet(pairs, out / "report" / "contact_sheet.jpg")
        write_html(out / "report.html", summary, keyframes, evaluation)
    except OSError as exc:
        return _fail(f"writing the report to {out} failed: {exc} (keyframes.jsonl and JPEGs are complete)")
    print(f"{n} frames, {selector.base_count} base keyframes, {selector.selected_count} selected "
          f"({summary['selected_differs_from_base']} differ from base); "
          f"{summary['cpu_ms_per_frame']:.2f} ms CPU/frame; report: {out / 'report.html'}")
    if evaluation:
        _print_eval(evaluation)
    return 0


def _thumb(img):
    if img is None:
        return None
    w = 240
    return cv2.resize(img, (w, max(1, int(round(img.shape[0] * w / img.shape[1])))), interpolation=cv2.INTER_AREA)


def _print_eval(ev: dict) -> None:
    modes = ev["modes"]
    if "ocr" in ev:
        metric = "mean_recall" if ev["ocr"]["wordlist"] else "words_per_keyframe"
        print(f"text ({metric}):  budget  n  " + "  ".join(f"{m:>8}" for m in modes))
        for row in ev["ocr"]["budgets"]:
            print(f"  {row['budget']:>5g}% {row['count']:>5.1f}  " + "  ".join(
                f"{row['modes'][m][metric]:8.3f}" for m in modes))
    for key, label in (("place", "place"), ("place_verified", "place, verified")):
        if key not in ev:
            continue
        print(f"{label} (top-1 / top-5):  budget  n  " + "  ".join(f"{m:>11}" for m in modes))
        for row in ev[key]["budgets"]:
            print(f"  {row['budget']:>5g}% {row['count']:>5.1f}  " + "  ".join(
                f"{row['modes'][m]['top1']:.2f}/{row['modes'][m]['top5']:.2f}" for m in modes))
        print(f"{label} top-1 vs base (95 % paired-bootstrap interval):")
        for row in ev[key]["budgets"]:
            print(f"  {row['budget']:>5g}%  " + "  ".join(
                f"{m} {d['top1']['delta']:+.2f} [{d['top1']['lo']:+.2f}, {d['top1']['hi']:+.2f}]"
                + (" worse" if d["top1"]["hi"] < 0 else "") for m, d in row.get("vs_base", {}).items()))

if __name__ == "__main__":
    sys.exit(main())
