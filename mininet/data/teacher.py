"""Teacher targets for distillation: PP-OCRv4's detector run once per training image, cached on disk.

The teacher's raw map is DB's shrunk text kernel, while our labels are whole word quads, so the
target is the teacher's *unclipped boxes* (the word regions it reports), each filled with its DB
score: a soft word mask on the same footing as the labels (research notes: "targets must match").
It runs at its own default size (shorter side 736), where it is far more accurate than at the
student's 512x256, and is stored at the image's size so the paper's augmentation moves it with
the image and the labels.

A target is a uint8 map: round(score x 250) inside a box, 0 elsewhere, and :data:`NO_TEACHER`
(255) where a sample has no teacher (synthetic text). Files are keyed by a hash of the image
pixels under a folder keyed by the teacher's settings, so a changed image or setting never
reuses a stale target.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from edge.durable import write_atomic

__all__ = ["NO_TEACHER", "TEACHER_SCALE", "TeacherTargets", "image_key", "teacher_from_config"]

NO_TEACHER = 255
TEACHER_SCALE = 250  # = edge.evaluation.ppocr.SOFT_SCALE


def image_key(image: np.ndarray) -> str:
    h = hashlib.sha1()
    h.update(str(image.shape).encode())
    h.update(np.ascontiguousarray(image).data)
    return h.hexdigest()


class TeacherTargets:
    """Soft word masks from PP-OCRv4 det for a set of images, computed on first use and cached.

    ``cache_dir``/<settings hash>/<image hash>.png; ``settings`` are the detector's keyword
    arguments (``limit_side_len``, ``box_thresh``, ``unclip_ratio``, ...)."""

    def __init__(self, cache_dir: str | Path, settings: dict | None = None, threads: int = 2):
        self.settings = dict(settings or {})
        blob = json.dumps({"teacher": "ppocr-det", **self.settings}, sort_keys=True).encode()
        self.dir = Path(cache_dir) / hashlib.sha1(blob).hexdigest()[:12]
        self.threads = int(threads)
        self._detector = None

    def _path(self, key: str) -> Path:
        return self.dir / f"{key}.png"

    def _compute(self, image: np.ndarray) -> np.ndarray:
        if self._detector is None:
            from edge.evaluation.ppocr import PPOCRDetector
            self._detector = PPOCRDetector(None, threads=self.threads, **self.settings)
        return self._detector.text_mask(image, soft=True)

    def target(self, image: np.ndarray) -> np.ndarray:
        """The cached target of ``image`` (computed and stored if missing)."""
        path = self._path(image_key(image))
        if path.is_file():
            t = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if t is not None and t.shape == image.shape[:2]:
                return t
        t = self._compute(image)
        self.dir.mkdir(parents=True, exist_ok=True)
        ok, png = cv2.imencode(".png", t)
        if not ok:
            raise ValueError(f"cannot encode the teacher target of {path.name}")
        write_atomic(path, png.tobytes())
        return t

    def targets(self, images: Iterable[np.ndarray], total: int | None = None,
                progress: Callable[[int, int, float], None] | None = None) -> list[np.ndarray]:
        out = []
        t0 = time.perf_counter()
        for k, image in enumerate(images):
            out.append(self.target(image))
            if progress:
                progress(k + 1, total or 0, time.perf_counter() - t0)
        return out

    def describe(self) -> dict:
        return {"teacher": "ppocr-det (PP-OCRv4 mobile det, rapidocr-onnxruntime 1.4.4)", "cache": str(self.dir),
                **self.settings}


def _progress_printer(name: str) -> Callable[[int, int, float], None]:
    def show(i: int, n: int, seconds: float) -> None:
        if i == n or i % 50 == 0:
            print(f"edge-train: teacher targets for {name}: {i}/{n} ({seconds:.0f} s)", file=sys.stderr, flush=True)
    return show


def teacher_from_config(tcfg: dict) -> TeacherTargets | None:
    """The [teacher] section: ``cache`` (folder), ``limit_side_len``, ``box_thresh``,
    ``unclip_ratio``, ``threads``; None when the section is off (``cache`` empty)."""
    if not tcfg or not tcfg.get("cache"):
        return None
    settings = {k: tcfg[k] for k in ("limit_side_len", "box_thresh", "unclip_ratio", "thresh") if k in tcfg}
    return TeacherTargets(tcfg["cache"], settings, int(tcfg.get("threads", 2)))
