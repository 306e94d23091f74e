"""The model input contract: one definition read by training, export and the runtime.

The official MiniNet code reads images with ``cv2.imread`` (BGR), resizes them with
``INTER_AREA`` and feeds ``x / 255 - 0.5``. Any drift between how a model was trained and how
the drone feeds it silently ruins accuracy, so every stage calls :func:`preprocess` and the
exported ONNX file carries :meth:`InputContract.to_metadata` for the runtime to check.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = ["InputContract", "INPUT_CONTRACT", "preprocess", "SIZE_MULTIPLE"]

# MiniNet downsamples six times (to 1/64); other sizes cannot round-trip through the decoder.
SIZE_MULTIPLE = 64


@dataclass(frozen=True)
class InputContract:
    channel_order: str = "BGR"
    scale: float = 1.0 / 255.0
    offset: float = -0.5
    layout: str = "NCHW"
    dtype: str = "float32"
    resize: str = "area"

    def to_metadata(self) -> dict[str, str]:
        return {f"input_{k}": str(v) for k, v in asdict(self).items()}

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> "InputContract":
        fields = {}
        for name, default in asdict(cls()).items():
            key = f"input_{name}"
            if key in meta:
                fields[name] = type(default)(meta[key])
        return cls(**fields)


INPUT_CONTRACT = InputContract()

_INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


def preprocess(
    images: np.ndarray | list[np.ndarray],
    size: tuple[int, int] | None,
    contract: InputContract = INPUT_CONTRACT,
    input_order: str = "BGR",
) -> np.ndarray:
    """Turn uint8 HxWx3 images (OpenCV's BGR by default) into a float32 NCHW batch.

    ``size`` is (width, height), OpenCV's convention; ``None`` keeps each image's size.
    """
    if isinstance(images, np.ndarray) and images.ndim == 3:
        images = [images]
    if len(images) == 0:
        raise ValueError("preprocess: no images given")
    lut = _scale_lut(contract.scale, contract.offset)
    out = None
    for i, img in enumerate(images):
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"preprocess: expected HxWx3 images, got shape {img.shape}")
        if img.dtype != np.uint8:
            raise ValueError(f"preprocess: expected uint8 images, got {img.dtype}")
        if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
            img = cv2.resize(img, tuple(size), interpolation=_INTERPOLATION[contract.resize])
        h, w = img.shape[:2]
        if out is None:
            out = np.empty((len(images), 3, h, w), np.float32)
        elif out.shape[2:] != (h, w):
            raise ValueError(f"preprocess: images of different sizes ({w}x{h} vs {out.shape[3]}x{out.shape[2]}) need a size")
        chw = img.transpose(2, 0, 1)
        if input_order != contract.channel_order:
            chw = chw[::-1]
        # HWC->CHW on the uint8 bytes, then one table lookup for the scale and offset: 4x cheaper
        # than converting, scaling and transposing float32 (and bit-identical to it)
        out[i] = cv2.LUT(np.ascontiguousarray(chw).reshape(3 * h, w), lut).reshape(3, h, w)
    return out


@functools.lru_cache(maxsize=8)
def _scale_lut(scale: float, offset: float) -> np.ndarray:
    return np.arange(256, dtype=np.float32) * np.float32(scale) + np.float32(offset)


# Keys of an exported ONNX model's ``metadata_props`` (written by ``export``, read by ``edge``).
# Values are strings; JSON where noted. The input contract adds its ``input_*`` keys
# (InputContract.to_metadata()).
META_ARCHITECTURE = "architecture"        # e.g. "mininet"
META_CLASS_NAMES = "class_names"          # JSON list, index = class id, e.g. ["background", "text"]
META_INPUT_WIDTH = "input_width"          # int, pixels
META_INPUT_HEIGHT = "input_height"        # int, pixels
META_MODEL_HASH = "model_hash"            # sha256 of the checkpoint's weights
META_CONFIG_HASH = "config_hash"          # sha256 of the training config
META_METRICS = "validation_metrics"       # JSON object, e.g. {"iou": 41.2, "precision": ..., "recall": ...}
META_PRECISION = "precision"              # "fp32" or "int8"
