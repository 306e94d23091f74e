"""The INT8 accuracy gate: the upper end of the FP32 -> INT8 drop's paired bootstrap interval."""

from __future__ import annotations

import numpy as np

from edge.evaluation.bootstrap import paired_iou_difference, summed_iou
from quantize.gated import iou_drop, passes_gate


def _evals(fp32_counts, int8_counts):
    return ({"per_image_counts": np.asarray(fp32_counts).tolist()},
            {"per_image_counts": np.asarray(int8_counts).tolist()})


def test_a_small_drop_measured_on_a_few_noisy_images_does_not_pass():
    rng = np.random.default_rng(0)
    fp32 = np.stack([rng.integers(500, 5000, 6), rng.integers(500, 5000, 6), rng.integers(500, 5000, 6)], 1)
    int8 = fp32.copy()
    # INT8 loses text on two images and gains on others: a mean drop under 1 point, but noisy
    int8[0] = [fp32[0, 0] - 400, fp32[0, 1] + 300, fp32[0, 2] + 400]
    int8[1] = [fp32[1, 0] + 250, fp32[1, 1] - 200, fp32[1, 2] - 250]
    gap = iou_drop(*_evals(fp32, int8))
    assert abs(gap["drop"] - (summed_iou(fp32) - summed_iou(int8))) < 1e-2
    assert gap["drop"] < 1.0 < gap["drop_95"][1]           # the point estimate would pass; the gate does not
    assert not passes_gate(gap["drop_95"][1], 1.0)


def test_a_consistent_small_drop_over_many_images_passes():
    rng = np.random.default_rng(1)
    fp32 = np.stack([rng.integers(800, 1200, 120), rng.integers(800, 1200, 120), rng.integers(800, 1200, 120)], 1)
    int8 = fp32 + np.array([-3, 3, 3])                      # every image a hair worse
    gap = iou_drop(*_evals(fp32, int8))
    lo, hi = gap["drop_95"]
    assert 0 < lo <= gap["drop"] <= hi <= 1.0 and passes_gate(hi, 1.0)
    # the interval is the same bootstrap edge-eval-seg --compare prints
    d = paired_iou_difference(int8, fp32)
    assert round(d["hi"], 3) == hi
