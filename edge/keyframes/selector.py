"""The streaming keyframe selector: one frame in at a time, selected keyframes out.

Per frame (cheap, always): exact halvings of the frame down to the tracking resolution, its grey
copy for the base trigger, and the raw quality scores on a 112×112 copy made from the same
halvings (one pass over the full frame in all). The frame is kept in a ring of ``max_window`` frames.
Per base keyframe (the paper's Fig. 2): once the last frame of its candidate window has arrived,
the frames that show the base keyframe's new content are kept (:func:`edge.keyframes.new_content.admissible`),
quality is normalised over them, the top Q = ⌈len/3⌉ frames go through the segmentation
model in one batch, and the best is selected.

Modes (the paper's ablation, Fig. 6):

* ``base`` — the base keyframe itself, emitted at once (what the V-SLAM would keep).
* ``quality`` — the window frame with the best sc_quality; no model.
* ``semantic`` — Q frames spread evenly over the window (same model budget as ``full``, but no
  quality pre-filter) go through the model; the best sc_semantic wins, no text → the base frame.
* ``full`` — top-Q by sc_quality through the model; best sc_semantic wins (ties → better
  quality), no text anywhere → the best quality.

Bounds: at most ``max_window`` frames are held (their references: the caller must not reuse a
frame's buffer after pushing it), each with its half-size copy (a quarter of its bytes more). A keyframe is emitted at most ``max_after(max_window)`` frames
after its base keyframe (``(max_window − 1) // 3``; 9 frames = 0.36 s at 25 fps by default), plus
one model call on at most ⌈max_window / 3⌉ frames.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import cv2
import numpy as np

from edge.keyframes.new_content import admissible, layout
from edge.keyframes.quality import (
    BRIGHTNESS_SCORES,
    DEFAULT_BRIGHTNESS,
    DEFAULT_SHARPNESS,
    QUALITY_SIZE,
    SHARPNESS_SCORES,
    blur_raw,
    brightness_raw,
    normalise_in_window,
)
from edge.keyframes.semantic import semantic_scores
from edge.keyframes.triggers import TRIGGERS, BaseTrigger, PoseTriggerConfig, VisualTriggerConfig
from edge.keyframes.window import Window, candidate_window, max_after
from edge.pose import Pose

__all__ = ["MODES", "SelectorConfig", "Keyframe", "KeyframeSelector", "STAGES", "BASE_TRIGGER_STAGES", "downscale",
           "halvings"]

MODES = ("base", "quality", "semantic", "full")
# "resize" and "trigger" are the base trigger's own cost (what a V-SLAM front end pays anyway); the
# rest is what selection adds.
STAGES = ("resize", "trigger", "quality_copy", "blur", "brightness", "semantic_prep", "semantic_model",
          "semantic_score", "select")
BASE_TRIGGER_STAGES = ("resize", "trigger")


def downscale(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Anti-aliased downscale at a fraction of INTER_AREA's cost.

    Bilinear resampling at exactly half size averages each pair of pixels, i.e. it *is* an area
    filter, and OpenCV has a fast path for it; halving both axes while both are at least twice
    their target and finishing with one bilinear step costs a fraction of OpenCV 5's INTER_AREA
    (320×169 → 112×112: 0.07 ms against 0.22 on the AVX-512 dev box, one thread; the blur score
    of the two 112×112 copies correlates at 0.9998 over the text video).
    """
    while img.shape[1] >= 2 * width and img.shape[0] >= 2 * height:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_LINEAR)
    if (img.shape[1], img.shape[0]) == (width, height):
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)


