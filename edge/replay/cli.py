"""edge-replay VIDEO_OR_IMAGE_DIR --model M.onnx --out DIR [--tlog FLIGHT.tlog] [--mode MODE] [--eval]

Runs :class:`edge.keyframes.KeyframeSelector` — the code path the daemon runs on live frames — over
a recording, as fast as possible or at its native rate (``--realtime``), and writes:

* ``DIR/keyframes.jsonl`` — one line per selected keyframe (frame, t, mode, base_frame, scores, pose)
* ``DIR/keyframes/NNNNNN.jpg`` — the selected frames
* ``DIR/frames.jsonl`` — per-frame raw scores (the timeline's data)
* ``DIR/report/timeline.png``, ``DIR/report/contact_sheet.jpg``, ``DIR/report.html``
* ``DIR/summary.json``; with ``--eval``, ``DIR/eval.json`` and the evaluation tables in the report,
  and the words read on each keyframe's base and selected frame (``keyframes_words.jsonl``, the
  contact sheet, the keyframe table).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import cv2

from edge import cli

from edge.keyframes import (
    BRIGHTNESS_SCORES,
    VISUAL_RULES,
    DEFAULT_BRIGHTNESS,
    DEFAULT_SHARPNESS,
    MODES,
    SHARPNESS_SCORES,
    KeyframeSelector,
    PoseTriggerConfig,
    SelectorConfig,
    VisualTriggerConfig,
)
from edge.evaluation.ocr import READERS, normalise_word
from edge.replay.report import contact_sheet, draw_timeline, write_html
from edge.replay.source import SourceError, open_recording

__all__ = ["main", "build_parser"]


PROG = "edge-replay"


def _number(kind, lo=None, hi=None, lo_open=False, hi_open=False):
    """An argparse type: a finite ``kind`` within [lo, hi] (open ends where asked)."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if v != v or v in (float("inf"), float("-inf")) or \
                (lo is not None and (v <= lo if lo_open else v < lo)) or \
                (hi is not None and (v >= hi if hi_open else v > hi)):
            lo_s = "" if lo is None else f"{'>' if lo_open else '>='} {lo:g}"
            hi_s = "" if hi is None else f"{'<' if hi_open else '<='} {hi:g}"
            raise argparse.ArgumentTypeError(f"must be {' and '.join(x for x in (lo_s, hi_s) if x)}, got {text}")
        return v
    parse.__name__ = kind.__name__
    return parse


