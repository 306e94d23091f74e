"""Calibration inputs from real images: a folder of images or a video file.

Frames are spread evenly over the source (a video's first N frames are one shot; a folder's
first N files may be one scene) and preprocessed with the same contract as training and the
drone (``edge.contract.preprocess``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from onnxruntime.quantization import CalibrationDataReader

from edge.contract import INPUT_CONTRACT, InputContract, preprocess

__all__ = ["CalibrationError", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "load_calibration_images", "check_calibration_source",
           "ArrayReader"]

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v"}


class CalibrationError(ValueError):
    """Calibration source unusable; one-line message."""


def _even_pick(n_total: int, n: int) -> list[int]:
    if n_total <= n:
        return list(range(n_total))
    return sorted({int(round(i)) for i in np.linspace(0, n_total - 1, n)})


def _from_folder(folder: Path, count: int, exclude: set[str]) -> list[np.ndarray]:
    files = sorted(p for p in folder.rglob("*")
                   if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and p.name not in exclude)
    if not files:
        raise CalibrationError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in calibration folder {folder}")
    images = []
    for i in _even_pick(len(files), count):
        img = cv2.imread(str(files[i]), cv2.IMREAD_COLOR)
        if img is not None:  # an unreadable file is skipped, not fatal
            images.append(img)
    if not images:
        raise CalibrationError(f"none of the images in {folder} could be decoded")
    return images


def _from_video(path: Path, count: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CalibrationError(f"cannot open calibration video {path}")
    try:
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        images = []
        if total > 0:
            for i in _even_pick(total, count):
                cap.set(cv2.CAP_PROP_POS_FRAMES, i)
                ok, frame = cap.read()
                if ok and frame is not None:
                    images.append(frame)
        else:  # no frame count (some containers): take the first frames
            while len(images) < count:
                ok, frame = cap.read()
                if not ok:
                    break
                images.append(frame)
    finally:
        cap.release()
    if not images:
        raise CalibrationError(f"no frames could be decoded from {path}")
    return images


def _source_kind(source: str | Path, count: int) -> tuple[Path, str]:
    """(path, "folder" | "video" | "image"), or the one-line reason it cannot be a source."""
    if count < 1:
        raise CalibrationError(f"--calib-count must be >= 1, got {count}")
    src = Path(source)
    if not src.exists():
        raise CalibrationError(f"calibration source not found: {src}")
    if src.is_dir():
        return src, "folder"
    if src.suffix.lower() in VIDEO_SUFFIXES:
        return src, "video"
    if src.suffix.lower() in IMAGE_SUFFIXES:
        return src, "image"
    raise CalibrationError(f"calibration source {src} is neither a folder, an image nor a video "
                           f"({', '.join(sorted(VIDEO_SUFFIXES))})")


def _read_image(src: Path) -> np.ndarray:
    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if img is None:
        raise CalibrationError(f"cannot decode calibration image {src}")
    return img


def check_calibration_source(source: str | Path, count: int) -> str:
    """What :func:`load_calibration_images` would refuse, found in milliseconds (before a slow
    export): a count below 1, a missing source, a folder without a decodable image, a video that
    does not open or decode. Returns a short description of the source."""
    src, kind = _source_kind(source, count)
    if kind == "folder":
        files = sorted(p for p in src.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not files:
            raise CalibrationError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in calibration folder {src}")
        if not any(cv2.imread(str(p), cv2.IMREAD_COLOR) is not None for p in files[:20]):
            raise CalibrationError(f"cannot decode the images in calibration folder {src} (the first 20 tried)")
        return f"folder of {len(files)} images"
    if kind == "video":
        cap = cv2.VideoCapture(str(src))
        try:
            if not cap.isOpened():
                raise CalibrationError(f"cannot open calibration video {src} (corrupt, or not a video)")
            ok, frame = cap.read()
            if not ok or frame is None:
                raise CalibrationError(f"no frames could be decoded from calibration video {src}")
            return f"video of {int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)} frames"
        finally:
            cap.release()
    _read_image(src)
    return "one image"


def load_calibration_images(source: str | Path, count: int, input_size: tuple[int, int],
                            contract: InputContract = INPUT_CONTRACT,
                            exclude: set[str] | None = None) -> list[np.ndarray]:
    """``count`` preprocessed [1, 3, H, W] float32 inputs from a folder or a video.

    ``exclude``: file names never to use (the held-out validation images, when the calibration
    folder is also the validation folder)."""
    src, kind = _source_kind(source, count)
    if kind == "folder":
        images = _from_folder(src, count, exclude or set())
    elif kind == "video":
        images = _from_video(src, count)
    else:
        images = [_read_image(src)]
    return [preprocess(img, tuple(input_size), contract) for img in images]


class ArrayReader(CalibrationDataReader):
    """onnxruntime ``CalibrationDataReader`` over a list of inputs; ``rewind`` for another pass,
    ``set_range`` for quantize_static's strided calibration (a window of the inputs)."""

    def __init__(self, inputs: list[np.ndarray], input_name: str = "input"):
        self.inputs = inputs
        self.input_name = input_name
        self._i = 0
        self._end = len(inputs)

    def get_next(self):
        if self._i >= self._end:
            return None
        self._i += 1
        return {self.input_name: self.inputs[self._i - 1]}

    def rewind(self) -> None:
        self._i, self._end = 0, len(self.inputs)

    def set_range(self, start_index: int, end_index: int) -> None:
        self._i, self._end = max(0, int(start_index)), min(len(self.inputs), int(end_index))

    def __len__(self) -> int:
        return len(self.inputs)

    def __iter__(self):
        self.rewind()
        return self

    def __next__(self):
        item = self.get_next()
        if item is None:
            raise StopIteration
        return item
