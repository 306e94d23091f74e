"""The writer: each selected keyframe into the outbox (durable on return), then announced over MAVLink.

Order per keyframe: the camera's capture log gives it the next image index (durable), the
outbox stores it under a fresh item id with that index in its metadata, then the camera
component announces it (once its pose is known; see ``edge.mavlink.camera_component``). A
keyframe the outbox could not store is still announced, as a failed capture, so the indexes a
ground station sees have no holes.

The policy lives here: what metadata a keyframe carries (:func:`keyframe_meta`) and the priority
it is sent with (:func:`keyframe_priority`: its semantic score, else its quality score).

Backpressure: a selected keyframe is never dropped. The keyframe queue between the selector and
the writer blocks when full, which stalls the selector; what waits then are candidate frames,
dropped oldest first in the camera's buffer.
"""

from __future__ import annotations

import logging
import queue
import uuid
from dataclasses import dataclass
from pathlib import Path

from edge.daemon.status import LastKeyframe
from edge.worker import Worker

__all__ = ["KeyframeWriter", "keyframe_meta", "keyframe_priority", "END"]

log = logging.getLogger("edge.daemon")

END = object()  # put on the keyframe queue after the last keyframe


def keyframe_priority(kf) -> float:
    """Send order in the outbox: the text score when the model ran, else the quality score."""
    return kf.sc_semantic if kf.sc_semantic is not None else (kf.sc_quality or 0.0)


def keyframe_meta(kf, *, image_index: int | None, segmenter=None, telemetry=None) -> dict:
    """The metadata stored (and sent) with a keyframe: the selector's record, plus the camera
    capture index, the model's hash and the time and telemetry state at capture."""
    meta = kf.to_dict()
    if image_index is not None:
        meta["image_index"] = image_index
    if segmenter is not None:
        meta["model"] = segmenter.info.metadata.get("model_hash", Path(segmenter.info.path).name)
    if telemetry is not None:
        gps = telemetry.gps_utc_us_at(kf.t)
        meta["time_utc_us"] = gps if gps is not None else telemetry.utc_us_at(kf.t)
        meta["time_utc_source"] = "gps" if gps is not None else "host"  # the autopilot's GPS time, or our clock
        meta["telemetry"] = telemetry.state()
    return meta


@dataclass
class WriterCounters:
    selected: int = 0
    stored: int = 0
    store_failed: int = 0


class KeyframeWriter(Worker):
    """Takes keyframes off ``keyframes`` until :data:`END`; ``segmenter`` is read at each keyframe
    (a reload may swap it)."""

    thread_name = "writer"

    def __init__(self, keyframes: queue.Queue, outbox, camera_component=None, telemetry=None,
                 segmenter=lambda: None):
        Worker.__init__(self)
        self.keyframes = keyframes
        self.outbox = outbox
        self.camera_component = camera_component
        self.telemetry = telemetry
        self.segmenter = segmenter
        self.counters = WriterCounters()
        self.last: LastKeyframe | None = None

    def _run(self) -> None:
        while True:
            kf = self.keyframes.get()
            if kf is END:
                return
            self.write(kf)

    def _reserve(self, item_id: str, frame: int) -> int | None:
        """The image index for the keyframe, or None (not announced) when the capture log fails."""
        from edge.mavlink.capture_log import CaptureLogError

        cam = self.camera_component
        if cam is None:
            return None
        try:
            return cam.reserve(item_id)
        except CaptureLogError as e:
            log.error("daemon: keyframe %d gets no image index (it is stored, not announced): %s", frame, e)
            return None

    def _announce(self, index: int | None, kf, item_id: str, stored: bool) -> None:
        from edge.mavlink.capture_log import CaptureLogError

        if index is None:
            return
        try:
            self.camera_component.image_captured(index, kf.t, kf.pose, stored=stored, item_id=item_id,
                                                 manual=kf.base_reason == "manual")
        except CaptureLogError as e:
            log.error("daemon: capture %d not announced: %s", index, e)

    def write(self, kf) -> None:
        from edge.outbox import OutboxError

        self.counters.selected += 1
        item_id = uuid.uuid4().hex
        index = self._reserve(item_id, kf.frame)
        meta = keyframe_meta(kf, image_index=index, segmenter=self.segmenter(), telemetry=self.telemetry)
        priority = keyframe_priority(kf)
        try:
            res = self.outbox.enqueue(kf.image, meta, priority, item_id=item_id)
        except (OutboxError, ValueError) as e:
            self.counters.store_failed += 1
            log.error("daemon: keyframe %d not stored: %s", kf.frame, e)
            self._announce(index, kf, item_id, stored=False)
            return
        except Exception as e:  # a bug must not stop the writer: the selector would block on a full queue
            self.counters.store_failed += 1
            log.exception("daemon: keyframe %d not stored: %s: %s", kf.frame, type(e).__name__, e)
            self._announce(index, kf, item_id, stored=False)
            return
        if res.stored:
            self.counters.stored += 1
        self._announce(index, kf, item_id, stored=res.stored)
        self.last = LastKeyframe(frame=kf.frame, id=res.id, score=round(float(priority), 4), pose=kf.pose is not None,
                                 image_index=index, source_frame=kf.source_frame)
        log.info("daemon: keyframe frame %d (%s, score %.3f) → outbox %s%s", kf.frame, kf.base_reason,
                 priority, res.id, "" if kf.pose is not None else " (no pose)")
