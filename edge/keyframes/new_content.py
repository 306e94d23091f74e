"""The new-content rule: which window frames may replace a base keyframe (not the paper's).

A candidate is anything with ``index``, ``layout`` (:func:`layout`, or None) and ``lightness``
(mean grey level, 0-255); :class:`edge.keyframes.KeyframeSelector` keeps both per frame.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import cv2
import numpy as np

__all__ = ["LIGHT_CHANGE", "TRANSIENT_LIGHT", "layout", "admissible"]

# A change of mean grey level (0-255) between the last selected and the base keyframe that counts
# as new light on the view for the new-content test (a lamp, a door, the sun out; the shared text
# video's lightbox goes from 118 to 165 and back).
LIGHT_CHANGE = 16.0
# A frame between two steady lights more than LIGHT_CHANGE apart (the two frames before it within
# this many grey levels of each other, the two after it too), its own mean grey between them and
# more than this from each, was exposed while the light switched: the shared text video's frame
# 675, 164 -> 127 -> 118 as its lightbox goes off, reads "B L AC K" where the frames either side
# read "BLACK". A pan or a slow exposure swing moves the mean by a few levels a frame, not by
# LIGHT_CHANGE in two; a frame between two exposure faults has no steady light on either side.
TRANSIENT_LIGHT = 4.0


def layout(gray112: np.ndarray) -> np.ndarray:
    """What a frame shows, blind to how well: its 112×112 grey copy at 28×28, zero mean, unit
    variance. At 28×28 motion blur and sharpness barely register and the normalisation removes
    exposure, so two frames of one view under different quality are close, and a cut, a new
    object or a pan shows as distance."""
    small = cv2.resize(gray112, (28, 28), interpolation=cv2.INTER_AREA)
    mean, sd = (float(v[0, 0]) for v in cv2.meanStdDev(small))
    return (small.astype(np.float32) - mean) * (1.0 / sd if sd > 1e-3 else 1.0)


def admissible(cands: Sequence, base: int, seen: tuple[np.ndarray, float] | None,
               light: Mapping[int, float]) -> list:
    """The candidates that show what made the base keyframe due, not what was already kept.

        The V-SLAM asks for a keyframe because the view changed: the camera moved on, a car drove
        in, the shot cut. Two thirds of the paper's window lie before the base keyframe, so after
        an abrupt change its best-quality frame can come from before the change: a second copy of
        the last keyframe's view. A frame competes only when its layout (:func:`layout`) is at
        least as close to the base keyframe's as to the last selected keyframe's. After a gradual
        change (a moving camera) nearly every frame passes; the base frame always does.

        The layout is blind to exposure, so a light switched on (the same view, lit) passes it.
        When the light changed for good (the base keyframe differs from the last selected one by
        more than ``LIGHT_CHANGE`` grey levels, and the window's last frame is still lit like the
        base), a frame from before the base must also be at least as close to the base's mean
        grey level as to the last selected one's: the old light is the old view. A passing
        exposure fault (a dark or blown-out base frame the next frames recover from) keeps the
        earlier frames in, so the quality score can replace the faulty frame.

        A frame caught while the light switched (a steady light before it and another after it,
        more than ``LIGHT_CHANGE`` apart, its own mean grey between them and more than
        ``TRANSIENT_LIGHT`` from each) shows neither light: it does not compete either, unless it
        is the base. A frame without two held frames on each side (the window's last two, when
        the stream has not gone past them) is not judged by it.

    ``seen``: (layout, mean grey) of the last selected keyframe (before any, the stream's first
    frame); None lets every candidate in. ``light``: mean grey level of every held frame by index.
    """
    b = next((e for e in cands if e.index == base), None)
    if seen is None or b is None or b.layout is None:
        return list(cands)

    def transient(e) -> bool:
        near = [light.get(e.index + k) for k in (-2, -1, 1, 2)]
        if None in near:
            return False
        b2, b1, a1, a2 = near
        if abs(b2 - b1) > TRANSIENT_LIGHT or abs(a1 - a2) > TRANSIENT_LIGHT:
            return False  # no steady light on one side
        # Between the two, with a step on each side. A frame darker or brighter than both (a
        # flash, or new content in one frame) is for the quality score to judge.
        lo, hi = min(b1, a1), max(b1, a1)
        return hi - lo > LIGHT_CHANGE and lo + TRANSIENT_LIGHT < e.lightness < hi - TRANSIENT_LIGHT

    (ref, ref_light), last = seen, cands[-1]
    lasting = (abs(b.lightness - ref_light) > LIGHT_CHANGE
               and abs(last.lightness - b.lightness) <= abs(last.lightness - ref_light))

    def competes(e) -> bool:
        if e.index == base or e.layout is None:
            return True
        if transient(e) or float(np.abs(e.layout - b.layout).sum()) > float(np.abs(e.layout - ref).sum()):
            return False
        return not (lasting and e.index < base
                    and abs(e.lightness - b.lightness) > abs(e.lightness - ref_light))

    return [e for e in cands if competes(e)]
