"""Training of the text verifier that ``edge.text_verifier`` runs (the second stage
after MiniNet; see that module for why).

Examples: every connected text region that a MiniNet model finds on labelled ICDAR images, with
its crop and features (``edge.text_verifier.region_inputs``). A region is text when at least
``positive_fraction`` of its pixels (at image size) lie on word quads; regions that are mostly
``###`` (don't care) are left out. The loss weighs each region by the square root of its pixel
count, because the metric counts pixels, not regions, but a few large regions should not decide
everything. Only training images may be used; the caller passes the folders and ids.
``export.verifier`` writes the ONNX file; ``edge-train-verifier`` does both.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from edge.text_verifier import FEATURES, CropSpec, find_regions, region_inputs
from mininet.data.icdar2015 import IGNORE_INDEX, IcdarFolder

__all__ = ["TextVerifierNet", "VerifierExamples", "random_view", "collect_examples", "VerifierRecipe", "train_verifier"]


class TextVerifierNet(nn.Module):
    """Four 3×3 conv blocks over the 2-channel crop, global average pool, then an MLP over the
    pooled features and the region's 11 normalised scalar features: 16.7 k parameters at width 8."""

    def __init__(self, feature_mean: np.ndarray | None = None, feature_std: np.ndarray | None = None,
                 in_channels: int = 2, width: int = 8):
        super().__init__()

        def block(a: int, b: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(a, b, 3, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True))

        w = width
        self.body = nn.Sequential(block(in_channels, w), nn.MaxPool2d(2), block(w, 2 * w), nn.MaxPool2d(2),
                                  block(2 * w, 4 * w), nn.MaxPool2d(2), block(4 * w, 4 * w))
        nf = len(FEATURES)
        self.register_buffer("feature_mean", torch.as_tensor(
            np.zeros(nf) if feature_mean is None else feature_mean, dtype=torch.float32))
        self.register_buffer("feature_std", torch.as_tensor(
            np.ones(nf) if feature_std is None else feature_std, dtype=torch.float32))
        self.head = nn.Sequential(nn.Linear(4 * w + nf, 32), nn.ReLU(inplace=True), nn.Dropout(0.3), nn.Linear(32, 1))

    def logits(self, crops: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        z = self.body(crops).mean((2, 3))
        f = (features - self.feature_mean) / self.feature_std
        return self.head(torch.cat([z, f], 1))[:, 0]

    def forward(self, crops: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(crops, features))


@dataclass
class VerifierExamples:
    crops: np.ndarray     # K × 2 × H × W float16
    features: np.ndarray  # K × 11 float32
    text_fraction: np.ndarray  # K: share of the region's pixels on word quads
    ignore_fraction: np.ndarray  # K: share on ### regions
    pixels: np.ndarray    # K: the region's pixel count at image size

    @staticmethod
    def concat(parts: list["VerifierExamples"]) -> "VerifierExamples":
        return VerifierExamples(*(np.concatenate([getattr(p, k) for p in parts])
                                  for k in ("crops", "features", "text_fraction", "ignore_fraction", "pixels")))


def _region_labels(target: np.ndarray, labels: np.ndarray, count: int) -> tuple[np.ndarray, ...]:
    h, w = target.shape
    up = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).ravel()
    n = count + 1
    pixels = np.bincount(up, minlength=n).astype(np.float64)
    text = np.bincount(up, weights=(target.ravel() == 1), minlength=n)
    ign = np.bincount(up, weights=(target.ravel() == IGNORE_INDEX), minlength=n)
    safe = np.maximum(pixels, 1)
    return (text / safe)[1:], (ign / safe)[1:], pixels[1:]


