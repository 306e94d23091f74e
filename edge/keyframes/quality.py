"""Image-quality score of the paper (§III-A, eqs. 1–3), computed on a 112×112 copy.

sc_BL (eq. 2) is the energy of the Laplacian: sharp frames have strong second derivatives;
``sharpness="relative"`` (the default) divides it by the gradient energy, so that more detail in
view does not count as sharper (see :func:`blur_raw`).
sc_BR (eq. 3) is 1 / Σ (L − mid)², L being LAB lightness: the further pixels sit from mid-scale
(over- or under-exposed), the lower the score; ``brightness="exposure"`` scores the mean lightness
only (see :func:`brightness_raw`). Both are raw per frame; :func:`normalise_in_window`
divides each by its maximum over the candidate window and multiplies them (eq. 1).

Means are used instead of sums: with a fixed 112×112 size they differ by a constant that the
per-window normalisation cancels, and means keep the raw numbers readable.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["QUALITY_SIZE", "BRIGHTNESS_SCORES", "SHARPNESS_SCORES", "quality_raw", "normalise_in_window"]

QUALITY_SIZE = (112, 112)
_MID_L = 127.5  # OpenCV's 8-bit LAB stores L·255/100, so mid-scale is 127.5
# The spread eq. 3's contrast term is replaced by in "exposure": a quarter of mid-scale, about the
# lightness standard deviation of an ordinary frame (10–49 over the hover video's frames).
_REF_SPREAD_L = _MID_L / 4
BRIGHTNESS_SCORES = ("eq3", "exposure")
# Not eq. 3: on the recordings measured, eq. 3's contrast penalty made the selection worse than the
# V-SLAM's own keyframes for relocalisation, and exposure did not (docs/keyframes.md, "Scores").
DEFAULT_BRIGHTNESS = "exposure"
SHARPNESS_SCORES = ("laplacian", "relative")
# Not eq. 2: on the hover video eq. 2 moved keyframes onto the car crossing an empty car park and
# relocalisation got worse than with the V-SLAM's own keyframes; relative did not (docs/keyframes.md).
DEFAULT_SHARPNESS = "relative"


def blur_raw(gray112: np.ndarray, score: str = DEFAULT_SHARPNESS) -> float:
    """sc_BL of a 112×112 grey uint8 frame. ``laplacian``: mean Laplacian², eq. 2. ``relative``: the
    same divided by the mean squared (Sobel) gradient.

    Eq. 2 grows with how much detail a frame shows as well as with how sharp it is, so in a
    window where a car drives across an empty car park it picks the frame with the car in the
    middle, not the sharpest view of the place. Blur removes the high frequencies first, so the
    Laplacian's share of the gradient energy falls with blur but stays put when more of the same
    kind of detail comes into view."""
    # 8-bit input: the Laplacian and the 3×3 Sobel fit int16 exactly, and cv2.norm sums squares
    # in double, so int16 gives the float results at half the cost.
    lap = cv2.Laplacian(gray112, cv2.CV_16S)
    energy = cv2.norm(lap, cv2.NORM_L2SQR) / lap.size  # mean(lap²) without numpy's temporaries
    if score == "laplacian":
        return energy
    gx, gy = cv2.spatialGradient(gray112)  # Sobel 3×3 in x and y, one pass
    grad = (cv2.norm(gx, cv2.NORM_L2SQR) + cv2.norm(gy, cv2.NORM_L2SQR)) / lap.size
    return energy / grad if grad > 0 else 0.0


def brightness_raw(bgr112: np.ndarray, score: str = DEFAULT_BRIGHTNESS) -> float:
    """sc_BR of a 112×112 frame. ``eq3``: 1 / mean (L − mid)², the paper's formula. ``exposure``:
    1 / ((mean L − mid)² + (mid/4)²), the paper's wording ("based on the total luminance").

    mean (L − mid)² = (mean L − mid)² + var L, so eq. 3 also marks contrast down: of two frames
    exposed alike, the flatter, washed-out one wins. ``exposure`` keeps the first term and puts a
    fixed spread in place of the frame's own, so exposure alone is scored, on eq. 3's scale."""
    lum = cv2.cvtColor(bgr112, cv2.COLOR_BGR2LAB)[:, :, 0]
    if score == "exposure":
        off = cv2.mean(lum)[0] - _MID_L
        return 1.0 / (off * off + _REF_SPREAD_L * _REF_SPREAD_L)
    lum = lum.astype(np.float32) - _MID_L
    # +1 keeps a perfectly mid-grey frame finite; it is 1/16000 of the worst case, so ranks do not change.
    return 1.0 / (1.0 + float(np.mean(lum * lum)))


def quality_raw(bgr: np.ndarray, brightness: str = DEFAULT_BRIGHTNESS,
                sharpness: str = DEFAULT_SHARPNESS) -> tuple[float, float]:
    """(sc_BL, sc_BR) of a BGR (or grey) frame of any size; resized to 112×112 here when needed."""
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if (bgr.shape[1], bgr.shape[0]) != QUALITY_SIZE:
        bgr = cv2.resize(bgr, QUALITY_SIZE, interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    return blur_raw(gray, sharpness), brightness_raw(bgr, brightness)


def normalise_in_window(blur: np.ndarray, bright: np.ndarray) -> np.ndarray:
    """sc_quality = norm(sc_BL) · norm(sc_BR) over one window (eq. 1); values in [0, 1]."""
    blur = np.asarray(blur, dtype=np.float64)
    bright = np.asarray(bright, dtype=np.float64)
    bmax = blur.max() if blur.size else 0.0
    rmax = bright.max() if bright.size else 0.0
    nb = blur / bmax if bmax > 0 else np.ones_like(blur)
    nr = bright / rmax if rmax > 0 else np.ones_like(bright)
    return nb * nr
