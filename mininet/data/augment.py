"""The paper's augmentation: left-right flip, shifts and scales up to 10 %, contrast
normalisation with alpha in [0.90, 1.20], and (binary text task) random grayscale.

Images are resized to the model input first with the input contract's INTER_AREA (what the drone
does), then the small affine jitter is applied at that size; labels use nearest neighbour and the
area uncovered by a shift becomes the ignore label, so it is never scored as background.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mininet.data.icdar2015 import IGNORE_INDEX

__all__ = ["AugmentConfig", "augment", "resize_pair"]


@dataclass
class AugmentConfig:
    flip: float = 0.5                          # probability of a left-right flip
    shift: float = 0.10                        # max shift, fraction of width/height
    scale: float = 0.10                        # max scale change, fraction
    contrast: tuple[float, float] = (0.90, 1.20)
    contrast_prob: float = 0.5
    grayscale: float = 0.2                     # probability of black-and-white conversion
    enabled: bool = True

    @classmethod
    def from_dict(cls, d: dict | None) -> "AugmentConfig":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown augment option(s): {', '.join(sorted(unknown))}")
        if "contrast" in d:
            d["contrast"] = tuple(float(v) for v in d["contrast"])
        return cls(**d)


def resize_pair(image: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)
    if (mask.shape[1], mask.shape[0]) != tuple(size):
        mask = cv2.resize(mask, tuple(size), interpolation=cv2.INTER_NEAREST)
    return image, mask


def augment(image: np.ndarray, mask: np.ndarray, size: tuple[int, int], rng: np.random.Generator,
            cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """BGR uint8 image + uint8 label map -> both at ``size`` (W, H), augmented with ``rng``.

    The label map may carry a second channel (H x W x 2: labels, teacher target); every geometric
    change applies to both channels alike."""
    image, mask = resize_pair(image, mask, size)
    if not cfg.enabled:
        return image, mask
    W, H = size
    if rng.random() < cfg.flip:
        image, mask = image[:, ::-1], mask[:, ::-1]
    if cfg.scale > 0 or cfg.shift > 0:
        s = 1.0 + rng.uniform(-cfg.scale, cfg.scale)
        tx = rng.uniform(-cfg.shift, cfg.shift) * W
        ty = rng.uniform(-cfg.shift, cfg.shift) * H
        M = np.float32([[s, 0, (1 - s) * W / 2 + tx], [0, s, (1 - s) * H / 2 + ty]])
        image = cv2.warpAffine(np.ascontiguousarray(image), M, (W, H), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT_101)
        # a second mask channel (distillation targets) is uncovered as "nothing known" too
        border = (IGNORE_INDEX,) * (mask.shape[2] if mask.ndim == 3 else 1)
        mask = cv2.warpAffine(np.ascontiguousarray(mask), M, (W, H), flags=cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    if cfg.contrast_prob > 0 and rng.random() < cfg.contrast_prob:
        alpha = rng.uniform(*cfg.contrast)
        # contrast normalisation around mid-grey, as imgaug's ContrastNormalization
        image = np.clip((image.astype(np.float32) - 128.0) * alpha + 128.0, 0, 255).astype(np.uint8)
    if rng.random() < cfg.grayscale:
        g = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
        image = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image), np.ascontiguousarray(mask)
