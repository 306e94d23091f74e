"""Text regions at frame size: MiniNet's low-resolution text map turned into a mask of the camera frame.

Why: the model sees the frame at its input size (512×256 for the shipped text model, 2.5–2.8×
smaller than a 1280×720 frame). Scaling its label map up by nearest neighbour turns every region
edge into a staircase of whole map pixels; a word two or three map pixels high gains or loses a
large share of its area to the steps. A text detector's regions are shapes in frame coordinates
(PP-OCRv4's DB boxes are rotated rectangles; ICDAR's words are quads), so the map's regions can
be drawn the same way at the frame's own resolution.

``SHAPES``:
  ``nearest``   the map's mask, nearest-neighbour to the frame (what scaling a label map does);
  ``bilinear``  the binary logit map bilinearly resized to the frame, then thresholded;
  ``hull``      each 8-connected region replaced by the convex hull of its pixels, filled at frame size;
  ``rect``      each region replaced by its minimum-area rotated rectangle, filled at frame size.

``hull`` and ``rect`` are drawn around the region's whole map pixels, so on a tilted word they
enclose the staircase and overshoot by up to a map pixel per side; on v2.4's validation maps they
cost 1.1 and 4.1 points of text IoU with the verifier, ``bilinear`` bought 0.24
(``models/mininet-text/training/region-shape/``).

torch-free: the drone can run it.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge.text_verifier import Regions, find_regions

__all__ = ["SHAPES", "REJECTED_LOGIT", "frame_mask"]

SHAPES = ("nearest", "bilinear", "hull", "rect")

# A region the caller drops reads as this binary logit before ``bilinear`` resizes the map: far
# enough below the threshold that no interpolated pixel next to it crosses it.
REJECTED_LOGIT = -4.0

# fillPoly's fixed-point bits: sub-pixel vertices, so a scaled shape is not snapped to whole pixels
_SHIFT = 4


def _region_corners(regions: Regions, c: int) -> np.ndarray:
    """The corners of region ``c``'s pixels (as unit squares) in map coordinates, float32 (4K, 2)."""
    x, y, w, h, _ = (int(t) for t in regions.stats[c])
    ys, xs = np.nonzero(regions.labels[y:y + h, x:x + w] == c)
    px = (xs + x).astype(np.float32)
    py = (ys + y).astype(np.float32)
    return np.concatenate([np.stack([px + dx, py + dy], 1) for dx in (0, 1) for dy in (0, 1)])


def frame_mask(logit_map: np.ndarray, frame_size: tuple[int, int], shape: str = "nearest",
               keep: np.ndarray | None = None, threshold: float = 0.0,
               regions: Regions | None = None) -> np.ndarray:
    """Boolean text mask of the frame (H × W, ``frame_size`` = (W, H)) from a binary logit map.

    ``keep``: one flag per region of ``regions`` (default: the map's regions above ``threshold``,
    ``edge.text_verifier.find_regions``); regions not kept are left out, whatever the shape."""
    if shape not in SHAPES:
        raise ValueError(f"unknown region shape {shape!r}; choose one of {', '.join(SHAPES)}")
    fw, fh = int(frame_size[0]), int(frame_size[1])
    logit_map = np.asarray(logit_map, np.float32)
    mh, mw = logit_map.shape
    dropped = None  # map pixels of the regions not kept; None: every region is kept
    if keep is not None or shape in ("hull", "rect"):
        regions = regions if regions is not None else find_regions(logit_map, threshold)
        kept = np.ones(regions.count, bool) if keep is None else np.asarray(keep, bool).reshape(-1)
        if kept.shape[0] != regions.count:
            raise ValueError(f"keep has {kept.shape[0]} flags for {regions.count} regions")
        if keep is not None:
            dropped = np.concatenate([[False], ~kept])[regions.labels]
    if shape == "nearest":
        text = logit_map > threshold if dropped is None else (logit_map > threshold) & ~dropped
        return cv2.resize(text.astype(np.uint8), (fw, fh), interpolation=cv2.INTER_NEAREST).astype(bool)
    if shape == "bilinear":
        m = logit_map if dropped is None else np.where(dropped, np.minimum(logit_map, REJECTED_LOGIT), logit_map)
        return cv2.resize(m, (fw, fh), interpolation=cv2.INTER_LINEAR) > threshold
    sx, sy = fw / mw, fh / mh
    out = np.zeros((fh, fw), np.uint8)
    scale = float(1 << _SHIFT)
    for c in np.flatnonzero(kept) + 1:
        pts = _region_corners(regions, int(c)) * np.float32([sx, sy])  # continuous frame coordinates
        if shape == "hull":
            poly = cv2.convexHull(pts).reshape(-1, 2)
        else:
            poly = cv2.boxPoints(cv2.minAreaRect(pts))
        # filled as the ground-truth quads and the peer's boxes are (cv2.fillPoly, vertices at pixel
        # centres: continuous x covers pixel floor(x))
        fixed = np.round((poly - 0.5) * scale).astype(np.int32)
        cv2.fillPoly(out, [fixed], 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return out.astype(bool)