def halvings(img: np.ndarray, min_width: int) -> list[np.ndarray]:
    """``img`` and its exact halvings (each a 2×2 average, OpenCV's fast path) while the next one
    is still at least ``min_width`` wide. The first halving is the one pass over the full frame;
    a non-integer resize of a colour frame costs as much again (480×253 → 320×169: 0.47 ms against
    0.46 ms for 960×506 → 480×253, measured here with a warm cache), so scaling to an exact size
    is left to the small grey and quality copies."""
    out = [img]
    while out[-1].shape[1] // 2 >= min_width and out[-1].shape[0] >= 16:
        last = out[-1]
        out.append(cv2.resize(last, (last.shape[1] // 2, last.shape[0] // 2), interpolation=cv2.INTER_LINEAR))
    return out


@dataclass
class SelectorConfig:
    mode: str = "full"
    trigger: str = "visual"  # "visual" | "pose" | "both"
    fps: float = 25.0  # sets the visual trigger's max_frames when that is left at None
    visual: VisualTriggerConfig = field(default_factory=lambda: VisualTriggerConfig(max_frames=None))
    pose: PoseTriggerConfig = field(default_factory=PoseTriggerConfig)
    visual_fallback: bool = True
    max_window: int = 30  # frames held, and the cap on a candidate window
    track_width: int = 320  # tracking resolution (width; height keeps the aspect)
    border: float = 0.05  # border band for eq. 4, fraction of each side
    min_text_fraction: float = 0.0005  # less text than this (of the mask) counts as none
    # Only frames that look more like the base keyframe than like the last selected one compete
    # (see new_content.admissible); False is the paper's window as written.
    new_content_only: bool = True
    # sc_BR: "exposure" (mean lightness only, see quality.brightness_raw) or "eq3" (the paper's
    # formula, which also marks contrast down)
    brightness: str = DEFAULT_BRIGHTNESS
    # sc_BL: "laplacian" (eq. 2) or "relative" (its share of the gradient energy, see quality.blur_raw)
    sharpness: str = DEFAULT_SHARPNESS

    def validate(self) -> None:
        """The one set of rules (the daemon's [selection] is checked by it too); one line naming the key."""
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {', '.join(TRIGGERS)}, got {self.trigger!r}")
        if self.max_window < 1:
            raise ValueError(f"max_window must be > 0, got {self.max_window!r}")
        if self.track_width < 32:
            raise ValueError(f"track_width must be >= 32, got {self.track_width!r}")
        if not 0 <= self.border < 0.5:
            raise ValueError(f"border must be in [0, 0.5), got {self.border!r}")
        if self.brightness not in BRIGHTNESS_SCORES:
            raise ValueError(f"brightness must be one of {', '.join(BRIGHTNESS_SCORES)}, got {self.brightness!r}")
        if self.sharpness not in SHARPNESS_SCORES:
            raise ValueError(f"sharpness must be one of {', '.join(SHARPNESS_SCORES)}, got {self.sharpness!r}")
        self.visual.validate()
        self.pose.validate()


@dataclass
class Keyframe:
    # The selector's own count of frames pushed (0-based) at the selected frame: windows and
    # base_frame / emitted_at count in it. It is the camera's frame index only while the camera
    # drops nothing; ``source_frame`` is the source's own index (the camera's, the video's), when
    # the caller gave it.
    frame: int
    t: float
    mode: str
    base_frame: int
    base_reason: str
    window: tuple[int, int]  # the candidate window, inclusive (the new-content rule may leave out some of it)
    sc_quality: float | None  # eq. 1, normalised in the window (None in base mode)
    sc_semantic: float | None  # eq. 4 (None when the frame did not go through the model)
    text_fraction: float | None
    blur: float  # raw sc_BL
    brightness: float  # raw sc_BR
    pose: Pose | None
    emitted_at: int  # frame index when the selection was made
    evaluated: int  # frames that went through the model for this window
    image: np.ndarray | None = field(default=None, repr=False)
    base_image: np.ndarray | None = field(default=None, repr=False)  # the base keyframe's frame, when held
    source_frame: int | None = None  # the capture's index (edge.camera.Frame.index) given to push()

    @property
    def latency_frames(self) -> int:
        return self.emitted_at - self.base_frame

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ("image", "base_image", "pose")}
        d["window"] = list(self.window)
        for k in ("sc_quality", "sc_semantic", "text_fraction", "blur", "brightness"):
            if d[k] is not None:
                d[k] = float(f"{d[k]:.6g}")
        d["t"] = round(self.t, 6)
        d["latency_frames"] = self.latency_frames
        d["pose"] = self.pose.to_dict() if self.pose is not None else None
        return d


@dataclass
class _Entry:
    index: int
    t: float
    image: np.ndarray
    pose: Pose | None
    blur: float
    brightness: float
    half: np.ndarray | None = None  # the frame at half size, when push made one (the model may start from it)
    layout: np.ndarray | None = None  # see layout(), for the new-content test
    lightness: float = 0.0  # mean grey level of the quality copy, for the new-content test
    source_frame: int | None = None


class KeyframeSelector:
    """Feed frames with :meth:`push`; call :meth:`finish` at the end of the stream.

    ``segmenter`` is an :class:`edge.segmenter.Segmenter` (anything with ``masks(frames)``), needed
    by the ``semantic`` and ``full`` modes. ``on_frame`` (optional) receives a dict per frame
    (index, t, blur, brightness, base reason, tracked) and a second dict per window-scored frame
    (``sc_quality``/``sc_semantic``) — the replay's score timeline; the daemon leaves it out.
    """

    def __init__(
        self,
        config: SelectorConfig | None = None,
        segmenter=None,
        on_frame: Callable[[dict], None] | None = None,
        profile: bool = True,
        trigger=None,
    ):
        self.config = config or SelectorConfig()
        self.config.validate()
        cfg = self.config
        if cfg.mode in ("semantic", "full") and segmenter is None:
            raise ValueError(f"mode {cfg.mode!r} needs a segmentation model")
        visual = cfg.visual
        if visual.max_frames is None:
            visual = VisualTriggerConfig(**{**asdict(visual), "max_frames": max(1, int(round(cfg.fps)))})
        # Any object with update(gray, t, pose) -> reason | None and .tracked can stand in (tests,
        # or a V-SLAM's own keyframe decisions fed through).
        self.trigger = trigger or BaseTrigger(cfg.trigger, visual, cfg.pose, cfg.visual_fallback)
        self.segmenter = segmenter
        self.on_frame = on_frame
        self.profile = profile
        self._buffer: deque[_Entry] = deque(maxlen=cfg.max_window)
        self._pending: deque[tuple[int, str]] = deque()
        self._last_selected: int | None = None
        # (layout, mean grey) of what was already seen, for the new-content test: the last
        # selected keyframe, and before any the stream's first frame (the view the V-SLAM started from)
        self._seen: tuple[np.ndarray, float] | None = None
        self._first: int | None = None
        self._index = -1
        self.frames = 0
        self.base_count = 0
        self.selected_count = 0
        self.model_frames = 0
        self.model_calls = 0
        self.cpu_s = {s: 0.0 for s in STAGES}

    # -- timing --------------------------------------------------------------------------------
    def _tick(self) -> float:
        return time.process_time() if self.profile else 0.0

    def _tock(self, stage: str, start: float) -> float:
        if not self.profile:
            return 0.0
        now = time.process_time()
        self.cpu_s[stage] += now - start
        return now

    # -- streaming -----------------------------------------------------------------------------
    @property
    def latency_bound_frames(self) -> int:
        """Frames after its base keyframe by which any keyframe is emitted."""
        return 0 if self.config.mode == "base" else max_after(self.config.max_window)

    def push(self, frame_bgr: np.ndarray, t: float, pose: Pose | None = None,
             source_frame: int | None = None) -> list[Keyframe]:
        """Feed one BGR frame (HxWx3 uint8; grey HxW is accepted) taken at time ``t`` seconds;
        ``source_frame``: the frame's index in its source (camera, video), carried into the keyframe."""
        if frame_bgr is None or frame_bgr.ndim not in (2, 3) or frame_bgr.size == 0:
            raise ValueError(f"push: expected an HxWx3 image, got {None if frame_bgr is None else frame_bgr.shape}")
        if frame_bgr.ndim == 2:
            frame_bgr = cv2.cvtColor(frame_bgr, cv2.COLOR_GRAY2BGR)
        cfg = self.config
        self._index += 1
        self.frames += 1
        idx = self._index
        if self._first is None:
            self._first = idx

        s = self._tick()
        h, w = frame_bgr.shape[:2]
        tw = min(cfg.track_width, w)
        th = max(8, int(round(h * tw / w)))
        levels = halvings(frame_bgr, tw)
        half = levels[1] if len(levels) > 1 else None
        small = levels[-1]  # between tw and 2·tw wide
        gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        if gray.shape[1] != tw:
            gray = cv2.resize(gray, (tw, th), interpolation=cv2.INTER_LINEAR)  # one channel: a third of the work
        s = self._tock("resize", s)
        reason = self.trigger.update(gray, t, pose)
        s = self._tock("trigger", s)
        q112 = downscale(small, *QUALITY_SIZE)
        g112 = cv2.cvtColor(q112, cv2.COLOR_BGR2GRAY)
        lay = layout(g112) if cfg.new_content_only else None
        light = cv2.mean(g112)[0] if cfg.new_content_only else 0.0
        s = self._tock("quality_copy", s)
        blur = blur_raw(g112, cfg.sharpness)
        s = self._tock("blur", s)
        bright = brightness_raw(q112, cfg.brightness)
        self._tock("brightness", s)

        if idx == self._first and lay is not None:
            self._seen = (lay, light)
        self._buffer.append(_Entry(idx, float(t), frame_bgr, pose, blur, bright, half, lay, light, source_frame))
        if self.on_frame is not None:
            self.on_frame(
                {"index": idx, "t": float(t), "blur": blur, "brightness": bright, "base": reason,
                 "tracked": self.trigger.tracked}
            )
        if reason is not None:
            self.base_count += 1
            self._pending.append((idx, reason))
        return self._resolve(final=False)

    def finish(self) -> list[Keyframe]:
        """End of stream: decide the pending windows with the frames there are."""
        return self._resolve(final=True)

    def select_now(self, reason: str = "manual") -> list[Keyframe]:
        """The operator's trigger: a keyframe now, the best of the frames since the last selected
        one (at most ``max_window``, ending with the latest frame), chosen as the mode chooses.
        Windows still waiting for their later frames are decided first, with the frames there are.
        The last keyframe returned is the one asked for; none when no frame arrived since the last
        selected keyframe (ask again after the next frame)."""
        out = self._resolve(final=True)
        if self._first is None:
            return out
        idx = self._index
        floor = self._first if self._last_selected is None else self._last_selected + 1
        lo = max(floor, idx - self.config.max_window + 1)
        if lo > idx:
            return out
        self.base_count += 1
        kf = self._select(Window(base=idx, lo=lo, hi=idx, size=idx - lo + 1), reason)
        if kf is not None:
            self._selected(kf)
            out.append(kf)
        return out

    def _selected(self, kf: Keyframe) -> None:
        self._last_selected = kf.frame
        kept = next((e for e in self._buffer if e.index == kf.frame), None)
        self._seen = None if kept is None or kept.layout is None else (kept.layout, kept.lightness)
        self.selected_count += 1

    # -- selection -----------------------------------------------------------------------------
    def _resolve(self, final: bool) -> list[Keyframe]:
        out = []
        while self._pending:
            base, reason = self._pending[0]
            if self.config.mode == "base":
                win = Window(base=base, lo=base, hi=base, size=1)
            else:
                win = candidate_window(base, self._last_selected, self.config.max_window, self._first or 0)
            if win.hi > self._index and not final:
                break
            self._pending.popleft()
            kf = self._select(win, reason)
            if kf is not None:
                self._selected(kf)
                out.append(kf)
        return out

    def _select(self, win: Window, reason: str) -> Keyframe | None:
        cfg = self.config
        s = self._tick()
        cands = [e for e in self._buffer if win.lo <= e.index <= win.hi]
        if not cands:
            return None  # cannot happen with the ring sized to max_window; kept for safety
        if cfg.mode != "base" and cfg.new_content_only:
            cands = admissible(cands, win.base, self._seen, {e.index: e.lightness for e in self._buffer})
        base_pos = next((i for i, e in enumerate(cands) if e.index == win.base), 0)
        n = len(cands)
        if cfg.mode == "base":
            e = cands[base_pos]
            self._tock("select", s)
            return self._keyframe(e, win, reason, None, None, None, 0, e.image)

        quality = normalise_in_window([e.blur for e in cands], [e.brightness for e in cands])
        sem = np.full(n, np.nan)
        frac = np.full(n, np.nan)
        chosen = int(np.argmax(quality))
        evaluated = 0
        if cfg.mode in ("semantic", "full"):
            q = math.ceil(n / 3)
            if cfg.mode == "full":
                picks = np.argsort(-quality, kind="stable")[:q]
            else:
                picks = np.unique(((np.arange(q) + 0.5) * n / q).astype(int).clip(0, n - 1))
            s = self._tock("select", s)
            batch = self.segmenter.prepare([self._model_source(cands[i]) for i in picks])
            s = self._tock("semantic_prep", s)
            logits = self.segmenter.run(batch)
            s = self._tock("semantic_model", s)
            masks = self.segmenter.masks_from_logits(logits)
            scores, fractions = semantic_scores(masks, cfg.border, cfg.min_text_fraction)
            s = self._tock("semantic_score", s)
            sem[picks] = scores
            frac[picks] = fractions
            evaluated = len(picks)
            self.model_frames += evaluated
            self.model_calls += 1
            if scores.max() > 0:
                best = scores.max()
                tied = [int(p) for p, sc in zip(picks, scores) if sc == best]
                chosen = max(tied, key=lambda i: quality[i])
            elif cfg.mode == "semantic":
                chosen = base_pos
        e = cands[chosen]
        if self.on_frame is not None:
            for i, c in enumerate(cands):
                rec = {"index": c.index, "window_of": win.base, "sc_quality": float(quality[i])}
                if not math.isnan(sem[i]):
                    rec["sc_semantic"] = float(sem[i])
                    rec["text_fraction"] = float(frac[i])
                self.on_frame(rec)
        self._tock("select", s)
        return self._keyframe(
            e, win, reason, float(quality[chosen]),
            None if math.isnan(sem[chosen]) else float(sem[chosen]),
            None if math.isnan(frac[chosen]) else float(frac[chosen]),
            evaluated,
            next((c.image for c in cands if c.index == win.base), None),
        )

    def _model_source(self, e: _Entry) -> np.ndarray:
        """The half-size copy when it still covers the model's input (area-resizing a quarter of
        the pixels: 0.5 ms instead of 1.4 for 960×506 → 256×128), else the frame itself."""
        size = getattr(self.segmenter, "input_size", None)
        if e.half is not None and size is not None and e.half.shape[1] >= size[0] and e.half.shape[0] >= size[1]:
            return e.half
        return e.image

    def _keyframe(self, e: _Entry, win: Window, reason: str, quality, sem, frac, evaluated, base_image) -> Keyframe:
        return Keyframe(
            frame=e.index, t=e.t, mode=self.config.mode, base_frame=win.base, base_reason=reason,
            window=(win.lo, win.hi), sc_quality=quality, sc_semantic=sem, text_fraction=frac,
            blur=e.blur, brightness=e.brightness, pose=e.pose, emitted_at=self._index,
            evaluated=evaluated, image=e.image, base_image=base_image, source_frame=e.source_frame,
        )

    # -- reporting -----------------------------------------------------------------------------
    def cost_per_frame_ms(self) -> dict[str, float]:
        """Average process CPU milliseconds per pushed frame, by stage (all threads counted)."""
        n = max(1, self.frames)
        d = {k: 1000.0 * v / n for k, v in self.cpu_s.items()}
        d["total"] = sum(d.values())
        d["base_trigger"] = sum(d[k] for k in BASE_TRIGGER_STAGES)
        d["selection"] = d["total"] - d["base_trigger"]
        return d
