"""Text usefulness of keyframes: the words Tesseract (Debian ``tesseract-ocr``) reads on them.

Tesseract is a reader, not a detector: on whole frames it finds far fewer words than on crops
(13.6 % vs 35.7 % on ICDAR 2015, measured in the shared data notes), so it rewards exactly what
keyframe selection should give: sharp, well-exposed, fully visible text. Frames are fed as 2×
upscaled grey (measured on the shared text video: it reads the sign on frames where raw input
reads nothing) with ``--psm 11`` (sparse text: no page layout assumed).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import cv2
import numpy as np

__all__ = ["OcrError", "tesseract_available", "read_words", "normalise_word", "text_metrics"]

_TOKEN = re.compile(r"[A-Z0-9]+")


class OcrError(RuntimeError):
    pass


def tesseract_available() -> bool:
    return shutil.which("tesseract") is not None


def normalise_word(word: str) -> str:
    """Upper case, letters and digits only ("#Black," → "BLACK")."""
    return "".join(_TOKEN.findall(word.upper()))


def read_words(image_bgr: np.ndarray, psm: int = 11, upscale: float = 2.0, timeout_s: float = 60.0) -> list[str]:
    """Normalised words Tesseract reads on a frame (empty tokens dropped)."""
    if not tesseract_available():
        raise OcrError("tesseract not found: install the Debian package tesseract-ocr")
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    if upscale != 1.0:
        gray = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    ok, buf = cv2.imencode(".png", gray)
    if not ok:
        raise OcrError("cannot encode frame for tesseract")
    try:
        r = subprocess.run(["tesseract", "stdin", "stdout", "--psm", str(psm)], input=buf.tobytes(),
                           capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise OcrError(f"tesseract took longer than {timeout_s:.0f} s on one frame") from None
    if r.returncode != 0:
        raise OcrError(f"tesseract failed: {r.stderr.decode(errors='replace').strip().splitlines()[-1:]}")
    words = [normalise_word(w) for w in r.stdout.decode(errors="replace").split()]
    return [w for w in words if w]


def _target(wordlist) -> frozenset[str]:
    return frozenset(normalise_word(w) for w in wordlist) - {""}


def keyframe_recall(words_per_frame: list[list[str]], wordlist: list[str] | None,
                    wordlists: list[list[str]] | None = None) -> np.ndarray:
    """Per keyframe, the fraction of its word list read exactly (NaN where the list is empty):
    the terms of :func:`text_metrics`' ``mean_recall``, for paired comparisons between sets."""
    if wordlists is None:
        wordlists = [wordlist or []] * len(words_per_frame)
    out = np.full(len(words_per_frame), np.nan)
    for k, (ws, wl) in enumerate(zip(words_per_frame, wordlists)):
        target = _target(wl)
        if target:
            out[k] = len(target & set(ws)) / len(target)
    return out


def text_metrics(words_per_frame: list[list[str]], wordlist: list[str] | None,
                 wordlists: list[list[str]] | None = None) -> dict:
    """Metrics of one keyframe set.

    ``wordlist``: the words to find on every keyframe; or ``wordlists``: one list per keyframe
    (the words of the scene that keyframe shows). ``mean_recall``: per keyframe, the fraction of
    its list read exactly, averaged over the set (the paper's "average recall", Fig. 6a).
    ``hits_per_keyframe``: list words read per keyframe. ``set_recall``: fraction of all distinct
    list words read on at least one keyframe. ``words_per_keyframe``: tokens of ≥ 3 letters read
    per keyframe (no list needed; counts misreads too, so only a rough signal).
    """
    n = len(words_per_frame)
    out = {"keyframes": n, "words_per_keyframe": (sum(
        sum(1 for w in ws if len(w) >= 3 and w.isalpha()) for ws in words_per_frame) / n) if n else 0.0}
    if wordlists is None and wordlist:
        wordlists = [wordlist] * n
    if wordlists:
        targets = [_target(wl) for wl in wordlists]
        per, hits, found, universe = [], [], set(), set()
        for ws, target in zip(words_per_frame, targets):
            if not target:
                continue
            got = target & set(ws)
            per.append(len(got) / len(target))
            hits.append(len(got))
            found |= {(target, w) for w in got}
            universe |= {(target, w) for w in target}
        out.update(mean_recall=float(np.mean(per)) if per else 0.0,
                   hits_per_keyframe=float(np.mean(hits)) if hits else 0.0,
                   set_recall=len(found) / len(universe) if universe else 0.0,
                   frames_with_all=sum(1 for p in per if p == 1.0))
    return out
