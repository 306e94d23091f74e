"""Camera capture for the drone: one reader thread per camera, never blocked by the pipeline.

Sources (``Camera(source)``):

* V4L2 device: an index (``0``, ``"0"``) or a path (``"/dev/video0"``); a missing device is a
  :class:`CameraError` at :meth:`Camera.open`, not a silent black stream.
* Network stream: ``rtsp://``, ``rtsp(s)://``, ``http(s)://``, ``udp://`` URLs (OpenCV's FFmpeg backend).
* GStreamer pipeline: any string containing ``" ! "`` and ending in an ``appsink``.
* A video file, played at its native rate (``rate="native"``) or as fast as it decodes
  (``rate="fast"``), optionally looped.

Timestamps are ``time.monotonic()`` seconds, the clock the telemetry is mapped onto:

* V4L2: OpenCV's ``CAP_PROP_POS_MSEC`` is the kernel buffer timestamp, on CLOCK_MONOTONIC, so
  it is used when it is plausible (within 2 s before arrival); otherwise arrival time.
* Network streams and GStreamer report stream positions, not clock times: arrival time.
* Files at native rate: a monotonic start time plus the frame's PTS (exact spacing, no jitter);
  files in fast mode: arrival time.

Hand-off: the reader thread puts frames into a bounded buffer. For live sources a full buffer
drops its *oldest* frame (counted in :attr:`CameraStats.dropped`), so a slow consumer always gets
the freshest frame and the device's own buffers never back up. A file in fast mode is not
real-time, so there the reader waits for room instead of dropping.

Live sources that stop delivering are reopened with exponential backoff (``backoff_initial_s``
doubling up to ``backoff_max_s``); the stats say how often.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from edge.worker import Worker

__all__ = ["Camera", "CameraError", "CameraStats", "Frame", "classify_source"]

log = logging.getLogger("edge.camera")

_URL_PREFIXES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://", "srt://")
# A V4L2 buffer stamp older than this relative to arrival is not believed (driver using another clock).
_V4L2_STAMP_MAX_AGE_S = 2.0


class CameraError(RuntimeError):
    """A camera that cannot be opened or read, with a one-line reason."""


@dataclass
class Frame:
    image: np.ndarray        # HxWx3 uint8 BGR
    t: float                 # capture time, time.monotonic() seconds
    index: int               # 0-based count of frames delivered by the device/file since start
    stamp_source: str        # "v4l2" (kernel buffer time), "pts" (file PTS + start), "arrival"


@dataclass
class CameraStats:
    captured: int = 0        # frames read from the device
    delivered: int = 0       # frames taken by the consumer
    dropped: int = 0         # frames discarded because the consumer was behind (drop-oldest)
    reconnects: int = 0      # successful reopenings after a failure
    read_failures: int = 0   # failed reads / opens
    connected: bool = False
    ended: bool = False      # a file reached its end (and is not looping)
    last_error: str = ""
    fps: float = 0.0         # capture rate over the last ~2 s
    source_kind: str = ""
    _recent: deque = field(default_factory=lambda: deque(maxlen=64), repr=False)


def classify_source(source: str | int) -> tuple[str, str | int]:
    """Return (kind, normalized source), kind in {"v4l2", "url", "gstreamer", "file"}."""
    if isinstance(source, bool):
        raise CameraError(f"camera: invalid source {source!r}")
    if isinstance(source, int):
        return "v4l2", source
    s = str(source).strip()
    if not s:
        raise CameraError("camera: empty source")
    if s.isdigit():
        return "v4l2", int(s)
    if s.lower().startswith(_URL_PREFIXES):
        return "url", s
    if " ! " in s or s.startswith(("v4l2src", "libcamerasrc", "rtspsrc", "filesrc", "videotestsrc")):
        return "gstreamer", s
    if s.startswith("/dev/"):
        return "v4l2", s
    return "file", s


class Camera(Worker):
    """A camera with a reader thread (edge.worker). ``start()``, then ``read()`` frames; ``stop()`` at the end."""

    thread_name = "camera-reader"
    stop_timeout_s = 3.0

    def __init__(
        self,
        source: str | int,
        *,
        rate: str = "native",
        loop: bool = False,
        buffer: int = 2,
        width: int = 0,
        height: int = 0,
        fps: float = 0.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
    ):
        if rate not in ("native", "fast"):
            raise CameraError(f"camera: rate must be 'native' or 'fast', got {rate!r}")
        if buffer < 1:
            raise CameraError(f"camera: buffer must be >= 1, got {buffer}")
        self.kind, self.source = classify_source(source)
        self.rate = rate
        self.loop = loop
        self.width, self.height, self.fps_request = int(width), int(height), float(fps)
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.stats = CameraStats(source_kind=self.kind)
        self._buf: deque[Frame] = deque()
        self._buf_max = buffer
        self._cond = threading.Condition()
        Worker.__init__(self)
        self._cap: cv2.VideoCapture | None = None
        self._index = 0
        self._t0: float | None = None        # file playback: monotonic time of PTS 0
        self._pts_base = 0.0                 # file playback: PTS offset added per loop
        self._last_pts = 0.0
        self.native_fps = 0.0
        self.frame_size = (0, 0)             # (width, height) the source reports once open

    # -- opening -----------------------------------------------------------------------------

    @property
    def buffer(self) -> int:
        return self._buf_max

    @buffer.setter
    def buffer(self, n: int) -> None:
        """Resize the hand-off buffer (e.g. once the pipeline's worst stall is known)."""
        if n < 1:
            raise CameraError(f"camera: buffer must be >= 1, got {n}")
        with self._cond:
            self._buf_max = int(n)
            while len(self._buf) > self._buf_max:
                self._buf.popleft()
                self.stats.dropped += 1

    @property
    def blocking_handoff(self) -> bool:
        return self.kind == "file" and self.rate == "fast"

    def check_exists(self) -> None:
        """Raise CameraError when the source cannot be there (no device, no permission, no file, no
        GStreamer); opens nothing (the pre-flight calls it)."""
        if self.kind == "v4l2":
            path = f"/dev/video{self.source}" if isinstance(self.source, int) else self.source
            if not os.path.exists(path):
                raise CameraError(f"camera: V4L2 device {path} does not exist (is the camera plugged in? "
                                  "`v4l2-ctl --list-devices` lists them)")
            if not os.access(path, os.R_OK | os.W_OK):
                raise CameraError(f"camera: no permission to open {path} (the service user needs group 'video')")
        elif self.kind == "file":
            p = Path(self.source)
            if not p.is_file():
                raise CameraError(f"camera: video file {p} does not exist")
        elif self.kind == "gstreamer":
            if not cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
                raise CameraError("camera: this OpenCV build has no GStreamer backend; use a V4L2 device, "
                                  "a URL or a file, or install an OpenCV built with GStreamer")

    def _open_capture(self) -> cv2.VideoCapture:
        if self.kind == "v4l2":
            cap = cv2.VideoCapture(self.source, cv2.CAP_V4L2)
        elif self.kind == "gstreamer":
            cap = cv2.VideoCapture(self.source, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(self.source, cv2.CAP_FFMPEG)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"camera: cannot open {self.kind} source {self.source!r}")
        if self.kind == "v4l2":
            # Fewer kernel buffers = fresher frames; the reader thread keeps the queue short anyway.
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 2)
            if self.width and self.height:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps_request:
                cap.set(cv2.CAP_PROP_FPS, self.fps_request)
        self.native_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.frame_size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        return cap

    def open(self) -> None:
        """Open the source now; raises :class:`CameraError` with a one-line reason."""
        self.check_exists()
        self._cap = self._open_capture()
        self.stats.connected = True

    # -- reader thread -----------------------------------------------------------------------

    def _open(self) -> None:
        if self._cap is None:
            self.open()

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self.stats.connected = False

    def __enter__(self) -> "Camera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _stamp(self, t_arrival: float) -> tuple[float, str]:
        cap = self._cap
        if self.kind == "v4l2":
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            if ms > 0:
                t = ms / 1000.0
                if 0.0 <= t_arrival - t <= _V4L2_STAMP_MAX_AGE_S:
                    return t, "v4l2"
            return t_arrival, "arrival"
        if self.kind == "file" and self.rate == "native":
            pts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 + self._pts_base
            if pts < self._last_pts:  # broken PTS: keep time monotonic
                pts = self._last_pts + (1.0 / self.native_fps if self.native_fps else 0.0)
            self._last_pts = pts
            if self._t0 is None:
                self._t0 = t_arrival - pts
            return self._t0 + pts, "pts"
        return t_arrival, "arrival"

    def _pace(self) -> None:
        """Native-rate file playback: sleep until this frame's PTS is due."""
        if self.kind != "file" or self.rate != "native" or self._t0 is None:
            return
        due = self._t0 + self._last_pts
        delay = due - time.monotonic()
        if delay > 0:
            self._stop.wait(delay)

    def _handoff(self, frame: Frame) -> None:
        with self._cond:
            if self.blocking_handoff:
                while len(self._buf) >= self._buf_max and not self._stop.is_set():
                    self._cond.wait(0.1)
            elif len(self._buf) >= self._buf_max:
                self._buf.popleft()
                self.stats.dropped += 1
            self._buf.append(frame)
            self._cond.notify_all()

    def _reopen_with_backoff(self, reason: str) -> bool:
        """Release and reopen a live source; False when stopping."""
        self.stats.connected = False
        self.stats.last_error = reason
        log.warning("camera: %s; reconnecting", reason)
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        delay = self.backoff_initial_s
        while not self._stop.is_set():
            if self._stop.wait(delay):
                return False
            try:
                self.check_exists()
                self._cap = self._open_capture()
            except CameraError as e:
                self.stats.read_failures += 1
                self.stats.last_error = str(e)
                delay = min(delay * 2.0, self.backoff_max_s)
                continue
            self.stats.connected = True
            self.stats.reconnects += 1
            log.info("camera: reconnected to %s", self.source)
            return True
        return False

    def _run(self) -> None:
        consecutive_fail = 0
        while not self._stop.is_set():
            cap = self._cap
            ok, img = (False, None) if cap is None else cap.read()
            t_arrival = time.monotonic()
            if not ok or img is None:
                if self.kind == "file":
                    if self.loop and self.stats.captured > 0:
                        self._pts_base = self._last_pts + (1.0 / self.native_fps if self.native_fps else 0.04)
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    self.stats.ended = True
                    self.stats.connected = False
                    with self._cond:
                        self._cond.notify_all()
                    return
                consecutive_fail += 1
                self.stats.read_failures += 1
                # One failed read can be a hiccup; a few in a row means the stream is gone.
                if consecutive_fail >= 3:
                    if not self._reopen_with_backoff("no frames from the source"):
                        return
                    consecutive_fail = 0
                else:
                    self._stop.wait(0.02)
                continue
            consecutive_fail = 0
            t, src = self._stamp(t_arrival)
            self._pace()
            frame = Frame(image=img, t=t, index=self._index, stamp_source=src)
            self._index += 1
            self.stats.captured += 1
            rec = self.stats._recent
            rec.append(t_arrival)
            if len(rec) >= 2 and rec[-1] > rec[0]:
                self.stats.fps = (len(rec) - 1) / (rec[-1] - rec[0])
            self._handoff(frame)

    # -- consumer side -----------------------------------------------------------------------

    def read(self, timeout: float | None = 1.0) -> Frame | None:
        """The oldest buffered frame, waiting up to ``timeout`` s; None on timeout or end of file."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._buf:
                if self.stats.ended or self._stop.is_set():
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)
            frame = self._buf.popleft()
            self.stats.delivered += 1
            self._cond.notify_all()
            return frame

    @property
    def finished(self) -> bool:
        """True once a non-looping file has been read to its end and every frame was taken."""
        with self._cond:
            return self.stats.ended and not self._buf
