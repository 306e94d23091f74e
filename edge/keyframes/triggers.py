"""Base keyframe triggers: what a V-SLAM front end would pick, the baseline the paper improves on.

Two kinds, usable alone or together (any one firing makes a base keyframe):

* :class:`VisualTrigger` — ORB-SLAM2's ``Tracking::NeedNewKeyFrame`` rule (``rule="orb-slam2"``,
  the default), with our tracker. ORB keypoints are detected on the reference keyframe and
  followed frame to frame with pyramidal Lucas–Kanade plus a forward–backward check (ORB-SLAM
  follows map points by projection and descriptor matching; LK is a far cheaper way to count the
  same "still tracked" points without a map). ORB-SLAM2 inserts a keyframe when
  ``(c1a || c1b || c1c) && c2``: c2 = tracked < ``ref_ratio`` × the reference's count and
  tracked > ``min_tracked`` (0.9 and 15, monocular); c1a = ``max_frames`` (the camera's fps)
  frames since the last keyframe; c1b = ``min_frames`` (0) frames and the local mapper idle,
  which it always is here; c1c holds for stereo/RGB-D only. So the timer never fires on its own:
  a static, well-tracked view gets no new keyframe.

  Tracking is lost below ``lost_below`` (30) points, 50 in the ``max_frames`` frames after a
  relocalisation (ORB-SLAM2's ``Track``). Relocalisation, on that frame and the next ones: ORB
  descriptors matched against the last keyframe's (ratio 0.75, Hamming ≤ 50, as ORB-SLAM's
  matcher); with at least ``relocalise_matches`` (50, ORB-SLAM2's inlier minimum) the matched
  points are tracked on, still counted against the keyframe's reference count, and no keyframe
  is inserted in the ``max_frames`` frames after it once the map holds more than ``max_frames``
  keyframes. When the view cannot be relocalised (a cut to an unmapped place), a new map is
  initialised as ORB-SLAM2's monocular initialiser does it: two consecutive frames, the first
  with more than ``min_init_features`` (100) keypoints, of which at least as many are tracked
  into the second; the second is a keyframe (``new_map``). ORB-SLAM3's Atlas starts a new map
  like this; ORB-SLAM2 would stay lost (or reset a young map) and keyframe nothing more. The
  first frame with enough keypoints starts the first map at once (``first``).

  ``rule="timer"`` is the rule this project used before: a keyframe on c2, *or* every
  ``max_frames`` frames on its own (a fixed-rate floor: a static view still gets one a second),
  lost at ≤ ``min_tracked`` points, and the next frame with enough keypoints a keyframe at once
  (``reinit``), without relocalisation.
* :class:`PoseTrigger` — COVINS-G's generic front end with ArduPilot's minimum interval:
  translation > ``t_min`` metres or rotation > ``r_min`` radians since the last keyframe, and at
  least ``min_interval_s`` since it.

:class:`BaseTrigger` combines them and keeps both references on the same keyframe.

Cost: two LK calls a frame (forward, backward) on the reference's surviving points. Most of an
LK call is fixed (its own image pyramid and derivatives, which OpenCV 5's Python binding will
not take prebuilt) plus a per-point part, so the points are followed on the tracking image's
half-size copy (``track_level=1``: its pyramid level 1, where ORB detected them at level 0),
which halves the fixed part (bench/keyframes.py, docs/keyframes.md "Cost").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edge.pose import Pose, quat_angle

__all__ = ["TRIGGERS", "VISUAL_RULES", "VisualTriggerConfig", "PoseTriggerConfig", "VisualTrigger", "PoseTrigger",
           "BaseTrigger"]

TRIGGERS = ("visual", "pose", "both")
VISUAL_RULES = ("orb-slam2", "timer")


@dataclass
class VisualTriggerConfig:
    rule: str = "orb-slam2"  # or "timer" (the max_frames rule fires alone; see the module text)
    max_features: int = 200  # ORB keypoints on the reference keyframe (at the tracking resolution)
    ref_ratio: float = 0.9  # ORB-SLAM2 thRefRatio, monocular
    min_tracked: int = 15  # c2: a keyframe needs more than 15 tracked points
    lost_below: int = 30  # ORB-SLAM2 Track(): fewer inliers than this is lost ("timer": <= min_tracked)
    max_frames: int | None = 25  # ORB-SLAM2 mMaxFrames = camera fps; None: the selector sets it from fps
    min_frames: int = 0  # ORB-SLAM2 mMinFrames (c1b)
    min_init_features: int = 100  # a new map needs more keypoints than this (ORB-SLAM2 monocular initialiser)
    relocalise_matches: int = 50  # ORB matches with the last keyframe that relocalise (ORB-SLAM2: 50 inliers)
    fb_max_error_px: float = 1.0  # forward–backward disagreement that counts as lost (tracking-image px)
    track_level: int = 1  # follow the points on this pyramid level of the tracking image (0 = itself)
    orb_levels: int = 8  # ORB's scale pyramid, as ORB-SLAM2's (detection runs on references only)

    def validate(self) -> None:
        if self.rule not in VISUAL_RULES:
            raise ValueError(f"visual_rule must be one of {', '.join(VISUAL_RULES)}, got {self.rule!r}")
        if not 0 < self.ref_ratio <= 1:
            raise ValueError(f"ref_ratio must be in (0, 1], got {self.ref_ratio!r}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames!r}")
        if self.track_level not in (0, 1, 2):
            raise ValueError(f"track_level must be 0, 1 or 2, got {self.track_level!r}")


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


_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)


class VisualTrigger:
    """Counts reference-keyframe features still tracked; says when a new keyframe is due."""

    def __init__(self, config: VisualTriggerConfig | None = None):
        self.config = config or VisualTriggerConfig()
        self.config.validate()
        self._orb = cv2.ORB_create(nfeatures=self.config.max_features, fastThreshold=12, nlevels=self.config.orb_levels)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._scale = 2.0 ** self.config.track_level
        self._prev: np.ndarray | None = None  # the previous frame at the tracking level
        self._pts: np.ndarray | None = None  # (N, 1, 2) float32 positions of surviving points (tracking level)
        self._ref_des: np.ndarray | None = None  # the reference keyframe's ORB descriptors
        self._init: tuple[np.ndarray, np.ndarray] | None = None  # a new map's first frame (level, points)
        self.ref_count = 0
        self.tracked = 0
        self.frames_since = 0  # frames since the last keyframe
        self.since_reloc: int | None = None  # frames since the last relocalisation (None: none yet)
        self.keyframes = 0
        self.relocalisations = 0
        self.lost = True

    def _level(self, gray: np.ndarray) -> np.ndarray:
        for _ in range(self.config.track_level):
            gray = cv2.resize(gray, (max(1, gray.shape[1] // 2), max(1, gray.shape[0] // 2)),
                              interpolation=cv2.INTER_LINEAR)
        return gray

    def _features(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """ORB keypoint positions (N, 1, 2) at the tracking level, and their descriptors."""
        kps, des = self._orb.detectAndCompute(gray, None)
        if not kps:
            return np.zeros((0, 1, 2), np.float32), None
        return (np.array([k.pt for k in kps], dtype=np.float32) / self._scale).reshape(-1, 1, 2), des

    def reset_reference(self, gray: np.ndarray, features: tuple | None = None) -> None:
        """Make ``gray`` (tracking resolution) the reference keyframe."""
        self._pts, self._ref_des = self._features(gray) if features is None else features
        self.ref_count = len(self._pts)
        self.tracked = self.ref_count
        self.frames_since = 0
        self.lost = self.ref_count < self._init_features()
        self._prev = self._level(gray)

    def _init_features(self) -> int:
        return self.config.min_init_features if self.config.rule == "orb-slam2" else 50

    def _follow(self, prev: np.ndarray, level: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """The points of ``prev`` found in ``level`` (LK both ways, forward–backward check)."""
        if len(pts) == 0:
            return pts
        win = 11 if self.config.track_level == 0 else 9
        lk = dict(winSize=(win, win), maxLevel=max(0, 2 - self.config.track_level), criteria=_LK_CRITERIA)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, level, pts, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(level, prev, nxt, None, **lk)
        fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1) * self._scale
        h, w = level.shape
        p = nxt.reshape(-1, 2)
        inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < self.config.fb_max_error_px) & inside
        return nxt[ok]

    def _track(self, level: np.ndarray) -> None:
        self._pts = self._follow(self._prev, level, self._pts) if self._pts is not None else np.zeros((0, 1, 2),
                                                                                                     np.float32)
        self.tracked = len(self._pts)
        self._prev = level

    def update(self, gray: np.ndarray) -> str | None:
        """Feed the next frame (grey, tracking resolution); the reason a keyframe is due, or None."""
        reason = self._update(gray)
        if reason is not None:
            self.keyframes += 1
        return reason

    def _update(self, gray: np.ndarray) -> str | None:
        cfg = self.config
        timer = cfg.rule == "timer"
        if self._prev is None:
            self.reset_reference(gray)
            return None if self.lost else "first"
        self.frames_since += 1
        if self.since_reloc is not None:
            self.since_reloc += 1
        if self.lost:
            return self._recover(gray)
        level = self._level(gray)
        self._track(level)
        max_frames = cfg.max_frames  # None: no timer and no wait
        after_reloc = max_frames is not None and self.since_reloc is not None and self.since_reloc < max_frames
        lost_below = cfg.min_tracked + 1 if timer else (50 if after_reloc else cfg.lost_below)
        if self.tracked < lost_below:
            # Lost (a cut, a blur burst, a blank wall): recover on this frame if it can be.
            return self._recover(gray)
        c2 = cfg.min_tracked < self.tracked < cfg.ref_ratio * self.ref_count
        if timer:
            if c2:
                return "tracking"
            return "max_frames" if max_frames is not None and self.frames_since >= max_frames else None
        if after_reloc and self.keyframes > max_frames:
            return None  # ORB-SLAM2: no keyframe in the mMaxFrames frames after a relocalisation
        c1a = max_frames is not None and self.frames_since >= max_frames
        c1b = self.frames_since >= cfg.min_frames  # and the local mapper idle, which it always is here
        return "tracking" if c2 and (c1a or c1b) else None

    def _recover(self, gray: np.ndarray) -> str | None:
        """After a loss: relocalise against the last keyframe, else start a new map (the timer
        rule: re-initialise at once), else stay lost."""
        self.lost = True
        feats = self._features(gray)
        pts, des = feats
        if self.config.rule == "timer":
            if len(pts) >= self._init_features():
                self.reset_reference(gray, feats)
                return "reinit"
        else:
            if self.keyframes and des is not None and self._ref_des is not None:
                pairs = self._matcher.knnMatch(des, self._ref_des, k=2)
                good = [m[0].queryIdx for m in pairs
                        if len(m) == 2 and m[0].distance <= 50 and m[0].distance < 0.75 * m[1].distance]
                if len(good) >= self.config.relocalise_matches:
                    # Relocalised: the matched points are the keyframe's points found again;
                    # they are tracked on and counted against the keyframe's reference count.
                    self._pts = pts[good]
                    self.tracked = len(good)
                    self.lost = False
                    self.since_reloc = 0
                    self.relocalisations += 1
                    self._prev = self._level(gray)
                    return None
            level = self._level(gray)
            init, self._init = self._init, None
            if not self.keyframes and len(pts) > self._init_features():
                self.reset_reference(gray, feats)
                return "first"
            if init is not None and len(self._follow(init[0], level, init[1])) > self._init_features():
                self.reset_reference(gray, feats)
                self.since_reloc = None
                return "new_map"
            if len(pts) > self._init_features():
                self._init = (level, pts)
            self._prev = level
            return None
        self._prev = self._level(gray)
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
            # "first"/"reinit"/"new_map" already made this frame the visual reference.
            if self.visual is not None and v not in ("first", "reinit", "new_map"):
                self.visual.reset_reference(gray)
            if self.pose is not None:
                self.pose.reset_reference(t, pose)
        return reason

    @property
    def tracked(self) -> int | None:
        return None if self.visual is None else self.visual.tracked
