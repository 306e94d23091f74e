"""The paper's keyframe evaluation (Fig. 6) on the shared recordings, all modes at equal budgets.

    python bench/replay_eval.py --model M.onnx [--only text,icdar-pan,euroc,motion,hover] [--folds N] [--out bench/out/replay_eval.json]
    python bench/replay_eval.py --summarise A.json B.json     (runs split over processes, counted as one family)

Per recording: words Tesseract reads on the keyframes (recall of a word list where the recording
has known text) and ORB bag-of-words place recognition of held-back query frames (scored with the
time label and with the geometric check), at 100 / 50 / 20 % of the base keyframe count.
Protocol: edge/evaluation/experiment.py and docs/keyframes.md.
``--folds``: how many disjoint held-back query sets per recording (default: all of them, i.e.
every frame is a query once, where no OCR runs; 3 where it does, OCR being most of the time).
Not in the default set, kept out of the recordings the selection's variants were compared on
(docs/keyframes.md): ``drone-pan``, the synthetic sweep over the drone survey photos; ``icdar-light``
and ``drone-light``, sweeps under changing light (auto-exposure swings with sensor clipping and
noise, veiling glare) over the ICDAR test images and the drone photos.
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
from edge.evaluation.ocr import tesseract_available  # noqa: E402
from edge.evaluation.place import holm  # noqa: E402
from edge.keyframes import BRIGHTNESS_SCORES, DEFAULT_BRIGHTNESS, SelectorConfig, VisualTriggerConfig  # noqa: E402
from edge.replay.source import open_recording  # noqa: E402
from edge.segmenter import Segmenter  # noqa: E402

DATA = REPO.parent / "shared" / "data"
RECORDINGS = {
    # name: (path, word list or None, query_every)
    "text": (DATA / "videos" / "pexels_sample_video_for_text.mp4", ["BLACK", "LIVES", "MATTER"], 10),
    "euroc": (DATA / "euroc_v1_01_micro", None, 5),
    "motion": (DATA / "videos" / "pexels_sample_video_for_motion.mp4", None, 10),
    "hover": (DATA / "videos" / "intel_car-detection.mp4", None, 10),
}


def icdar_pan(seed: int = 0, frames_per_scene: int = 40, view=(800, 450), sweep=None):
    """A camera sweeping over real scene-text photos: ICDAR 2015 test images 201–250 (held out from
    the model's training) with at least 3 legible words, 40 frames each, cut to the next.

    The motion and degradations are synthetic (the frames are real photos): a pan across the
    image so signs enter, cross and leave the view (cut by its border), horizontal motion blur
    (7–25 px) on 40 % of frames and under/over-exposure (×0.45 / ×1.8) on 20 %, so the paper's
    quality and border-penalised semantic scores have something to find. Returns (frames, words_of).
    """
    import re

    import numpy as np

    root = DATA / "icdar2015"
    rng = np.random.default_rng(seed)
    frames, words_of = [], {}
    for n in range(201, 251):
        words = []
        for line in (root / "gt" / f"gt_img_{n}.txt").read_text(encoding="utf-8-sig").splitlines():
            parts = line.split(",", 8)
            if len(parts) == 9 and parts[8].strip() != "###":
                w = "".join(re.findall(r"[A-Z0-9]+", parts[8].upper()))
                if len(w) >= 3:
                    words.append(w)
        if len(words) < 3:
            continue
        img = cv2.imread(str(root / "images" / f"img_{n}.jpg"))
        if img is None:
            continue
        for f in (sweep or _sweep)(img, frames_per_scene, view, rng):
            i = len(frames)
            frames.append((i, i / 25.0, f, None))
            words_of[i] = words
    return frames, words_of


def _sweep(img, n: int, view, rng):
    """``n`` frames of a camera panning across ``img`` (so content enters, crosses and leaves the
    view), horizontal motion blur (7–25 px) on 40 % of them and under/over-exposure (×0.45 / ×1.8)
    on 20 %."""
    import numpy as np

    vw, vh = view
    h, w = img.shape[:2]
    for k in range(n):
        u = k / (n - 1)
        x = int(round(u * (w - vw)))
        y = int(round((h - vh) / 2 * (1 + 0.8 * np.sin(2 * np.pi * u))))
        f = img[y : y + vh, x : x + vw].copy()
        if rng.random() < 0.4:
            ln = int(rng.integers(7, 26))
            f = cv2.filter2D(f, -1, np.full((1, ln), 1.0 / ln, np.float32))
        r = rng.random()
        if r < 0.1:
            f = cv2.convertScaleAbs(f, alpha=0.45)
        elif r < 0.2:
            f = cv2.convertScaleAbs(f, alpha=1.8)
        yield f


def _lit_sweep(img, n: int, view, rng):
    """``n`` frames of the same pan under changing light instead of uniform exposure bursts.

    Applied in linear light (sRGB gamma ~2.2), so that what a camera loses is lost: an exposure
    swing of 0.6–1.5 stops (auto-exposure hunting, clouds) with sensor saturation at 1.0 and shot +
    read noise (dark frames get grainy); on one burst of about a quarter of the frames, veiling
    glare (a light source in or near the view: a uniform veil plus a bright lobe) that lifts the
    mean and flattens the contrast; horizontal motion blur (7–25 px) on 30 % of frames.
    """
    import numpy as np

    vw, vh = view
    h, w = img.shape[:2]
    amp, cycles, phase = rng.uniform(0.6, 1.5), rng.uniform(0.5, 1.5), rng.uniform(0, 2 * np.pi)
    g0 = int(rng.integers(0, n - n // 4))
    glare = range(g0, g0 + n // 4)
    yy, xx = np.mgrid[0:vh, 0:vw].astype(np.float32)
    for k in range(n):
        u = k / (n - 1)
        x = int(round(u * (w - vw)))
        y = int(round((h - vh) / 2 * (1 + 0.8 * np.sin(2 * np.pi * u))))
        f = img[y : y + vh, x : x + vw]
        if rng.random() < 0.3:
            ln = int(rng.integers(7, 26))
            f = cv2.filter2D(f, -1, np.full((1, ln), 1.0 / ln, np.float32))
        lin = (f.astype(np.float32) / 255.0) ** 2.2 * 2.0 ** (amp * np.sin(2 * np.pi * cycles * u + phase))
        if k in glare:
            a = rng.uniform(0.08, 0.35)
            cx, cy, s = rng.uniform(0, vw), rng.uniform(0, vh), rng.uniform(0.3, 0.8) * vw
            lobe = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
            lin = lin + (a * (0.35 + 0.65 * lobe))[..., None]
        lin = lin + rng.normal(0.0, 1.0, lin.shape).astype(np.float32) * (0.012 * np.sqrt(np.clip(lin, 0, 1)) + 0.002)
        yield (np.clip(lin, 0.0, 1.0) ** (1 / 2.2) * 255.0 + 0.5).astype(np.uint8)


def drone_pan(seed: int = 0, frames_per_scene: int = 40, view=(800, 450), sweep=_sweep):
    """The same synthetic sweep over the 18 consecutive Brighton-beach drone survey photos
    (2000×1125, nadir, overlapping along the flight line): aerial imagery with no text, for place
    recognition. ``sweep``: the degradations (``_sweep`` or ``_lit_sweep``). Returns frames."""
    import numpy as np

    rng = np.random.default_rng(seed)
    frames = []
    for path in sorted((DATA / "drone_aerial_brighton_beach" / "images_2000px").glob("*.[jJ][pP][gG]")):
        img = cv2.imread(str(path))
        if img is None:
            continue
        for f in sweep(img, frames_per_scene, view, rng):
            frames.append((len(frames), len(frames) / 25.0, f, None))
    return frames


def _print_vs_base(rows, metric: str, digits: int, mark_better: bool = False) -> None:
    """One line per budget: each mode's difference to base on ``metric`` with its interval."""
    for row in rows:
        parts = []
        for m, d in row.get("vs_base", {}).items():
            v = d[metric]
            tag = " WORSE" if v["hi"] < 0 else " BETTER" if mark_better and v["lo"] > 0 else ""
            parts.append(f"{m} {v['delta']:+.{digits}f} [{v['lo']:+.{digits}f}, {v['hi']:+.{digits}f}]{tag}")
        print(f"    {row['budget']:>4g}%  " + "  ".join(parts))


def _print_family(results: dict, mode: str = "full") -> None:
    """``mode`` vs base over every cell of the run (recording x metric x budget): how many cells
    read worse at 95 % each, how many that is by luck alone, and which survive Holm's correction.
    Cells where not one item differs (e.g. both sets recognise every query) cannot be worse and
    are left out, so they do not dilute the correction."""
    fams = {"place": [], "text": []}
    for name, ev in results.items():
        for key, metric in (("place", "top1"), ("place_verified", "top1"), ("ocr", "mean_recall")):
            for row in ev.get(key, {}).get("budgets", []):
                d = row.get("vs_base", {}).get(mode, {}).get(metric)
                if d is not None and "p_worse" in d and not (d["lo"] == d["hi"] == d["delta"] == 0.0):
                    fams["text" if key == "ocr" else "place"].append((f"{name} {key} {row['budget']:g}%", d))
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
    ap.add_argument("--only", default="text,icdar-pan,euroc,motion,hover")
    ap.add_argument("--budgets", default="100,50,20")
    ap.add_argument("--max-window", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--paper-window", action="store_true",
                    help="every window frame competes (the paper as written), not only those showing new content")
    ap.add_argument("--brightness", default=DEFAULT_BRIGHTNESS, choices=BRIGHTNESS_SCORES,
                    help="sc_BR: exposure (mean lightness only, the default) or eq3 (the paper's formula)")
    ap.add_argument("--random-control", action="store_true",
                    help="add the control 'random': a random frame of each window quality competed over "
                         "(what moving a keyframe costs, whatever frame it moves to)")
    ap.add_argument("--folds", type=int, default=0,
                    help="held-back query sets per recording (0: all without OCR, 3 with OCR)")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "replay_eval.json"))
    args = ap.parse_args()
    if args.summarise:
        merged = {}
        for f in args.summarise:
            merged.update(json.loads(Path(f).read_text())["results"])
        print(f"recordings: {', '.join(merged)}")
        _print_family(merged)
        return 0
    if not args.model:
        ap.error("--model is required (unless --summarise)")
    cv2.setNumThreads(1)
    if not DATA.is_dir():
        print(f"shared data not found at {DATA}", file=sys.stderr)
        return 2
    seg = Segmenter(args.model, intra_op_threads=args.threads)
    print(f"model {args.model}: {seg.info.precision}, {seg.info.input_size[0]}x{seg.info.input_size[1]}, "
          f"batch {'dynamic' if seg.info.batch_dim is None else seg.info.batch_dim}")
    budgets = [float(b) for b in args.budgets.split(",")]
    results = {}
    for name in args.only.split(","):
        words_of = None
        if name == "icdar-pan":
            frames, words_of = icdar_pan()
            fps, label, words, q_every = 25.0, "ICDAR 2015 test 201-250, synthetic camera sweep", None, 10
        elif name == "icdar-light":
            frames, words_of = icdar_pan(seed=1, sweep=_lit_sweep)
            fps, label, words, q_every = 25.0, "ICDAR 2015 test 201-250, synthetic sweep under changing light", None, 10
        elif name in ("drone-pan", "drone-light"):
            frames = drone_pan(seed=1, sweep=_lit_sweep) if name == "drone-light" else drone_pan()
            fps, label, words, q_every = 25.0, "Brighton-beach drone survey photos, synthetic camera sweep" + (
                " under changing light" if name == "drone-light" else ""), None, 10
        else:
            path, words, q_every = RECORDINGS[name]
            rec = open_recording(path)
            frames = [(i, t, img, None) for i, t, img in rec.frames()]
            fps, label = rec.fps, path.name
        config = SelectorConfig(mode="full", fps=fps, max_window=args.max_window,
                                visual=VisualTriggerConfig(max_frames=None), new_content_only=not args.paper_window,
                                brightness=args.brightness)
        t0 = time.time()
        do_ocr = (words or words_of) is not None and tesseract_available()
        folds = args.folds or (3 if do_ocr else q_every)
        modes = ("base", "quality", "semantic", "full") + (("random",) if args.random_control else ())
        ev = evaluate_recording(frames, config, seg, modes=modes, budgets=budgets, words=words, words_of=words_of,
                                query_every=q_every, ocr=do_ocr, folds=folds, log=lambda m: None)
        results[name] = ev
        print(f"\n== {name}: {label}, {len(frames)} frames @ {fps:g} fps, {ev['base_count']} base keyframes in fold 0 "
              f"({time.time() - t0:.0f} s)")
        modes = ev["modes"]
        if "ocr" in ev:
            what = " ".join(words) if words else "each scene's ground-truth words"
            print(f"  text, mean per-keyframe recall of {what} (set recall in brackets), mean of {ev['folds']} folds")
            for row in ev["ocr"]["budgets"]:
                print(f"    {row['budget']:>4g}% n={row['count']:>5.1f}  " + "  ".join(
                    f"{m} {row['modes'][m]['mean_recall']:.3f} ({row['modes'][m]['set_recall']:.2f})" for m in modes))
            print("  text, recall difference to base, paired by window, with 95 % bootstrap interval")
            _print_vs_base(ev["ocr"]["budgets"], "mean_recall", 3, mark_better=True)
        for key, what in (("place", "place (time label: a bracketing keyframe)"),
                          ("place_verified", "place (verified: a keyframe passing the geometric check)")):
            if key not in ev:
                continue
            print(f"  {what}, top-1 / top-5 of {ev[key]['queries']} held-back queries "
                  f"({ev['folds']} fold{'s' if ev['folds'] > 1 else ''} of every {q_every}th frame)")
            for row in ev[key]["budgets"]:
                print(f"    {row['budget']:>4g}% n={row['count']:>5.1f}  " + "  ".join(
                    f"{m} {row['modes'][m]['top1']:.2f}/{row['modes'][m]['top5']:.2f}" for m in modes))
            print("  top-1 difference to base with 95 % paired-bootstrap interval (worse only when all of it < 0)")
            _print_vs_base(ev[key]["budgets"], "top1", 2, mark_better=True)
        for b in budgets:
            sets = ev["sets"][f"{b:g}"]
            same = {m: len(set(sets[m]) & set(sets["base"])) for m in modes if m != "base"}
            print(f"    {b:>4g}% (fold 0): keyframes equal to base: " + ", ".join(f"{m} {v}/{len(sets['base'])}"
                                                                      for m, v in same.items()))
    print("\n== the whole run, one family of comparisons per metric kind")
    _print_family(results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"model": args.model, "results": results}, indent=1))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
