"""Second stage of text detection: keep the text regions of a MiniNet map that a small classifier,
looking at the camera image at its own resolution, accepts as text.

Why: most of MiniNet's wrong text pixels are whole regions with nothing under them (on the 100
validation images, 72 % of the false-positive pixels lie in connected regions that touch no
word), and MiniNet's own confidence does not tell them apart. MiniNet sees the image at 512×256;
the verifier looks at each region again in the full-resolution frame, with the region's logits
and shape, which is where text and text-like clutter (fences, foliage, window grids) differ.

The verifier is an ONNX graph (``mininet.verifier`` trains and exports it) with two inputs,
``crops`` (K × 2 × 32 × 96: the grey image around the region, normalised per crop, and the
region's logits) and ``features`` (K × 11, see ``FEATURES``), and one output, the probability
that each region is text. Its metadata says the threshold, crop size and margin, so the runtime
and the trainer cannot disagree about them. torch-free: the drone can run it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.onnx_session import first_line, make_session

__all__ = ["FEATURES", "CropSpec", "Regions", "find_regions", "region_inputs", "TextVerifier",
           "TextVerifierError", "META_VERIFIER"]

# metadata_props key holding the verifier's JSON settings (crop size, margin, threshold, ...)
META_VERIFIER = "mininet_edge.text_verifier"

FEATURES = ("log_area", "mean_logit", "max_logit", "std_logit", "log_width", "log_height", "log_aspect",
            "fill", "crop_contrast", "crop_edge_density", "log_crop_height")

# Logits outside the region (and the empty border) read as this in the logit channel; the
# channel is divided by the same value, so the region's confident pixels land near +1.
LOGIT_FLOOR = 4.0


class TextVerifierError(RuntimeError):
    """A verifier file that cannot be used: missing, corrupt, or without its settings."""


@dataclass(frozen=True)
class CropSpec:
    width: int = 96
    height: int = 32
    margin: float = 0.3  # of the region's height, each side, in model-map pixels (plus one pixel)


@dataclass(frozen=True)
class Regions:
    """Connected text regions of one logit map (label 0 is the background)."""
    labels: np.ndarray  # int32 H × W at the model's resolution
    stats: np.ndarray   # (count + 1) × 5: x, y, w, h, area (cv2.connectedComponentsWithStats)

    @property
    def count(self) -> int:
        return len(self.stats) - 1


def find_regions(logit_map: np.ndarray, threshold: float = 0.0) -> Regions:
    """8-connected regions where the binary logit (l_text - l_background) is above ``threshold``."""
    mask = (np.asarray(logit_map) > threshold).astype(np.uint8)
    # Grana's block-based labelling gives the default's labels and stats; with one OpenCV
    # thread it took 0.27 ms per 512x256 map against 0.88 for the default (OpenCV 5.1, Zen 5)
    _, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
    return Regions(labels, stats)


def region_inputs(image_bgr: np.ndarray, logit_map: np.ndarray, regions: Regions,
                  spec: CropSpec = CropSpec()) -> tuple[np.ndarray, np.ndarray]:
    """The verifier's two inputs for every region: crops (K, 2, H, W) and features (K, 11), float32.

    Regions are boxes in the model map scaled to the frame (the map covers the whole frame, as
    ``edge.contract.preprocess`` resizes without cropping)."""
    logit_map = np.asarray(logit_map, np.float32)
    k = regions.count
    crops = np.zeros((k, 2, spec.height, spec.width), np.float32)
    feats = np.zeros((k, len(FEATURES)), np.float32)
    if k == 0:
        return crops, feats
    fh, fw = image_bgr.shape[:2]
    mh, mw = logit_map.shape
    sx, sy = fw / mw, fh / mh
    labels = regions.labels
    for c in range(1, k + 1):
        x, y, w, h, area = (int(t) for t in regions.stats[c])
        # the region's own logits, from its bounding box (a whole-map pass per region, or
        # np.maximum.at over the map, costs more than everything else here)
        own = labels[y:y + h, x:x + w] == c
        vals = logit_map[y:y + h, x:x + w][own].astype(np.float64)
        m = spec.margin * h + 1
        X0, Y0, X1, Y1 = x - m, y - m, x + w + m, y + h + m
        x0, y0 = int(max(0, X0 * sx)), int(max(0, Y0 * sy))
        x1, y1 = int(min(fw, X1 * sx)), int(min(fh, Y1 * sy))
        patch = image_bgr[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
        if patch.ndim == 3:  # grey of the patch only: converting the whole frame costs more
            patch = cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY)
        g = cv2.resize(patch, (spec.width, spec.height), interpolation=cv2.INTER_AREA).astype(np.float32)
        crops[c - 1, 0] = (g - g.mean()) / (g.std() + 8.0)
        lx0, ly0, lx1, ly1 = int(max(0, X0)), int(max(0, Y0)), int(min(mw, X1)), int(min(mh, Y1))
        near = np.where(labels[ly0:ly1, lx0:lx1] == c, logit_map[ly0:ly1, lx0:lx1], -LOGIT_FLOOR)
        crops[c - 1, 1] = cv2.resize(near.astype(np.float32), (spec.width, spec.height),
                                     interpolation=cv2.INTER_LINEAR) / LOGIT_FLOOR
        edges = cv2.Canny(patch, 50, 150).mean() / 255.0
        feats[c - 1] = (np.log(area), vals.mean(), vals.max(), vals.std(), np.log(w), np.log(h), np.log(w / h),
                        area / (w * h), patch.std() / 64.0, edges, np.log(patch.shape[0] + 1))
    return crops, feats


class TextVerifier:
    """The exported verifier on ONNX Runtime. ``keep(image, logit_map)`` says which regions stay;
    ``filter`` returns the map's text mask without the rejected ones."""

    def __init__(self, path: str | Path, threads: int | None = 1):  # one thread: less CPU per map than two
        path = Path(path)
        if not path.is_file():
            raise TextVerifierError(f"text verifier not found: {path}")
        try:
            self.session = make_session(path, threads)
        except Exception as e:  # ORT's own exception types for corrupt graphs
            raise TextVerifierError(f"cannot load text verifier {path}: {first_line(e)}") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        try:
            settings = json.loads(meta[META_VERIFIER])
            self.spec = CropSpec(int(settings["crop_width"]), int(settings["crop_height"]),
                                 float(settings["margin"]))
            self.threshold = float(settings["threshold"])
            self.map_threshold = float(settings.get("map_threshold", 0.0))
            if list(settings["features"]) != list(FEATURES):
                raise ValueError("its feature list differs from this runtime's")
        except (KeyError, ValueError, TypeError) as e:
            reason = f"no {META_VERIFIER} metadata" if isinstance(e, KeyError) else str(e)
            raise TextVerifierError(f"text verifier {path}: {reason}") from None
        self.settings = settings
        self.path = path
        names = [i.name for i in self.session.get_inputs()]
        if names != ["crops", "features"]:
            raise TextVerifierError(f"text verifier {path}: inputs {names}, expected ['crops', 'features']")

    def scores(self, image_bgr: np.ndarray, logit_map: np.ndarray, regions: Regions | None = None) -> np.ndarray:
        """Probability of text per region (K,), in the order of ``regions`` (found here if None)."""
        regions = regions if regions is not None else find_regions(logit_map, self.map_threshold)
        if regions.count == 0:
            return np.zeros(0, np.float32)
        crops, feats = region_inputs(image_bgr, logit_map, regions, self.spec)
        return np.asarray(self.session.run(None, {"crops": crops, "features": feats})[0], np.float32).reshape(-1)

    def keep(self, image_bgr: np.ndarray, logit_map: np.ndarray) -> tuple[Regions, np.ndarray]:
        """The map's regions and, per region, whether the verifier keeps it (bool, (K,))."""
        regions = find_regions(logit_map, self.map_threshold)
        return regions, self.scores(image_bgr, logit_map, regions) >= self.threshold

    def filter(self, image_bgr: np.ndarray, logit_map: np.ndarray) -> np.ndarray:
        """Boolean text mask at the map's resolution: the map's regions that the verifier keeps."""
        regions, kept = self.keep(image_bgr, logit_map)
        return np.concatenate([[False], kept])[regions.labels]
