"""The selector thread: camera frames (with the pose at their time) into the keyframe selector.

Inference runs here, so the thread pins itself to the inference CPUs. Selected keyframes go
onto the keyframe queue, which blocks when full: a selected keyframe is never dropped. When
stopped (or when the camera's file ends) the windows still open are decided with the frames
there are (``KeyframeSelector.finish``), then :data:`~edge.daemon.writer.END` is queued.
:meth:`SelectorLoop.request_capture` is the operator's trigger (MAVLink IMAGE_START_CAPTURE):
at the next frame, the best frame since the last keyframe is selected at once
(``KeyframeSelector.select_now``).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

from edge.daemon.build import pin_current_thread
from edge.daemon.writer import END
from edge.worker import Worker

__all__ = ["SelectorLoop"]

log = logging.getLogger("edge.daemon")

_FPS_WINDOW = 60  # frames the processed rate is measured over


class SelectorLoop(Worker):
    """``pose_at(t)``: the vehicle pose at a frame's time, or None; ``on_drops()``: called when the
    camera has dropped frames since the last call (the daemon may grow its buffer)."""

    thread_name = "selector"

    def __init__(self, camera, selector, keyframes: queue.Queue, *, cpus: list[int],
                 pose_at: Callable[[float], object] = lambda t: None, on_drops: Callable[[], None] = lambda: None):
        Worker.__init__(self)
        self.camera = camera
        self.selector = selector
        self.keyframes = keyframes
        self.cpus = cpus
        self.pose_at = pose_at
        self.on_drops = on_drops
        self.frames = 0
        self.last_frame_mono = 0.0
        self.error: str | None = None
        self.ended = False  # the camera's file ended (not a stop)
        self._pending = None  # a selector swapped in by a reload, taken up between frames
        self._times: list[float] = []
        self._captures_asked = 0  # operator triggers not yet answered with a keyframe
        self._ask_lock = threading.Lock()

    def request_capture(self) -> bool:
        """Ask for a keyframe now (the best frame since the last one); False when frames do not flow."""
        if not self.alive or self.error is not None:
            return False
        with self._ask_lock:
            self._captures_asked += 1
        return True

    def replace_selector(self, selector) -> None:
        """Use ``selector`` from the next frame; the old one decides its open windows first."""
        self._pending = selector

    def processed_fps(self) -> float:
        """Frames per second the selector took over its last 60 frames (bursts after a model call)."""
        ts = self._times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def _emit(self, keyframes) -> None:
        for kf in keyframes:
            self.keyframes.put(kf)  # blocks when full: never drop a selected keyframe

    def _capture_now(self, kfs: list) -> list:
        manual = self.selector.select_now("manual")
        if manual and manual[-1].base_reason == "manual":
            with self._ask_lock:
                self._captures_asked -= 1
        return kfs + manual

    def _run(self) -> None:
        pin_current_thread(self.cpus)
        seen_dropped = 0
        try:
            while not self._stop.is_set():
                if self._pending is not None:
                    old, self.selector, self._pending = self.selector, self._pending, None
                    self._emit(old.finish())
                f = self.camera.read(timeout=0.2)
                if f is None:
                    if self.camera.finished:
                        self.ended = True
                        log.info("daemon: camera source ended after %d frames", self.frames)
                        break
                    continue
                if self.camera.stats.dropped > seen_dropped:
                    seen_dropped = self.camera.stats.dropped
                    self.on_drops()
                kfs = self.selector.push(f.image, f.t, self.pose_at(f.t), source_frame=f.index)
                if self._captures_asked:
                    kfs = self._capture_now(kfs)
                now = time.monotonic()
                self.frames += 1
                self.last_frame_mono = now
                self._times.append(now)
                if len(self._times) > _FPS_WINDOW:
                    del self._times[:-_FPS_WINDOW]
                self._emit(kfs)
            self._emit(self.selector.finish())  # in-flight windows: decide with the frames there are
        except Exception as e:
            self.error = f"selector: {type(e).__name__}: {e}"
            log.exception("daemon: selector thread failed")
        finally:
            self.keyframes.put(END)
