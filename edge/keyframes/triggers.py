"""Base keyframe triggers: what a V-SLAM front end would pick, the baseline the paper improves on.

Two kinds, usable alone or together (any one firing makes a base keyframe):

* :class:`VisualTrigger` — ORB-SLAM2's ``Tracking::NeedNewKeyFrame`` rule, with our tracker.
  ORB keypoints are detected on the reference keyframe and followed frame to frame with pyramidal
  Lucas–Kanade plus a forward–backward check (ORB-SLAM follows map points by projection and
  descriptor matching; LK is a far cheaper way to count the same "still tracked" points without a
  map). A new keyframe when tracked < ``ref_ratio`` × the reference's count and tracked > ``min_tracked``
  (0.9 and 15, ORB-SLAM2 monocular), or when ``max_frames`` (= fps) frames have passed. When
  tracking is lost (≤ ``min_tracked``, e.g. a shot cut) the next frame with enough features becomes
  the new reference and a keyframe, as ORB-SLAM's re-initialisation would do.
* :class:`PoseTrigger` — COVINS-G's generic front end with ArduPilot's minimum interval:
  translation > ``t_min`` metres or rotation > ``r_min`` radians since the last keyframe, and at
  least ``min_interval_s`` since it.

:class:`BaseTrigger` combines them and keeps both references on the same keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edge.pose import Pose, quat_angle

__all__ = ["TRIGGERS", "VisualTriggerConfig", "PoseTriggerConfig", "VisualTrigger", "PoseTrigger", "BaseTrigger"]


@dataclass
class VisualTriggerConfig:
    max_features: int = 200  # ORB keypoints on the reference keyframe (at the tracking resolution)
    ref_ratio: float = 0.9  # ORB-SLAM2 thRefRatio, monocular
    min_tracked: int = 15  # ORB-SLAM2: a keyframe needs more than 15 tracked points
    max_frames: int | None = 25  # ORB-SLAM2 mMaxFrames = camera fps; None disables
    min_init_features: int = 50  # a frame needs this many keypoints to become a reference
    fb_max_error_px: float = 1.0  # forward–backward disagreement that counts as lost


TRIGGERS = ("visual", "pose", "both")


@dataclass
class PoseTriggerConfig:
    # The drone's values (what edge-daemon has always used outdoors; COVINS-G's docs suggest about
    # 0.3 m there). edge-replay keeps COVINS-G's EuRoC (indoor) 0.15 m / 0.15 rad as its defaults.
    t_min: float = 0.3  # metres
    r_min: float = 0.2  # radians
    min_interval_s: float = 0.0

    def validate(self) -> None:
        if not self.t_min > 0:
            raise ValueError(f"t_min must be > 0, got {self.t_min!r}")
        if not self.r_min > 0:
            raise ValueError(f"r_min must be > 0, got {self.r_min!r}")
        if not self.min_interval_s >= 0:
            raise ValueError(f"min_interval_s must be >= 0, got {self.min_interval_s!r}")


class VisualTrigger:
    """Counts reference-keyframe features still tracked; says when a new keyframe is due."""

    def __init__(self, config: VisualTriggerConfig | None = None):
        self.config = config or VisualTriggerConfig()
        self._orb = cv2.ORB_create(nfeatures=self.config.max_features, fastThreshold=12)
        self._prev: np.ndarray | None = None
        self._pts: np.ndarray | None = None  # (N, 1, 2) float32 positions of surviving points
        self.ref_count = 0
        self.tracked = 0
        self.frames_since = 0
        self.lost = True

    def _detect(self, gray: np.ndarray) -> np.ndarray:
        kps = self._orb.detect(gray, None)
        if not kps:
            return np.zeros((0, 1, 2), np.float32)
        return np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 1, 2)

    def reset_reference(self, gray: np.ndarray, pts: np.ndarray | None = None) -> None:
        self._pts = self._detect(gray) if pts is None else pts
        self.ref_count = len(self._pts)
        self.tracked = self.ref_count
        self.frames_since = 0
        self.lost = self.ref_count < self.config.min_init_features
        self._prev = gray

    def _track(self, gray: np.ndarray) -> None:
        if self._prev is None or self._pts is None or len(self._pts) == 0:
            self.tracked = 0
            self._prev = gray
            return
        lk = dict(winSize=(11, 11), maxLevel=2, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, gray, self._pts, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev, nxt, None, **lk)
        fb = np.linalg.norm((back - self._pts).reshape(-1, 2), axis=1)
        h, w = gray.shape
        p = nxt.reshape(-1, 2)
        inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < self.config.fb_max_error_px) & inside
        self._pts = nxt[ok]
        self.tracked = int(ok.sum())
        self._prev = gray

    def update(self, gray: np.ndarray) -> str | None:
        """Feed the next frame (grey, tracking resolution); the reason a keyframe is due, or None."""
        cfg = self.config
        if self._prev is None:
            self.reset_reference(gray)
            return None if self.lost else "first"
        self.frames_since += 1
        if self.lost:
            pts = self._detect(gray)
            if len(pts) >= cfg.min_init_features:
                self.reset_reference(gray, pts)
                return "reinit"
            self._prev = gray
            return None
        self._track(gray)
        if self.tracked <= cfg.min_tracked:
            # Lost (a cut, a blur burst, a blank wall). Re-initialise on this frame if it can be.
            pts = self._detect(gray)
            if len(pts) >= cfg.min_init_features:
                self.reset_reference(gray, pts)
                return "reinit"
            self.lost = True
            return None
        if self.tracked < cfg.ref_ratio * self.ref_count:
            return "tracking"
        if cfg.max_frames is not None and self.frames_since >= cfg.max_frames:
            return "max_frames"
        return None


class PoseTrigger:
    """Translation / rotation since the last keyframe, from telemetry."""

    def __init__(self, config: PoseTriggerConfig | None = None):
        self.config = config or PoseTriggerConfig()
        self._last: Pose | None = None
        self._last_t: float | None = None

    def reset_reference(self, t: float, pose: Pose | None) -> None:
        self._last_t = t
        if pose is not None:
            self._last = pose

    def update(self, t: float, pose: Pose | None) -> str | None:
        cfg = self.config
        if pose is None:
            return None
        if self._last is None:
            return "first_pose"
        if self._last_t is not None and t - self._last_t < cfg.min_interval_s:
            return None
        if pose.ned is not None and self._last.ned is not None:
            if float(np.linalg.norm(pose.ned - self._last.ned)) > cfg.t_min:
                return "translation"
        if pose.q is not None and self._last.q is not None:
            if quat_angle(pose.q, self._last.q) > cfg.r_min:
                return "rotation"
        return None


class BaseTrigger:
    """Visual and/or pose triggers; any one firing makes a base keyframe and resets both.

    ``use`` is "visual", "pose" or "both". With "pose", the visual tracker still runs when
    ``visual_fallback`` is set and fires only on frames without a pose (telemetry lost), so a
    drone that loses its link keeps making keyframes.
    """

    def __init__(
        self,
        use: str = "visual",
        visual: VisualTriggerConfig | None = None,
        pose: PoseTriggerConfig | None = None,
        visual_fallback: bool = True,
    ):
        if use not in TRIGGERS:
            raise ValueError(f"base trigger must be visual, pose or both, not {use!r}")
        self.use = use
        self.visual = VisualTrigger(visual) if (use != "pose" or visual_fallback) else None
        self.pose = PoseTrigger(pose) if use != "visual" else None

    def update(self, gray: np.ndarray, t: float, pose: Pose | None) -> str | None:
        reason = None
        v = self.visual.update(gray) if self.visual is not None else None
        if self.use in ("visual", "both"):
            reason = v
        elif pose is None and v is not None:
            reason = "fallback_" + v
        if self.pose is not None:
            p = self.pose.update(t, pose)
            if reason is None:
                reason = p
        if reason is not None:
            # "first"/"reinit" already made this frame the visual reference.
            if self.visual is not None and v not in ("first", "reinit"):
                self.visual.reset_reference(gray)
            if self.pose is not None:
                self.pose.reset_reference(t, pose)
        return reason

    @property
    def tracked(self) -> int | None:
        return None if self.visual is None else self.visual.tracked