def random_view(image: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The labelled image as a camera might have seen it instead: a crop zoomed back to the same
    size (1–1.8×, so words meet the model at other scales), exposure changed, sometimes blurred or
    JPEG-compressed. The word map is cropped with it (nearest), so the labels stay exact.

    Why: the model's regions on a view differ from those on the image itself (other splits,
    other false alarms), which gives the verifier new examples from the same labelled images."""
    h, w = image.shape[:2]
    zoom = rng.uniform(1.0, 1.8)
    cw, ch = max(8, int(round(w / zoom))), max(8, int(round(h / zoom)))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    view = cv2.resize(image[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(target[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_NEAREST)
    gain, offset = rng.uniform(0.6, 1.4), rng.uniform(-30.0, 30.0)
    view = np.clip(view.astype(np.float32) * gain + offset, 0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        view = cv2.GaussianBlur(view, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < 0.3:
        ok, buf = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
        view = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else view
    return view, labels


def collect_examples(logit_map: Callable[[np.ndarray], np.ndarray], folders: Iterable[tuple[str, set[int] | None]],
                     spec: CropSpec = CropSpec(), map_threshold: float = 0.0,
                     progress: Callable[[int, int], None] | None = None, views: int = 0,
                     seed: int = 0) -> VerifierExamples:
    """Regions of ``logit_map(image)`` (the model's binary logit at its input size) on the labelled
    ICDAR folders ``[(folder, ids), ...]``; with ``views`` > 0, also on that many ``random_view``
    results per image (drawn from ``seed``: the same seed gives the same views)."""
    datasets = [IcdarFolder(folder, ids) for folder, ids in folders]
    total, done = sum(len(d) for d in datasets), 0
    rng = np.random.default_rng(seed)
    parts = []
    for data in datasets:
        for k in range(len(data)):
            original, original_target = data[k]
            for v in range(1 + views):
                image, target = (original, original_target) if v == 0 else random_view(original, original_target, rng)
                lm = logit_map(image)
                regions = find_regions(lm, map_threshold)
                if regions.count:
                    crops, feats = region_inputs(image, lm, regions, spec)
                    text, ign, pixels = _region_labels(target, regions.labels, regions.count)
                    parts.append(VerifierExamples(crops.astype(np.float16), feats, text, ign, pixels))
            done += 1
            if progress:
                progress(done, total)
    if not parts:
        raise ValueError("no text regions found on the training images: is the model trained?")
    return VerifierExamples.concat(parts)


@dataclass
class VerifierRecipe:
    epochs: int = 20
    batch: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-3
    positive_fraction: float = 0.3  # a region is text when this share of its pixels is on words
    threshold: float = 0.5          # keep a region when its probability is at least this
    seed: int = 0
    width: int = 8  # 16 scored 0.47 points higher on validation for 10 % more verifier time


def train_verifier(examples: VerifierExamples, recipe: VerifierRecipe = VerifierRecipe(),
                   progress: Callable[[int, int], None] | None = None) -> tuple[TextVerifierNet, dict]:
    """Fit the verifier on ``examples``; returns the model (eval mode) and a summary."""
    torch.manual_seed(recipe.seed)
    keep = examples.ignore_fraction < 0.5
    crops = torch.from_numpy(examples.crops[keep].astype(np.float32))
    feats_np = examples.features[keep]
    feats = torch.from_numpy(feats_np)
    y = torch.from_numpy((examples.text_fraction[keep] >= recipe.positive_fraction).astype(np.float32))
    w = np.sqrt(examples.pixels[keep])
    weight = torch.from_numpy((w / w.mean()).astype(np.float32))
    net = TextVerifierNet(feats_np.mean(0), feats_np.std(0) + 1e-6, crops.shape[1], recipe.width)
    opt = torch.optim.AdamW(net.parameters(), recipe.lr, weight_decay=recipe.weight_decay)
    per_epoch = (len(y) + recipe.batch - 1) // recipe.batch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, recipe.lr, total_steps=recipe.epochs * per_epoch)
    t0 = time.perf_counter()
    for epoch in range(recipe.epochs):
        net.train()
        order = torch.randperm(len(y))
        for i in range(0, len(y), recipe.batch):
            b = order[i:i + recipe.batch]
            x = crops[b].clone()
            flip = torch.rand(len(b)) < 0.5  # text mirrored is still text-like; the labels do not change
            x[flip] = x[flip].flip(-1)
            x[:, 0] = x[:, 0] * (0.8 + 0.4 * torch.rand(len(b), 1, 1)) + 0.1 * torch.randn_like(x[:, 0])
            loss = (F.binary_cross_entropy_with_logits(net.logits(x, feats[b]), y[b], reduction="none")
                    * weight[b]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if progress:
            progress(epoch + 1, recipe.epochs)
    net.eval()
    summary = {"regions": int(len(y)), "text_regions": int(y.sum()), "left_out_dont_care": int((~keep).sum()),
               "train_seconds": round(time.perf_counter() - t0, 1),
               "parameters": int(sum(p.numel() for p in net.parameters())), "recipe": asdict(recipe)}
    return net, summary