def build_parser() -> cli.Parser:
    p = cli.make_parser(PROG, "Keyframe selection on a recorded flight (the daemon's code path, offline), "
                              "with a report and an optional evaluation of the modes.")
    p.add_argument("source", help="video file, or a folder of images (EuRoC/ASL layout understood)")
    p.add_argument("--model", help="segmentation model (.onnx); needed by modes semantic and full")
    cli.add_out(p, "output folder (required)")
    p.add_argument("--tlog", help="MAVLink telemetry log of the flight: poses for the frames")
    p.add_argument("--time-offset", type=float, default=0.0,
                   help="seconds into the tlog at which the video starts (default 0)")
    p.add_argument("--mode", choices=MODES, default="full",
                   help="what picks the keyframe in each window: base (the V-SLAM trigger's own frame), quality "
                        "(sharpness and brightness), semantic (text), full (quality and text, the paper's)")
    p.add_argument("--trigger", choices=("visual", "pose", "both"), default="visual",
                   help="base keyframe trigger (pose needs --tlog)")
    p.add_argument("--rule", choices=VISUAL_RULES, default="orb-slam2",
                   help="visual trigger: orb-slam2 (ORB-SLAM2's NeedNewKeyFrame, the default) or timer (also a "
                        "keyframe every fps frames while tracking holds)")
    p.add_argument("--t-min", type=_number(float, 0), default=0.15, help="pose trigger: metres since the last keyframe")
    p.add_argument("--r-min", type=_number(float, 0), default=0.15, help="pose trigger: radians since the last keyframe")
    p.add_argument("--fps", type=_number(float, 0, lo_open=True),
                   help="frame rate (default: the video's, EuRoC's stamps, or 25)")
    p.add_argument("--max-window", type=_number(int, 1), default=30, help="frames held and cap on a candidate window")
    p.add_argument("--border", type=_number(float, 0, 0.5, hi_open=True), default=0.05,
                   help="border band for the semantic score, a fraction of each side in [0, 0.5)")
    p.add_argument("--paper-window", action="store_true",
                   help="let every frame of the candidate window compete, as the paper does, also those "
                        "that look more like the last selected keyframe than like the base one")
    p.add_argument("--brightness", choices=BRIGHTNESS_SCORES, default=DEFAULT_BRIGHTNESS,
                   help="brightness score: exposure (mean lightness only, the default) or eq3 (the paper's "
                        "formula, which also marks contrast down)")
    p.add_argument("--sharpness", choices=SHARPNESS_SCORES, default=DEFAULT_SHARPNESS,
                   help="sharpness score: laplacian (the paper's eq. 2, Laplacian energy) or relative (the "
                        "Laplacian's share of the gradient energy: blind to how much detail is in view)")
    p.add_argument("--threads", type=_number(int, 1), default=2, help="ONNX Runtime intra-op threads (spinning off)")
    p.add_argument("--realtime", action="store_true", help="deliver frames at the recording's own rate")
    p.add_argument("--limit", type=_number(int, 1), help="stop after this many frames (default: all)")
    p.add_argument("--jpeg-quality", type=_number(int, 1, 100), default=90, help="quality of the keyframe JPEGs")
    p.add_argument("--eval", action="store_true",
                   help="also evaluate all modes at equal budgets: words read and ORB place recognition")
    p.add_argument("--reader", choices=READERS,
                   help="eval: the text reader, ppocr (PP-OCRv4, the [eval] extra; the default when installed) "
                        "or tesseract")
    p.add_argument("--words", help="word list for text recall, e.g. 'BLACK LIVES MATTER' (or @file)")
    p.add_argument("--ground-truth", metavar="WORDS.jsonl",
                   help="eval: the words present in each frame, one {\"frame\": N, \"words\": [...]} line per "
                        "frame (N: the frame's index in the recording), instead of --words")
    p.add_argument("--ocr-cache", metavar="FILE",
                   help="eval: keep the words read per frame in FILE and reuse them on the next run")
    p.add_argument("--budgets", default="100,50,20", help="keyframe budgets in %% of the base count")
    p.add_argument("--query-every", type=_number(int, 2), default=10,
                   help="eval: hold back every N-th frame as a place query")
    p.add_argument("--folds", type=_number(int, 1), default=1,
                   help="eval: repeat with this many disjoint held-back query sets (up to --query-every: "
                        "every frame a query once) and pool them")
    p.add_argument("--no-ocr", action="store_true", help="eval: skip the text part")
    cli.add_json(p, "the run's summary (summary.json)")
    return p


def _fail(msg: str) -> int:
    return cli.fail(PROG, msg, cli.EXIT_USAGE)


def _flag_names(message: str) -> str:
    """``max_window must be > 0`` -> ``--max-window must be > 0``: say it as the user typed it."""
    return re.sub(r"\b(max_window|border|fps|mode|trigger|brightness|sharpness)\b",
                  lambda m: "--" + m.group(1).replace("_", "-"), message)


def _selector_config(args: argparse.Namespace, fps: float) -> SelectorConfig:
    """The selection settings the flags give (checked before any file is opened, used after)."""
    return SelectorConfig(
        mode=args.mode, trigger=args.trigger, fps=fps, max_window=args.max_window, border=args.border,
        visual=VisualTriggerConfig(rule=args.rule, max_frames=None),
        pose=PoseTriggerConfig(t_min=args.t_min, r_min=args.r_min),
        new_content_only=not args.paper_window, brightness=args.brightness, sharpness=args.sharpness,
    )


