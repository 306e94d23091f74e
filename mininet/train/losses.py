"""Training losses: the paper's weighted cross-entropy, plus an optional soft-IoU (Jaccard) term.

IoU is what the model is judged by, and cross-entropy on a rare class (text is ~2 % of pixels)
optimises it only indirectly; adding a differentiable IoU surrogate is the usual fix. The
term is off by default (``train.iou_loss_weight = 0``), which is the paper's recipe exactly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["segmentation_loss", "soft_iou_loss", "distillation_loss"]


def soft_iou_loss(logits: torch.Tensor, target: torch.Tensor, ignore_index: int, eps: float = 1.0) -> torch.Tensor:
    """1 − soft IoU, averaged over the classes that are present in the batch or predicted.

    Binary models (2 classes) score only class 1, the foreground: background IoU is ~98 % and
    would drown the signal. Intersections and unions are summed over the whole batch, like the
    dataset-level metric. Ignored pixels count for nothing."""
    prob = logits.softmax(1)
    valid = (target != ignore_index).unsqueeze(1).to(prob.dtype)
    onehot = F.one_hot(target.clamp(0, logits.shape[1] - 1), logits.shape[1]).permute(0, 3, 1, 2).to(prob.dtype)
    prob, onehot = prob * valid, onehot * valid
    if logits.shape[1] == 2:
        prob, onehot = prob[:, 1:], onehot[:, 1:]
    inter = (prob * onehot).sum((0, 2, 3))
    union = (prob + onehot - prob * onehot).sum((0, 2, 3))
    iou = (inter + eps) / (union + eps)
    return (1.0 - iou).mean()


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor,
                      ignore_index: int, iou_weight: float = 0.0) -> torch.Tensor:
    """Weighted cross-entropy with ignore (paper IV-A), plus ``iou_weight`` × soft-IoU loss."""
    if not bool((target != ignore_index).any()):
        # an all-ignore batch has no gradient; keep DDP ranks in step with a zero loss
        return logits.sum() * 0.0
    loss = F.cross_entropy(logits, target, weight=class_weights, ignore_index=ignore_index)
    if iou_weight:
        loss = loss + iou_weight * soft_iou_loss(logits, target, ignore_index)
    return loss


def distillation_loss(logits: torch.Tensor, teacher: torch.Tensor, class_weights: torch.Tensor,
                      no_teacher: int = 255, scale: float = 250.0) -> torch.Tensor:
    """Pixel-wise distillation for a binary model: class-weighted binary cross-entropy between the
    student's text probability and the teacher's soft target (uint8, ``scale`` = 1.0), averaged over
    the pixels that have a target (``no_teacher`` elsewhere). The weights are the ground-truth
    loss's, so a text-heavy teacher target weighs as a labelled text pixel does."""
    if logits.shape[1] != 2:
        raise ValueError(f"distillation needs a text/background model (2 classes), got {logits.shape[1]}")
    valid = teacher != no_teacher
    if not bool(valid.any()):
        return logits.sum() * 0.0
    z = (logits[:, 1] - logits[:, 0])[valid]          # text logit of a 2-way softmax
    target = teacher[valid].to(z.dtype) / scale
    weight = class_weights[1] * target + class_weights[0] * (1.0 - target)
    return F.binary_cross_entropy_with_logits(z, target, weight=weight)
