"""The paper's keyframe evaluation (Fig. 6) on the shared recordings, all modes at equal budgets.

    python bench/replay_eval.py --model M.onnx [--only text,icdar-pan,icdar-val,euroc,motion,hover]
        [--reader ppocr|tesseract] [--rule orb-slam2|timer] [--folds N] [--out bench/out/replay_eval.json]
    python bench/replay_eval.py --summarise A.json B.json     (runs split over processes, counted as one family)
    python bench/replay_eval.py --write DIR --only icdar-pan,icdar-val   (the synthetic recordings as image
        folders with words.jsonl, for edge-replay --ground-truth)

Per recording: the words a reader (PP-OCRv4 by default) reads on the keyframes, against the words
present in each frame (the recording's per-frame ground truth, or a word list), and ORB
bag-of-words place recognition of held-back query frames (scored with the time label and with
the geometric check), at 100 / 50 / 20 % of the base keyframe count. Protocol:
edge/evaluation/experiment.py and docs/keyframes.md. What each frame read is cached in
``--ocr-cache`` (default bench/out/ocr-cache.jsonl, keyed by the frame's pixels and the reader's
settings), so a rerun with another model reads only the frames it newly selects.
``--folds``: how many disjoint held-back query sets per recording (default: all of them, i.e.
every frame is a query once, where no OCR runs; 3 where it does, OCR being most of the time).

Recordings (``edge/evaluation/sweeps.py`` makes the synthetic ones, the same bit for bit on every
run; their digests are printed):

* ``text``: the shared text video, "#BLACK LIVES MATTER" in view throughout (word list).
* ``icdar-pan``: ICDAR 2015 test images 201–250 (the 25 with at least 3 legible words), a camera
  sweep (pan, drift, zoom 0.7–1.4×) with motion-blur and exposure bursts, 40 frames a scene,
  800×450, seed 0; per-frame ground truth.
* ``icdar-val``: the same sweep over the validation images 901–1000 of ``icdar2015_train`` (the 65
  with at least 3 legible words), 24 frames a scene, 640×360, seed 2.
* ``icdar-light``: test 201–250 again under changing light (exposure swings with clipping and
  noise, veiling glare), seed 1.
* ``euroc``, ``motion``, ``hover``: real recordings without text (place recognition only).
* ``drone-pan``, ``drone-light``: the sweeps over the 18 Brighton-beach drone survey photos.

The text model never trained on any of these photos (it trained on ICDAR test 1–200 and
``icdar2015_train`` 1–900); a model scores its own training images too well, which would flatter
``semantic``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.evaluation.experiment import evaluate_recording  # noqa: E402
from edge.evaluation.ocr import READERS, OcrError, WordCache, default_reader, make_reader  # noqa: E402
from edge.evaluation.place import holm  # noqa: E402
from edge.evaluation.sweeps import icdar_sweep, photo_sweep, recording_digest, write_recording  # noqa: E402
from edge.host_cpu import host_line  # noqa: E402
from edge.keyframes import (  # noqa: E402
    BRIGHTNESS_SCORES,
    DEFAULT_BRIGHTNESS,
    DEFAULT_SHARPNESS,
    SHARPNESS_SCORES,
    SelectorConfig,
    VisualTriggerConfig,
)
from edge.keyframes.triggers import VISUAL_RULES  # noqa: E402
from edge.replay.source import open_recording  # noqa: E402

DATA = REPO.parent / "shared" / "data"
VIDEOS = {
    # name: (path, word list or None, query_every)
    "text": (DATA / "videos" / "pexels_sample_video_for_text.mp4", ["BLACK", "LIVES", "MATTER"], 10),
    "euroc": (DATA / "euroc_v1_01_micro", None, 5),
    "motion": (DATA / "videos" / "pexels_sample_video_for_motion.mp4", None, 10),
    "hover": (DATA / "videos" / "intel_car-detection.mp4", None, 10),
}
SWEEPS = {
    # name: (what, builder) -> (frames, words_of or None)
    "icdar-pan": ("ICDAR 2015 test 201-250, camera sweep (pan, zoom, blur, exposure)",
                  lambda: icdar_sweep(DATA / "icdar2015", range(201, 251), seed=0)),
    "icdar-val": ("ICDAR 2015 train 901-1000 (validation), camera sweep",
                  lambda: icdar_sweep(DATA / "icdar2015_train", range(901, 1001), seed=2, frames_per_scene=24,
                                      view=(640, 360))),
    "icdar-light": ("ICDAR 2015 test 201-250, camera sweep under changing light",
                    lambda: icdar_sweep(DATA / "icdar2015", range(201, 251), seed=1, light=True)),
    "drone-pan": ("Brighton-beach drone survey photos, camera sweep", lambda: (photo_sweep(_drone_photos()), None)),
    "drone-light": ("Brighton-beach drone survey photos, camera sweep under changing light",
                    lambda: (photo_sweep(_drone_photos(), seed=1, light=True), None)),
}


def _drone_photos():
    return sorted((DATA / "drone_aerial_brighton_beach" / "images_2000px").glob("*.[jJ][pP][gG]"))


def load(name: str):
    """(frames, words, words_of, fps, query_every, label) of one recording."""
    if name in SWEEPS:
        label, build = SWEEPS[name]
        frames, words_of = build()
        return frames, None, words_of, 25.0, 10, f"{label}, sha256 {recording_digest(frames, words_of)[:16]}"
    if name not in VIDEOS:
        raise SystemExit(f"unknown recording {name!r}; use {', '.join(list(VIDEOS) + list(SWEEPS))}")
    path, words, q_every = VIDEOS[name]
    rec = open_recording(path)
    frames = [(i, t, img, None) for i, t, img in rec.frames()]
    return frames, words, None, rec.fps, q_every, path.name


def _print_vs_base(rows, metric: str, digits: int, mark_better: bool = False, windows: bool = False) -> None:
    """One line per budget: each mode's difference to base on ``metric`` with its interval."""
    for row in rows:
        parts = []
        for m, d in row.get("vs_base", {}).items():
            v = d[metric]
            tag = " WORSE" if v["hi"] < 0 else " BETTER" if mark_better and v["lo"] > 0 else ""
            parts.append(f"{m} {v['delta']:+.{digits}f} [{v['lo']:+.{digits}f}, {v['hi']:+.{digits}f}]{tag}")
        if parts and windows and row.get("windows"):
            parts.append(f"({row['windows']} windows)")
        print(f"    {row['budget']:>4g}%  " + "  ".join(parts))


