"""Text usefulness of keyframes: the words a reader reads on them, against the words present.

Two readers (``make_reader``), each with ``words(images) -> list[list[str]]``:

* ``ppocr`` (the default where the ``[eval]`` extra is installed): PP-OCRv4 detection +
  direction classifier + recognition on the whole frame (:class:`edge.evaluation.ppocr.PPOCRReader`),
  a scene-text reader, which is what the paper's Fig. 6a used.
* ``tesseract`` (Debian ``tesseract-ocr``): a reader for crops, not scenes. On whole frames it
  finds far fewer words than on crops (13.6 % vs 35.7 % on ICDAR 2015, measured in the shared data
  notes): on incidental street text it read a mean recall of 0.005 for every mode at every budget.
  Frames are fed as 2× upscaled grey (measured on the shared text video: it reads the sign on
  frames where raw input reads nothing) with ``--psm 11`` (sparse text: no page layout assumed).

A word counts as read when the reader's word equals it exactly after :func:`normalise_word`
(upper case, letters and digits only): case-insensitive, punctuation ignored.
:class:`WordCache` keeps what a reader read on a frame, keyed by the frame's pixels and the
reader's settings, on disk across runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

__all__ = ["OcrError", "READERS", "tesseract_available", "ppocr_available", "default_reader", "make_reader",
           "TesseractReader", "WordCache", "read_words", "normalise_word", "text_metrics", "keyframe_recall",
           "keyframe_hits"]

READERS = ("ppocr", "tesseract")

_TOKEN = re.compile(r"[A-Z0-9]+")


class OcrError(RuntimeError):
    pass


def tesseract_available() -> bool:
    return shutil.which("tesseract") is not None


def ppocr_available() -> bool:
    try:
        from edge.evaluation.ppocr import peer_model_path

        peer_model_path("rec")
        return True
    except Exception:
        return False


def default_reader() -> str | None:
    """``ppocr`` where the [eval] extra is installed, else ``tesseract`` where it is, else None."""
    if ppocr_available():
        return "ppocr"
    return "tesseract" if tesseract_available() else None


class TesseractReader:
    """:func:`read_words` on each frame, ``jobs`` Tesseract processes at a time."""

    name = "tesseract"

    def __init__(self, jobs: int = 2, psm: int = 11, upscale: float = 2.0):
        if not tesseract_available():
            raise OcrError("tesseract not found: install the Debian package tesseract-ocr")
        self.jobs, self.psm, self.upscale = max(1, int(jobs)), psm, upscale
        self.settings = {"psm": psm, "upscale": upscale}

    def words(self, images: list[np.ndarray]) -> list[list[str]]:
        with ThreadPoolExecutor(max_workers=self.jobs) as pool:
            return list(pool.map(lambda im: read_words(im, self.psm, self.upscale), images))


def make_reader(name: str | None = None, threads: int = 2):
    """The reader called ``name`` (``READERS``; None: :func:`default_reader`); OcrError (one line)
    when it is not installed."""
    name = name or default_reader()
    if name is None:
        raise OcrError("no text reader installed: pip install 'mininet-edge[eval]' (PP-OCRv4) or the Debian "
                       "package tesseract-ocr")
    if name == "tesseract":
        return TesseractReader(jobs=threads)
    if name == "ppocr":
        from edge.evaluation.ppocr import PeerUnavailable, PPOCRReader

        try:
            return PPOCRReader(threads=threads)
        except PeerUnavailable as e:
            raise OcrError(str(e)) from None
    raise OcrError(f"unknown reader {name!r}; use one of {', '.join(READERS)}")


class WordCache:
    """What a reader read on each frame, on disk: one JSON line per frame, appended as read (a
    crash loses nothing already read). The key is SHA-1 of the frame's pixels and shape with the
    reader's name and settings, so a changed reader or frame never hits an old entry. A line
    that does not parse (a torn last write) is skipped."""

    def __init__(self, path: str | os.PathLike, reader):
        self.path = Path(path)
        self.reader = reader
        self._salt = json.dumps([reader.name, reader.settings], sort_keys=True, default=str).encode()
        self._words: dict[str, list[str]] = {}
        if self.path.is_file():
            for line in self.path.read_text(errors="replace").splitlines():
                try:
                    rec = json.loads(line)
                    self._words[rec["key"]] = list(rec["words"])
                except (ValueError, KeyError, TypeError):
                    continue
        self.hits = 0

    def key(self, image: np.ndarray) -> str:
        h = hashlib.sha1(self._salt)
        h.update(str(image.shape).encode())
        h.update(np.ascontiguousarray(image).tobytes())
        return h.hexdigest()

    def words(self, images: list[np.ndarray]) -> list[list[str]]:
        keys = [self.key(im) for im in images]
        todo = [k for k, key in enumerate(keys) if key not in self._words]
        self.hits += len(images) - len(todo)
        if todo:
            got = self.reader.words([images[k] for k in todo])
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                for k, ws in zip(todo, got):
                    self._words[keys[k]] = ws
                    f.write(json.dumps({"key": keys[k], "words": ws}) + "\n")
        return [list(self._words[key]) for key in keys]

    @property
    def name(self) -> str:
        return self.reader.name

    @property
    def settings(self) -> dict:
        return self.reader.settings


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


def keyframe_hits(words_per_frame: list[list[str]], wordlist: list[str] | None,
                  wordlists: list[list[str]] | None = None) -> np.ndarray:
    """Per keyframe, how many of its words were read (0 where it shows none): the terms of
    ``hits_per_keyframe``. A keyframe moved to a frame without text scores 0 here, where its
    recall is undefined and :func:`keyframe_recall` leaves it out."""
    if wordlists is None:
        wordlists = [wordlist or []] * len(words_per_frame)
    return np.array([len(_target(wl) & set(ws)) for ws, wl in zip(words_per_frame, wordlists)], np.float64)


def text_metrics(words_per_frame: list[list[str]], wordlist: list[str] | None,
                 wordlists: list[list[str]] | None = None) -> dict:
    """Metrics of one keyframe set.

    ``wordlist``: the words to find on every keyframe; or ``wordlists``: one list per keyframe
    (the words of the scene that keyframe shows). ``mean_recall``: per keyframe, the fraction of
    its list read exactly, averaged over the keyframes whose list is not empty (the paper's
    "average recall", Fig. 6a). ``hits_per_keyframe``: list words read per keyframe, over all of
    them. ``set_recall``: fraction of the distinct words in any keyframe's list that were read
    on at least one keyframe. ``words_per_keyframe``: tokens of ≥ 3 letters read
    per keyframe (no list needed; counts misreads too, so only a rough signal).
    """
    n = len(words_per_frame)
    out = {"keyframes": n, "words_per_keyframe": (sum(
        sum(1 for w in ws if len(w) >= 3 and w.isalpha()) for ws in words_per_frame) / n) if n else 0.0}
    if wordlists is None and wordlist:
        wordlists = [wordlist] * n
    if wordlists:
        targets = [_target(wl) for wl in wordlists]
        per, found, universe = [], set(), set()
        hits = [len(t & set(ws)) for ws, t in zip(words_per_frame, targets)]
        for ws, target in zip(words_per_frame, targets):
            if not target:
                continue
            got = target & set(ws)
            per.append(len(got) / len(target))
            found |= got
            universe |= target
        out.update(mean_recall=float(np.mean(per)) if per else 0.0,
                   hits_per_keyframe=float(np.mean(hits)) if hits else 0.0,
                   set_recall=len(found) / len(universe) if universe else 0.0,
                   frames_with_all=sum(1 for p in per if p == 1.0),
                   frames_with_words=len(per))
    return out