def _words(arg: str | None) -> list[str] | None:
    if not arg:
        return None
    if arg.startswith("@"):
        return Path(arg[1:]).read_text().split()
    return arg.split()


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.out is None:
        p.error("give the output folder: -o/--out DIR")
    if args.folds > args.query_every:
        p.error(f"--folds {args.folds} is more than --query-every {args.query_every}")
    return cli.run_command(PROG, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)  # small per-frame images: OpenCV's worker threads only add overhead
    try:  # the selection settings first: they need no file
        _selector_config(args, args.fps or 25.0).validate()
        budgets = [float(b) for b in args.budgets.split(",") if b.strip()]
        if not budgets or any(not 0 < b <= 100 for b in budgets):
            raise ValueError(f"--budgets must be percentages in (0, 100], got {args.budgets!r}")
    except ValueError as exc:
        return _fail(_flag_names(str(exc)))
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
        words = _words(args.words)
    except (ValueError, OSError) as exc:
        return _fail(f"bad --words: {exc}")
    ground_truth = None
    if args.ground_truth:
        from edge.evaluation.sweeps import read_ground_truth

        if words:
            return _fail("give --words or --ground-truth, not both")
        try:
            ground_truth = read_ground_truth(args.ground_truth)
        except FileNotFoundError:
            return _fail(f"ground truth not found: {args.ground_truth}")
        except (ValueError, OSError) as exc:
            return _fail(f"bad --ground-truth: {exc}")
    reader = None
    if args.eval and not args.no_ocr:
        from edge.evaluation.ocr import OcrError, WordCache, default_reader, make_reader

        name = args.reader or default_reader()
        if name is None:
            cli.warn(PROG, "no text reader installed (pip install 'mininet-edge[eval]', or tesseract-ocr): "
                           "text evaluation skipped", args.verbosity)
        else:
            try:
                reader = make_reader(name, threads=args.threads)
                if args.ocr_cache:
                    reader = WordCache(args.ocr_cache, reader)
            except (OcrError, OSError) as exc:
                return _fail(str(exc))

    config = _selector_config(args, rec.fps)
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
    total = min(x for x in (rec.frame_count, args.limit) if x) if (rec.frame_count or args.limit) else None
    bar = cli.Progress(PROG, total, enabled=args.verbosity >= 0, unit="frames")
    bar.stage("selecting")
    try:
        for i, t, img in rec.frames(realtime=args.realtime, limit=args.limit):
            bar.update(n)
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
        bar.update(n)
        bar.close()
        kf_file.close()
        frames_file.close()
    if n == 0:
        return _fail(f"no frames could be read from {args.source}")
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0

    summary = {
        "source": str(args.source), "kind": rec.kind, "fps": rec.fps, "frames": n, "skipped_frames": rec.skipped,
        "mode": args.mode, "trigger": args.trigger, "visual_rule": args.rule, "base_keyframes": selector.base_count,
        "selected_keyframes": selector.selected_count,
        "selected_differs_from_base": sum(1 for k in keyframes if k["frame"] != k["base_frame"]),
        "model": None if segmenter is None else {
            "path": segmenter.info.path, "precision": segmenter.info.precision,
            "input_size": list(segmenter.info.input_size), "threads": segmenter.threads},
        "model_frames": selector.model_frames, "model_calls": selector.model_calls,
        "latency_bound_frames": selector.latency_bound_frames, "max_window": args.max_window,
        "brightness": args.brightness, "sharpness": args.sharpness,
        "new_content_only": not args.paper_window,
        "cpu_ms_per_frame": round(1000 * cpu / n, 3), "wall_ms_per_frame": round(1000 * wall / n, 3),
        "stage_cpu_ms_per_frame": {k: round(v, 3) for k, v in selector.cost_per_frame_ms().items()},
        "tlog": None if poses is None else {"path": poses.path, "time_offset": args.time_offset,
                                            "counts": poses.counts, "sessions": poses.sessions},
        "frames_with_pose": sum(1 for k in keyframes if k.get("pose")),
    }
    evaluation = None
    sheet_words = None
    if args.eval:
        from edge.evaluation.experiment import evaluate_recording

        # positions in the stream (what the selector counts) ↔ the recording's own frame indices
        words_of = None if ground_truth is None else {p: ground_truth.get(i, []) for p, i in enumerate(source_index)}
        read: dict[int, list[str]] = {}
        evaluation = evaluate_recording(
            keep, config, segmenter, budgets=budgets, words=words, words_of=words_of,
            query_every=args.query_every, ocr=reader is not None, reader=reader, read=read, folds=args.folds,
            log=(lambda m: print(m, file=sys.stderr)) if args.verbosity >= 0 else (lambda m: None),
        )
        if reader is not None:
            sheet_words = _keyframe_words(keyframes, keep, read, reader, words, words_of)
            evaluation["keyframes_words"] = sheet_words
        try:
            (out / "eval.json").write_text(json.dumps(evaluation, indent=1))
            if sheet_words is not None:
                with open(out / "keyframes_words.jsonl", "w") as f:
                    for rec_ in sheet_words:
                        f.write(json.dumps(rec_) + "\n")
        except OSError as exc:
            return _fail(f"writing the evaluation to {out} failed: {exc} (keyframes.jsonl and JPEGs are complete)")
    try:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        draw_timeline(frame_records, keyframes, out / "report" / "timeline.png")
        contact_sheet(pairs, out / "report" / "contact_sheet.jpg", words=sheet_words)
        write_html(out / "report.html", summary, keyframes, evaluation, words=sheet_words)
    except OSError as exc:
        return _fail(f"writing the report to {out} failed: {exc} (keyframes.jsonl and JPEGs are complete)")
    if args.json:
        print(json.dumps(summary, indent=1))
        return cli.EXIT_OK
    print(f"{n} frames, {selector.base_count} base keyframes, {selector.selected_count} selected "
          f"({summary['selected_differs_from_base']} differ from base); "
          f"{summary['cpu_ms_per_frame']:.2f} ms CPU/frame; report: {out / 'report.html'}")
    if evaluation:
        _print_eval(evaluation)
    return 0


