"""Recordings with per-frame word ground truth: a camera sweeping over still photos.

The photos and their word quads are real (ICDAR 2015); the camera is synthetic. Each photo is a
scene of ``frames_per_scene`` frames, cut to the next. Per frame the view (a window of the photo,
resized to the output size) pans across the photo from left to right, drifts up and down, and
zooms in and out (the window is 0.7–1.4 × the output size, so text grows and shrinks), so words
enter, cross and leave the view, cut by its border; then the frame is degraded the way a flying
camera is: horizontal motion blur (7–25 px) on 40 % of frames, under/over-exposure (×0.45 / ×1.8)
on 20 % (``light=False``), or in linear light an exposure swing of 0.6–1.5 stops with sensor
clipping and shot/read noise, veiling glare on a burst of a quarter of the frames and motion blur
on 30 % (``light=True``).

Ground truth per frame: the legible words of the photo (not ``###``, at least ``min_len`` letters
or digits after :func:`edge.evaluation.ocr.normalise_word`) whose quad lies wholly inside the
view and is at least ``min_height_px`` high there. A blurred or badly exposed word is still
present: reading it is the reader's job, and choosing a frame where it can be read the selector's.

Everything is drawn from ``numpy.random.default_rng(seed)`` in a fixed order, so a recording is
the same, bit for bit, on every run (``recording_digest``; ``tests/test_sweeps.py``).
Which photos (the text model never trained on them): ICDAR 2015 test images 201–250 and the
validation images 901–1000 of ``icdar2015_train`` (training used test 1–200 and train 1–900).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

__all__ = ["SceneWord", "read_icdar_words", "camera_path", "sweep", "icdar_sweep", "photo_sweep",
           "recording_digest", "write_recording", "read_ground_truth"]

_TOKEN = re.compile(r"[A-Z0-9]+")


@dataclass(frozen=True)
class SceneWord:
    text: str  # normalised (upper case, letters and digits)
    quad: np.ndarray  # (4, 2) float32, photo pixels, clockwise from top-left


def read_icdar_words(gt_path: str | Path, min_len: int = 3) -> list[SceneWord]:
    """The legible words of one ICDAR 2015 ground-truth file (``x1,y1,...,x4,y4,transcription``;
    ``###`` is don't-care; transcriptions may hold commas, so only the first 8 are split)."""
    words = []
    for line in Path(gt_path).read_text(encoding="utf-8-sig").splitlines():
        parts = line.split(",", 8)
        if len(parts) != 9 or parts[8].strip() == "###":
            continue
        text = "".join(_TOKEN.findall(parts[8].upper()))
        if len(text) < min_len:
            continue
        try:
            quad = np.array([float(v) for v in parts[:8]], np.float32).reshape(4, 2)
        except ValueError:
            continue
        words.append(SceneWord(text, quad))
    return words


def camera_path(n: int, photo_size: tuple[int, int], view: tuple[int, int], rng: np.random.Generator,
                zoom: tuple[float, float] = (0.7, 1.4)) -> list[tuple[int, int, int, int]]:
    """``n`` windows (x, y, w, h) of the photo: a pan from its left edge to its right, a vertical
    drift (one sine period), and a zoom of one cosine period with a random phase between
    ``zoom`` × the view size (capped by the photo)."""
    pw, ph = photo_size
    vw, vh = view
    lo, hi = zoom
    hi = min(hi, pw / vw, ph / vh)
    lo = min(lo, hi)
    phase = rng.uniform(0, 2 * np.pi)
    out = []
    for k in range(n):
        u = k / max(1, n - 1)
        s = lo + (hi - lo) * 0.5 * (1 + np.cos(2 * np.pi * u + phase))
        w, h = int(round(vw * s)), int(round(vh * s))
        x = int(round(u * (pw - w)))
        y = int(round((ph - h) / 2 * (1 + 0.8 * np.sin(2 * np.pi * u))))
        out.append((x, y, w, h))
    return out


def _visible(words: list[SceneWord], window, view, min_height_px: float) -> list[str]:
    x, y, w, h = window
    vw, vh = view
    scale = np.float32([vw / w, vh / h])
    seen = []
    for word in words:
        q = (word.quad - np.float32([x, y])) * scale
        if q[:, 0].min() < 0 or q[:, 1].min() < 0 or q[:, 0].max() > vw - 1 or q[:, 1].max() > vh - 1:
            continue
        height = min(np.linalg.norm(q[3] - q[0]), np.linalg.norm(q[2] - q[1]))
        if height >= min_height_px:
            seen.append(word.text)
    return seen


def _motion_blur(f: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    ln = int(rng.integers(7, 26))
    return cv2.filter2D(f, -1, np.full((1, ln), 1.0 / ln, np.float32))


def sweep(photo: np.ndarray, words: list[SceneWord], n: int, view: tuple[int, int], rng: np.random.Generator,
          light: bool = False, min_height_px: float = 8.0) -> Iterator[tuple[np.ndarray, list[str]]]:
    """(frame, words visible in it) for ``n`` frames of one scene (see the module text)."""
    vw, vh = view
    path = camera_path(n, (photo.shape[1], photo.shape[0]), view, rng)
    if light:
        amp, cycles, phase = rng.uniform(0.6, 1.5), rng.uniform(0.5, 1.5), rng.uniform(0, 2 * np.pi)
        g0 = int(rng.integers(0, n - n // 4))
        glare = range(g0, g0 + n // 4)
        yy, xx = np.mgrid[0:vh, 0:vw].astype(np.float32)
    for k, (x, y, w, h) in enumerate(path):
        crop = photo[y : y + h, x : x + w]
        f = cv2.resize(crop, view, interpolation=cv2.INTER_AREA if w > vw else cv2.INTER_LINEAR)
        seen = _visible(words, (x, y, w, h), view, min_height_px)
        if not light:
            if rng.random() < 0.4:
                f = _motion_blur(f, rng)
            r = rng.random()
            if r < 0.1:
                f = cv2.convertScaleAbs(f, alpha=0.45)
            elif r < 0.2:
                f = cv2.convertScaleAbs(f, alpha=1.8)
            yield f, seen
            continue
        if rng.random() < 0.3:
            f = _motion_blur(f, rng)
        u = k / max(1, n - 1)
        lin = (f.astype(np.float32) / 255.0) ** 2.2 * 2.0 ** (amp * np.sin(2 * np.pi * cycles * u + phase))
        if k in glare:
            a = rng.uniform(0.08, 0.35)
            cx, cy, s = rng.uniform(0, vw), rng.uniform(0, vh), rng.uniform(0.3, 0.8) * vw
            lobe = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
            lin = lin + (a * (0.35 + 0.65 * lobe))[..., None]
        lin = lin + rng.normal(0.0, 1.0, lin.shape).astype(np.float32) * (0.012 * np.sqrt(np.clip(lin, 0, 1)) + 0.002)
        yield (np.clip(lin, 0.0, 1.0) ** (1 / 2.2) * 255.0 + 0.5).astype(np.uint8), seen


def icdar_sweep(root: str | Path, ids: Iterable[int], seed: int = 0, frames_per_scene: int = 40,
                view: tuple[int, int] = (800, 450), light: bool = False, min_words: int = 3,
                fps: float = 25.0) -> tuple[list, dict[int, list[str]]]:
    """A sweep over the ICDAR-layout folder ``root`` (``images/img_N.jpg``, ``gt/gt_img_N.txt``),
    one scene per image id with at least ``min_words`` legible words. Returns (frames, words_of):
    frames as (index, t, BGR, None), words_of[index] the words visible in that frame."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    frames, words_of = [], {}
    for n in ids:
        gt, img_path = root / "gt" / f"gt_img_{n}.txt", root / "images" / f"img_{n}.jpg"
        if not gt.is_file() or not img_path.is_file():
            continue
        words = read_icdar_words(gt)
        if len(words) < min_words:
            continue
        img = cv2.imread(str(img_path))
        if img is None:
            continue
        for f, seen in sweep(img, words, frames_per_scene, view, rng, light=light):
            i = len(frames)
            frames.append((i, i / fps, f, None))
            words_of[i] = seen
    return frames, words_of


def photo_sweep(paths: Iterable[str | Path], seed: int = 0, frames_per_scene: int = 40,
                view: tuple[int, int] = (800, 450), light: bool = False, fps: float = 25.0) -> list:
    """The same sweep over photos without word ground truth (the drone survey photos)."""
    rng = np.random.default_rng(seed)
    frames = []
    for path in paths:
        img = cv2.imread(str(path))
        if img is None:
            continue
        for f, _ in sweep(img, [], frames_per_scene, view, rng, light=light):
            frames.append((len(frames), len(frames) / fps, f, None))
    return frames


def recording_digest(frames, words_of: dict[int, list[str]] | None = None) -> str:
    """SHA-256 over every frame's pixels and every frame's ground truth, in order."""
    h = hashlib.sha256()
    for i, _, img, _ in frames:
        h.update(np.ascontiguousarray(img).tobytes())
        if words_of is not None:
            h.update(json.dumps(words_of.get(i, [])).encode())
    return h.hexdigest()


def write_recording(frames, words_of: dict[int, list[str]] | None, out: str | Path, fps: float = 25.0) -> Path:
    """The recording as an image folder ``edge-replay`` reads (``NNNNNN.png``, lossless), with
    ``words.jsonl`` (one ``{"frame": i, "words": [...]}`` per frame, for ``--ground-truth``) and
    ``recording.json`` (frame count, fps, digest)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "words.jsonl", "w") as gt:
        for i, _, img, _ in frames:
            if not cv2.imwrite(str(out / f"{i:06d}.png"), img):
                raise OSError(f"cannot write {out / f'{i:06d}.png'}")
            if words_of is not None:
                gt.write(json.dumps({"frame": i, "words": words_of.get(i, [])}) + "\n")
    (out / "recording.json").write_text(json.dumps(
        {"frames": len(frames), "fps": fps, "sha256": recording_digest(frames, words_of)}, indent=1))
    return out


def read_ground_truth(path: str | Path) -> dict[int, list[str]]:
    """``words.jsonl`` (see :func:`write_recording`): frame index → the words present in it.
    Raises ValueError naming the line on a malformed record."""
    out: dict[int, list[str]] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            out[int(rec["frame"])] = [str(w) for w in rec["words"]]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}:{n}: not a {{\"frame\": N, \"words\": [...]}} record ({e})") from None
    return out