def _print_family(results: dict, mode: str = "full", place_metric: str = "top1", label: str = "") -> None:
    """``mode`` vs base over every cell of the run (recording x metric x budget): how many cells
    read worse at 95 % each, how many that is by luck alone, and which survive Holm's correction.
    Cells where not one item differs (e.g. both sets recognise every query) cannot be worse and
    are left out, so they do not dilute the correction. ``place_metric`` "top1_queries": the place
    intervals resampled by query instead of by window (the protocol before 2026-12-23)."""
    fams = {f"place{label}": []} if label else {"place": [], "text": []}
    for name, ev in results.items():
        for key, metric in (("place", place_metric), ("place_verified", place_metric), ("ocr", "mean_recall")):
            if label and key == "ocr":
                continue
            for row in ev.get(key, {}).get("budgets", []):
                d = row.get("vs_base", {}).get(mode, {}).get(metric)
                if d is not None and "p_worse" in d and not (d["lo"] == d["hi"] == d["delta"] == 0.0):
                    fams["text" if key == "ocr" else f"place{label}"].append((f"{name} {key} {row['budget']:g}%", d))
    if not any(fams.values()):
        print(f"  {mode} vs base: no cell with a p-value (results written before p_worse existed?)")
    for fam, cells in fams.items():
        if not cells:
            continue
        raw = [c for c, d in cells if d["hi"] < 0]
        kept = [c for (c, _), r in zip(cells, holm([d["p_worse"] for _, d in cells])) if r]
        print(f"  {mode} vs base, {fam}: {len(cells)} cells; worse at 95 % each: {len(raw)} "
              f"({', '.join(raw) or 'none'}; by luck alone about {0.025 * len(cells):.1f} if nothing differed); "
              f"worse after Holm over the {len(cells)} cells: {', '.join(kept) or 'none'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model")
    ap.add_argument("--summarise", nargs="+", metavar="JSON",
                    help="no evaluation: the family summary over the recordings of these --out files together")
    ap.add_argument("--only", default="text,icdar-pan,icdar-val,euroc,motion,hover")
    ap.add_argument("--budgets", default="100,50,20")
    ap.add_argument("--max-window", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reader", choices=READERS + ("none",),
                    help="text reader (default: ppocr where installed, else tesseract; none: place only)")
    ap.add_argument("--ocr-cache", default=str(REPO / "bench" / "out" / "ocr-cache.jsonl"),
                    help="words read per frame, reused across runs ('' for none)")
    ap.add_argument("--rule", choices=VISUAL_RULES, default="orb-slam2",
                    help="the visual base trigger's rule: orb-slam2 (the default) or timer (also every fps frames)")
    ap.add_argument("--paper-window", action="store_true",
                    help="every window frame competes (the paper as written), not only those showing new content")
    ap.add_argument("--brightness", default=DEFAULT_BRIGHTNESS, choices=BRIGHTNESS_SCORES,
                    help="sc_BR: exposure (mean lightness only, the default) or eq3 (the paper's formula)")
    ap.add_argument("--sharpness", default=DEFAULT_SHARPNESS, choices=SHARPNESS_SCORES,
                    help="sc_BL: laplacian (the paper's eq. 2) or relative (its share of the gradient energy)")
    ap.add_argument("--random-control", action="store_true",
                    help="add the control 'random': a random frame of each window quality competed over "
                         "(what moving a keyframe costs, whatever frame it moves to)")
    ap.add_argument("--folds", type=int, default=0,
                    help="held-back query sets per recording (0: all without OCR, 3 with OCR)")
    ap.add_argument("--write", metavar="DIR", help="write the --only synthetic recordings to DIR/<name>/ and stop")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "replay_eval.json"))
    args = ap.parse_args()
    if args.summarise:
        merged = {}
        for f in args.summarise:
            merged.update(json.loads(Path(f).read_text())["results"])
        print(f"recordings: {', '.join(merged)}")
        _print_family(merged)
        _print_family(merged, place_metric="top1_queries", label=" (resampled by query)")
        _print_targets(merged)
        return 0
    cv2.setNumThreads(1)
    if not DATA.is_dir():
        print(f"shared data not found at {DATA}", file=sys.stderr)
        return 2
    if args.write:
        for name in args.only.split(","):
            if name not in SWEEPS:
                print(f"{name}: not a synthetic recording, nothing to write")
                continue
            frames, _, words_of, fps, _, label = load(name)
            print(f"{name}: {len(frames)} frames, {label} -> {write_recording(frames, words_of, Path(args.write) / name, fps)}")
        return 0
    if not args.model:
        ap.error("--model is required (unless --summarise or --write)")
    from edge.segmenter import Segmenter

    seg = Segmenter(args.model, intra_op_threads=args.threads)
    print(f"host: {host_line()}")
    print(f"model {args.model}: {seg.info.precision}, {seg.info.input_size[0]}x{seg.info.input_size[1]}, "
          f"batch {'dynamic' if seg.info.batch_dim is None else seg.info.batch_dim}; base trigger rule {args.rule}")
    reader = None
    try:
        name = args.reader or default_reader()
        if name not in (None, "none"):
            reader = make_reader(name, threads=args.threads)
            if args.ocr_cache:
                reader = WordCache(args.ocr_cache, reader)
    except OcrError as e:
        print(f"bench: {e}", file=sys.stderr)
        return 2
    print(f"text reader: {reader.name if reader else 'none (text evaluation skipped)'}")
    budgets = [float(b) for b in args.budgets.split(",")]
    results = {}
    for name in args.only.split(","):
        frames, words, words_of, fps, q_every, label = load(name)
        config = SelectorConfig(mode="full", fps=fps, max_window=args.max_window,
                                visual=VisualTriggerConfig(rule=args.rule, max_frames=None),
                                new_content_only=not args.paper_window, brightness=args.brightness,
                                sharpness=args.sharpness)
        t0 = time.time()
        do_ocr = (words or words_of) is not None and reader is not None
        folds = args.folds or (3 if do_ocr else q_every)
        modes = ("base", "quality", "semantic", "full") + (("random",) if args.random_control else ())
        ev = evaluate_recording(frames, config, seg, modes=modes, budgets=budgets, words=words, words_of=words_of,
                                query_every=q_every, ocr=do_ocr, reader=reader, folds=folds,
                                log=lambda m: print("  " + m, file=sys.stderr, flush=True))
        ev["recording"] = label
        results[name] = ev
        print(f"\n== {name}: {label}, {len(frames)} frames @ {fps:g} fps, {ev['base_count']} base keyframes in fold 0 "
              f"({time.time() - t0:.0f} s)")
        modes = ev["modes"]
        if "ocr" in ev:
            what = " ".join(words) if words else "the words present in each frame"
            print(f"  text, mean per-keyframe recall of {what} (set recall in brackets), read by "
                  f"{ev['ocr']['reader']['name']}, mean of {ev['folds']} folds")
            for row in ev["ocr"]["budgets"]:
                print(f"    {row['budget']:>4g}% n={row['count']:>5.1f}  " + "  ".join(
                    f"{m} {row['modes'][m]['mean_recall']:.3f} ({row['modes'][m]['set_recall']:.2f})" for m in modes))
            print("  text, recall difference to base, paired by window, with 95 % bootstrap interval")
            _print_vs_base(ev["ocr"]["budgets"], "mean_recall", 3, mark_better=True)
            print("  text, words read per keyframe, difference to base (every window paired)")
            _print_vs_base(ev["ocr"]["budgets"], "hits", 3, mark_better=True)
        for key, what in (("place", "place (time label: a bracketing keyframe)"),
                          ("place_verified", "place (verified: a keyframe passing the geometric check)")):
            if key not in ev:
                continue
            print(f"  {what}, top-1 / top-5 of {ev[key]['queries']} held-back queries "
                  f"({ev['folds']} fold{'s' if ev['folds'] > 1 else ''} of every {q_every}th frame)")
            for row in ev[key]["budgets"]:
                print(f"    {row['budget']:>4g}% n={row['count']:>5.1f}  " + "  ".join(
                    f"{m} {row['modes'][m]['top1']:.2f}/{row['modes'][m]['top5']:.2f}" for m in modes))
            print("  top-1 difference to base with 95 % paired-bootstrap interval over the base windows the queries "
                  "lie in (worse only when all of it < 0)")
            _print_vs_base(ev[key]["budgets"], "top1", 2, mark_better=True, windows=True)
            print("  the same, resampled by query (treats the queries as independent)")
            _print_vs_base(ev[key]["budgets"], "top1_queries", 2, mark_better=True)
        for b in budgets:
            sets = ev["sets"][f"{b:g}"]
            same = {m: len(set(sets[m]) & set(sets["base"])) for m in modes if m != "base"}
            print(f"    {b:>4g}% (fold 0): keyframes equal to base: " + ", ".join(f"{m} {v}/{len(sets['base'])}"
                                                                      for m, v in same.items()))
        out = Path(args.out)  # written after each recording: a long run that stops keeps what it measured
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"model": args.model, "rule": args.rule, "results": results}, indent=1))
    print("\n== the whole run, one family of comparisons per metric kind")
    _print_family(results)
    _print_family(results, place_metric="top1_queries", label=" (resampled by query)")
    _print_targets(results)
    print(f"\nwrote {args.out}")
    return 0


def _print_targets(results: dict, points: float = 0.05) -> None:
    """Issue 22's text target: full ≥ base + 5 points of recall at 50 % and 20 %, interval above 0."""
    for name, ev in results.items():
        if "ocr" not in ev:
            continue
        for row in ev["ocr"]["budgets"]:
            if row["budget"] not in (50, 20) or "full" not in row.get("vs_base", {}):
                continue
            d = row["vs_base"]["full"]["mean_recall"]
            ok = d["delta"] >= points and d["lo"] > 0
            print(f"  target {name} {row['budget']:g}%: full - base {d['delta']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] "
                  f"(>= +{points:.2f}, interval above 0): {'MET' if ok else 'not met'}")


if __name__ == "__main__":
    sys.exit(main())
