"""The operator's trigger: MAV_CMD_IMAGE_START_CAPTURE / IMAGE_STOP_CAPTURE for the camera component.

A single capture asks the daemon for a keyframe now (``request``: the selector picks the best
frame since the last keyframe); an interval capture asks every ``param2`` seconds, for
``param3`` images or until IMAGE_STOP_CAPTURE. Kept here too: what CAMERA_CAPTURE_STATUS
reports about it (``image_status``, ``image_interval``).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

from .link import mavlink

__all__ = ["CaptureTrigger"]


class CaptureTrigger:
    """``request()``: ask for a keyframe now; True when taken, False when no frames flow."""

    def __init__(self, request: Callable[[], bool], component_id: int):
        self.request = request
        self.component_id = component_id
        self._lock = threading.Lock()
        self._outstanding = 0                # asked for, not yet delivered as a keyframe
        self._interval: list | None = None   # [period_s, shots left or None (forever), next due]
        self._last_sequence = 0

    def start(self, cam: float, interval: float, count: float, seq: float, addressed: bool) -> int | None:
        """IMAGE_START_CAPTURE: param1 camera (0 all, 1 our one sensor), param2 interval s, param3
        images (0 until IMAGE_STOP_CAPTURE, 1 one), param4 the single capture's sequence number
        (a retransmitted command is not a second capture). Returns the ACK's result; None: the
        broadcast names another camera, no ACK."""
        if not all(math.isfinite(v) for v in (cam, interval, count, seq)):
            return mavlink.MAV_RESULT_DENIED
        if int(cam) not in (0, 1, self.component_id):
            return mavlink.MAV_RESULT_DENIED if addressed else None
        count = int(count)
        if count < 0 or (count != 1 and not interval > 0):
            return mavlink.MAV_RESULT_DENIED
        if count == 1:
            if seq and int(seq) == self._last_sequence:
                return mavlink.MAV_RESULT_ACCEPTED  # the same command again: already captured
            if not self._shoot():
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._last_sequence = int(seq)
            return mavlink.MAV_RESULT_ACCEPTED
        with self._lock:
            self._interval = [float(interval), count or None, time.monotonic()]
        return mavlink.MAV_RESULT_ACCEPTED

    def stop(self) -> None:
        """IMAGE_STOP_CAPTURE: the interval capture ends (a single one asked for still comes)."""
        with self._lock:
            self._interval = None

    def delivered(self) -> None:
        """A keyframe the operator asked for is in."""
        with self._lock:
            self._outstanding = max(0, self._outstanding - 1)

    def service(self, now: float) -> None:
        """The interval capture's next shot, when due (called by the component's thread)."""
        with self._lock:
            iv = self._interval
            if iv is None or now < iv[2]:
                return
            iv[2] = max(iv[2] + iv[0], now)  # a late shot does not make the next ones bunch up
        if self._shoot() and iv[1] is not None:
            with self._lock:
                iv[1] -= 1
                if iv[1] <= 0 and self._interval is iv:
                    self._interval = None

    def _shoot(self) -> bool:
        if not self.request():
            return False
        with self._lock:
            self._outstanding += 1
        return True

    @property
    def image_status(self) -> int:
        """CAMERA_CAPTURE_STATUS.image_status: 0 idle, 1 capturing, 2 interval set, 3 both."""
        with self._lock:
            return (2 if self._interval is not None else 0) + (1 if self._outstanding else 0)

    @property
    def image_interval(self) -> float:
        with self._lock:
            return float(self._interval[0]) if self._interval else 0.0