def _keyframe_words(keyframes: list[dict], keep: list, read: dict, reader, words, words_of) -> list[dict]:
    """Per keyframe of the run, the words read on its base frame and on the selected frame, and
    which of the words present (``--words`` or the frame's ground truth) each of them read."""
    todo = sorted({i for k in keyframes for i in (k["base_frame"], k["frame"])} - set(read))
    for n in range(0, len(todo), 8):
        chunk = todo[n : n + 8]
        read.update(zip(chunk, reader.words([keep[i][2] for i in chunk])))

    def side(i):
        target = sorted({normalise_word(w) for w in ((words or []) if words_of is None else words_of.get(i, []))} - {""})
        got = read[i]
        return {"frame": i, "read": got, "present": target, "read_present": sorted(set(target) & set(got))}

    return [{"keyframe": k["frame"], "base": side(k["base_frame"]), "selected": side(k["frame"])} for k in keyframes]


def _thumb(img):
    if img is None:
        return None
    w = 240
    return cv2.resize(img, (w, max(1, int(round(img.shape[0] * w / img.shape[1])))), interpolation=cv2.INTER_AREA)


def _print_eval(ev: dict) -> None:
    modes = ev["modes"]
    if "ocr" in ev:
        ocr = ev["ocr"]
        metric = "mean_recall" if ocr["wordlist"] else "words_per_keyframe"
        print(f"text ({metric}, read by {ocr['reader']['name']}):  budget  n  " + "  ".join(f"{m:>8}" for m in modes))
        for row in ocr["budgets"]:
            print(f"  {row['budget']:>5g}% {row['count']:>5.1f}  " + "  ".join(
                f"{row['modes'][m][metric]:8.3f}" for m in modes))
        if any(row.get("vs_base") for row in ocr["budgets"]):
            print("text recall vs base (paired by window, 95 % bootstrap interval):")
            for row in ocr["budgets"]:
                print(f"  {row['budget']:>5g}%  " + "  ".join(
                    f"{m} {d['mean_recall']['delta']:+.3f} [{d['mean_recall']['lo']:+.3f}, {d['mean_recall']['hi']:+.3f}]"
                    for m, d in row.get("vs_base", {}).items()))
    for key, label in (("place", "place"), ("place_verified", "place, verified")):
        if key not in ev:
            continue
        print(f"{label} (top-1 / top-5):  budget  n  " + "  ".join(f"{m:>11}" for m in modes))
        for row in ev[key]["budgets"]:
            print(f"  {row['budget']:>5g}% {row['count']:>5.1f}  " + "  ".join(
                f"{row['modes'][m]['top1']:.2f}/{row['modes'][m]['top5']:.2f}" for m in modes))
        print(f"{label} top-1 vs base (95 % paired-bootstrap interval, resampling the windows between base keyframes):")
        for row in ev[key]["budgets"]:
            print(f"  {row['budget']:>5g}%  " + "  ".join(
                f"{m} {d['top1']['delta']:+.2f} [{d['top1']['lo']:+.2f}, {d['top1']['hi']:+.2f}]"
                + (" worse" if d["top1"]["hi"] < 0 else "") for m, d in row.get("vs_base", {}).items())
                + (f"  ({row['windows']} windows)" if row.get("windows") else ""))


if __name__ == "__main__":
    sys.exit(main())
