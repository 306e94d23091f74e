"""Parity of an exported model against PyTorch (or of two ONNX graphs) on the same inputs."""

from __future__ import annotations

import numpy as np

from edge.model_info import labels_from_logits

__all__ = ["compare_logits", "torch_logits", "onnx_logits", "as_reference_of", "ARGMAX_AGREEMENT_MIN"]

# The gate: at least 99.9 % of pixels keep their class.
ARGMAX_AGREEMENT_MIN = 99.9


def as_reference_of(ref: np.ndarray, got: np.ndarray) -> np.ndarray:
    """``ref`` in ``got``'s form: a two-class output [N, 2, H, W] compared with a binary-margin
    one [N, 1, H, W] (export.rewrites.binary_margin_output) becomes its margin l1 - l0."""
    if ref.ndim == 4 and got.ndim == 4 and ref.shape[1] == 2 and got.shape[1] == 1:
        return ref[:, 1:2] - ref[:, 0:1]
    return ref


def torch_logits(model, inputs: list[np.ndarray]) -> list[np.ndarray]:
    import torch

    out = []
    with torch.no_grad():
        for x in inputs:
            out.append(model(torch.from_numpy(x)).numpy())
    return out


def onnx_logits(session_or_path, inputs: list[np.ndarray]) -> list[np.ndarray]:
    from edge.onnx_session import make_session

    s = session_or_path if hasattr(session_or_path, "run") else make_session(session_or_path)
    name = s.get_inputs()[0].name
    return [s.run(None, {name: x})[0] for x in inputs]


def compare_logits(ref: list[np.ndarray], got: list[np.ndarray]) -> dict:
    """max |Δlogit|, its size relative to the logits' range, % of pixels with equal argmax, and the
    mIoU of ``got``'s label map against ``ref``'s (classes present in either; any class count).
    A two-class ``ref`` against binary-margin ``got`` compares margins (``as_reference_of``)."""
    max_abs, scale, agree, total = 0.0, 0.0, 0, 0
    n_cls = max(2, ref[0].shape[1]) if ref else 0
    inter = np.zeros(n_cls, np.int64)
    union = np.zeros(n_cls, np.int64)
    for a, b in zip(ref, got):
        a = as_reference_of(a, b)
        if a.shape != b.shape:
            raise ValueError(f"output shapes differ: {a.shape} vs {b.shape}")
        max_abs = max(max_abs, float(np.abs(a - b).max()))
        scale = max(scale, float(np.abs(a).max()))
        la, lb = labels_from_logits(a), labels_from_logits(b)
        agree += int((la == lb).sum())
        total += la.size
        for c in range(n_cls):
            pa, pb = la == c, lb == c
            inter[c] += int((pa & pb).sum())
            union[c] += int((pa | pb).sum())
    present = union > 0
    miou = float((inter[present] / union[present]).mean() * 100) if present.any() else 100.0
    return {"images": len(ref), "max_abs_logit_diff": float(f"{max_abs:.3g}"),
            "max_abs_logit": round(scale, 4),
            "argmax_agreement_pct": round(100.0 * agree / max(total, 1), 4),
            "label_miou_pct": round(miou, 3)}
