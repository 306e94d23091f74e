"""Paired bootstrap over images for a dataset-level text IoU (intersections and unions summed).

Two models scored on the same images differ by luck of which images are in the set as well as by
skill; resampling the images (with replacement) and recomputing both summed IoUs gives the
interval of their difference. Used by ``edge-eval-seg --compare`` and by the INT8 accuracy gate.
Counts are per image (tp, fp, fn) text pixels.
"""

from __future__ import annotations

import numpy as np

__all__ = ["summed_iou", "paired_iou_difference"]


def summed_iou(counts: np.ndarray) -> float:
    """Text IoU in percent of (N, 3) per-image (tp, fp, fn) counts, summed over the images."""
    tp, fp, fn = np.asarray(counts, np.float64).reshape(-1, 3).sum(0)
    den = tp + fp + fn
    return float(100.0 * tp / den) if den > 0 else 0.0


def paired_iou_difference(counts_a: np.ndarray, counts_b: np.ndarray, boot: int = 4000,
                          seed: int = 0) -> dict[str, float]:
    """Text IoU of b minus a (points) over the same images, with a 95 % paired bootstrap interval.

    Images are resampled with replacement and both summed IoUs recomputed on each resample, so the
    interval is that of the dataset-level metric. ``p_not_better`` is the share of resamples
    where b does not beat a: below 0.025 exactly when the whole interval is above 0. On ten
    validation images a few points of IoU are within this interval; it says whether a new
    checkpoint's gain is more than the luck of which images are in the set."""
    a = np.asarray(counts_a, np.float64)
    b = np.asarray(counts_b, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"paired_iou_difference: need two (N, 3) count arrays of one shape, got {a.shape} and {b.shape}")
    delta = summed_iou(b) - summed_iou(a)
    if len(a) == 0:
        return {"delta": 0.0, "lo": 0.0, "hi": 0.0, "p_not_better": 1.0}
    idx = np.random.default_rng(seed).integers(0, len(a), (boot, len(a)))
    def iou(c):  # c: (boot, N, 3)
        s = c.sum(1)
        den = s.sum(1)
        return np.where(den > 0, 100.0 * s[:, 0] / np.maximum(den, 1), 0.0)
    d = iou(b[idx]) - iou(a[idx])
    lo, hi = np.percentile(d, [2.5, 97.5])
    return {"delta": float(delta), "lo": float(lo), "hi": float(hi), "p_not_better": float(np.mean(d <= 0))}
