"""The daemon as a MAVLink camera (Camera Protocol v2), as a ground station sees it.

Sent from our component (``[mavlink] component_id``, default MAV_COMP_ID_CAMERA = 100):

* HEARTBEAT (MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID) at ``heartbeat_hz``, only while ``healthy()``
  says the pipeline is alive (no heartbeat from a thread that does not know the component's
  state: the rule the systemd watchdog follows too).
* CAMERA_IMAGE_CAPTURED for every selected keyframe, CAMERA_INFORMATION and CAMERA_CAPTURE_STATUS
  on request. docs/daemon.md lists the commands answered.

One clock: every ``time_boot_ms`` we send is the vehicle's boot clock, the autopilot's, as the
telemetry's TIMESYNC estimate maps it (0 until the autopilot has been heard). The camera is a
component of the vehicle's system, and its captures then line up with the autopilot's own
messages in the flight log; the daemon's uptime would restart with every daemon restart.

Nothing announced is lost:

* every capture gets the next index from the :class:`~edge.mavlink.capture_log.CaptureLog` on
  disk, so indexes and ``image_count`` survive restarts and any capture can be re-requested;
* a capture is announced once its pose and clock are known (the pose interpolated between
  samples on both sides of the frame's time), or after ``pose_wait_s`` with what is known then:
  position unknown is lat/lon INT32_MAX and ``#position=unknown`` on the URL, never 0, 0;
  ``time_utc`` is the autopilot's GPS time, 0 (the protocol's "unknown") without one;
* announcements wait until a ground station has been heard (its HEARTBEAT, or a command to us)
  and has had our own HEARTBEAT, and resume, from the first one it missed, when it comes back
  after ``_GCS_TIMEOUT_S`` of silence; re-sent ranges and held announcements are paced at
  ``resend_hz`` so a radio link is not flooded.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

from ..token_bucket import TokenBucket
from ..worker import Worker
from .capture_log import UNKNOWN_POSITION, Capture, CaptureLog, CaptureLogError
from .capture_trigger import CaptureTrigger
from .link import MavlinkLink, mavlink
from .telemetry import Telemetry

__all__ = ["CameraComponent", "Capture", "quat_multiply"]

log = logging.getLogger("edge.mavlink")

_GCS_TIMEOUT_S = 5.0   # a ground station silent this long is gone (they send HEARTBEAT at 1 Hz)
_TICK_S = 0.02
_STOP_DRAIN_S = 1.5    # at stop: time for the last captures to get their pose and go out


def quat_multiply(a, b) -> tuple[float, float, float, float]:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions: rotation b, then a (body → world)."""
    aw, ax, ay, az = (float(v) for v in a)
    bw, bx, by, bz = (float(v) for v in b)
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _text(s: str, n: int) -> bytes:
    return s.encode("utf-8")[:n]


def _chars(s: str, n: int) -> list[int]:
    b = s.encode("ascii", "replace")[:n]
    return list(b) + [0] * (n - len(b))


@dataclass
class _Pending:
    """A capture stored in the outbox, waiting for its pose and clock before it is final."""

    index: int
    t: float
    pose: object
    stored: bool
    item_id: str
    since: float


class CameraComponent(Worker):
    """``pose_at(t)``: the vehicle pose at monotonic time ``t`` (the pose buffer), consulted when a
    capture is finalised; without it the pose given to :meth:`image_captured` is used.
    ``request_capture()``: the operator's trigger (IMAGE_START_CAPTURE); True when taken, False
    when no frames flow. Without it the camera neither advertises nor accepts image capture.
    ``file_url(item_id, index)``: where the image can be fetched. ``capacity_mib()``: storage left."""

    thread_name = "mavlink-camera"
    stop_timeout_s = _STOP_DRAIN_S + 1.0

    def __init__(
        self,
        link: MavlinkLink,
        telemetry: Telemetry | None = None,
        *,
        capture_log: CaptureLog | None = None,
        healthy: Callable[[], bool] = lambda: True,
        heartbeat_hz: float = 1.0,
        vendor: str = "MiniNet Edge",
        model: str = "edge-daemon",
        resolution: tuple[int, int] = (0, 0),
        mount_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
        pose_at: Callable[[float], object] | None = None,
        request_capture: Callable[[], bool] | None = None,
        file_url: Callable[[str, int], str] = lambda item_id, index: "",
        capacity_mib: Callable[[], float] = lambda: float("nan"),
        pose_wait_s: float = 3.0,
        resend_hz: float = 20.0,
    ):
        self.link = link
        self.telemetry = telemetry
        self.log = capture_log if capture_log is not None else CaptureLog(":memory:", file_url)
        self.healthy = healthy
        self.heartbeat_period = 1.0 / heartbeat_hz if heartbeat_hz > 0 else 0.0
        self.vendor, self.model = vendor, model
        self.resolution = resolution
        self.mount_q = tuple(float(v) for v in mount_q)  # camera frame relative to the vehicle body
        self.pose_at = pose_at
        self.trigger = CaptureTrigger(request_capture, link.source_component) if request_capture else None
        self.file_url = file_url
        self.capacity_mib = capacity_mib
        self.pose_wait_s = pose_wait_s
        self.sent_captures = 0      # first announcements
        self.resent_captures = 0    # answers to MAV_CMD_REQUEST_MESSAGE(263)
        self.heartbeats = 0
        self._pending: deque[_Pending] = deque()
        self._ranges: deque[list[int]] = deque()   # [next, last] index ranges asked for
        self._lock = threading.Lock()
        self._gcs_heard: dict[tuple[int, int], float] = {}
        self._greeted = False        # our HEARTBEAT went out since a ground station (re)appeared
        self._cursor = -1            # last index announced in this run
        self._bucket = TokenBucket(max(resend_hz, 0.1), max(1.0, resend_hz))
        self._log_error_at = -1e9
        Worker.__init__(self)
        self._boot = time.monotonic()
        link.add_handler("COMMAND_LONG", self._on_command)
        link.add_handler("HEARTBEAT", self._on_heartbeat)

    # -- the thread --------------------------------------------------------------------------

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeat_period and now >= next_hb:
                next_hb = now + self.heartbeat_period
                if self.healthy():
                    ok = self.link.send(lambda mav: mav.heartbeat_send(
                        mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
                    self.heartbeats += ok
                    self._greeted = self._greeted or (ok and self.gcs_present(now))
            if self.trigger is not None:
                self.trigger.service(now)
            self._step(now)
            self._stop.wait(_TICK_S)
        # Stopping: the last captures get a moment for their pose, then are final (and announced
        # if a ground station listens); whatever is left waits in the log for the next run.
        end = time.monotonic() + _STOP_DRAIN_S
        while self._pending and time.monotonic() < end:
            self._step(time.monotonic())
            time.sleep(_TICK_S)
        self._step(time.monotonic(), force=True)

    def _step(self, now: float, force: bool = False) -> None:
        try:
            self._finalise_ready(now, force)
            self._send_due(now)
        except CaptureLogError as e:  # a failing disk: retried every tick, logged every 10 s
            if now - self._log_error_at >= 10.0:
                self._log_error_at = now
                log.error("mavlink: %s; captures wait until it can be written", e)

    # -- captures ----------------------------------------------------------------------------

    def reserve(self, item_id: str) -> int:
        """The image index for the keyframe about to be stored as outbox item ``item_id``
        (durable on return; raises CaptureLogError)."""
        return self.log.reserve(item_id)

    def image_captured(self, index: int, t: float, pose=None, *, stored: bool = True, item_id: str = "",
                       manual: bool = False) -> None:
        """Capture ``index`` (from :meth:`reserve`) was taken at monotonic time ``t``; ``stored``:
        whether the outbox kept it. It is announced once final (see the module doc).

        ``pose`` is anything with ``lat``, ``lon`` (deg), ``alt`` (m MSL), ``relative_alt`` (m),
        ``q`` (w, x, y, z; vehicle attitude) and ``extrapolated`` attributes, or None. The
        quaternion sent is the camera's: the vehicle attitude composed with ``mount_q``."""
        if manual and self.trigger is not None:
            self.trigger.delivered()
        # Queued first: the indexes stay in order even when the log cannot be written just now.
        self._pending.append(_Pending(index, t, pose, stored, item_id, time.monotonic()))
        self.log.mark_stored(index, stored)

    def _finalise_ready(self, now: float, force: bool) -> None:
        while self._pending:
            p = self._pending[0]
            cap = self._resolve(p, force or now - p.since >= self.pose_wait_s)
            if cap is None:
                return
            self.log.finalise(cap)
            self._pending.popleft()

    def _resolve(self, p: _Pending, timed_out: bool) -> Capture | None:
        """The capture as announced; None while its pose or clock may still come."""
        tel = self.telemetry
        pose = self.pose_at(p.t) if self.pose_at is not None else p.pose
        pose_known = pose is not None and not getattr(pose, "extrapolated", False)
        clock_known = tel is None or tel.clock_source != "none"
        if p.stored and not (pose_known and clock_known) and not timed_out:
            return None
        lat = lon = UNKNOWN_POSITION
        alt = rel = 0
        q = (float("nan"),) * 4
        if pose_known and getattr(pose, "lat", None) is not None:
            lat, lon = int(round(pose.lat * 1e7)), int(round(pose.lon * 1e7))
            alt = int(round(pose.alt * 1000)) if getattr(pose, "alt", None) is not None else 0
            rel = int(round(pose.relative_alt * 1000)) if getattr(pose, "relative_alt", None) is not None else 0
        if pose_known and getattr(pose, "q", None) is not None:
            q = quat_multiply(pose.q, self.mount_q)  # vehicle attitude, then the camera's mounting
        url = ""
        if p.stored:
            url = self.file_url(p.item_id, p.index)
            if lat == UNKNOWN_POSITION:
                url += "#position=unknown"  # a fragment: the same resource is fetched
        if tel is not None:
            utc = tel.gps_utc_us_at(p.t) or 0
        else:
            utc = int((time.time() - (time.monotonic() - p.t)) * 1e6)
        return Capture(self._boot_ms(p.t), utc, lat, lon, alt, rel, q, p.index, url, p.stored, p.item_id)

    def _boot_ms(self, t: float) -> int:
        if self.telemetry is not None:
            return self.telemetry.monotonic_to_boot_ms(t)
        return int((t - self._boot) * 1000) & 0xFFFFFFFF  # no autopilot at all: our own start

    # -- ground stations and sending ---------------------------------------------------------

    def gcs_present(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return any(now - t <= _GCS_TIMEOUT_S for t in self._gcs_heard.values())

    def _heard_gcs(self, key: tuple[int, int], t_rx: float, greeted: bool = False) -> None:
        if not self.gcs_present(t_rx):
            self._greeted = greeted or not self.heartbeat_period  # (re)appeared: our heartbeat first
            with self._lock:
                self._cursor = -1  # announce from the first capture it has not had
        self._gcs_heard[key] = t_rx

    def _on_heartbeat(self, msg, t_rx: float) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self._heard_gcs((msg.get_srcSystem(), msg.get_srcComponent()), t_rx)

    def _send_due(self, now: float) -> None:
        if not (self.gcs_present(now) and self._greeted):
            return
        while self._bucket.wait_time(now, need=1.0) == 0.0:
            if not (self._announce_next() or self._resend_next()):
                return
            self._bucket.consume(1.0, now)

    def _announce_next(self) -> bool:
        """Send the oldest final capture not announced yet; False when there is none."""
        with self._lock:
            cursor = self._cursor
        count = self.log.image_count  # read first: what becomes final meanwhile has a higher index
        batch = self.log.unannounced(after=cursor, limit=1)
        with self._lock:
            self._cursor = max(self._cursor, batch[0].image_index if batch else count - 1)
        if not batch:
            return False
        if self._send_capture(batch[0]):
            self.sent_captures += 1
            self.log.mark_announced([batch[0].image_index])
        return True

    def _resend_next(self) -> bool:
        """Send the next capture of the oldest requested range; False when none is asked for."""
        while True:
            with self._lock:
                if not self._ranges:
                    return False
                r = self._ranges[0]
                got = self.log.range(r[0], r[1], limit=1)
                if got:
                    r[0] = got[0].image_index + 1
                if not got or r[0] > r[1]:
                    self._ranges.popleft()
            if got:
                if self._send_capture(got[0]):
                    self.resent_captures += 1
                return True

    def _send_capture(self, c: Capture) -> bool:
        return self.link.send(lambda mav: mav.camera_image_captured_send(
            c.time_boot_ms, c.time_utc_us, 0, c.lat_e7, c.lon_e7, c.alt_mm, c.relative_alt_mm,
            list(c.q), c.image_index, 1 if c.ok else 0, _text(c.file_url, 205)))

    # -- commands ----------------------------------------------------------------------------

    def _ack(self, msg, result: int) -> None:
        cmd, sysid, compid = msg.command, msg.get_srcSystem(), msg.get_srcComponent()
        self.link.send(lambda mav: mav.command_ack_send(cmd, result, 0, 0, sysid, compid))

    def _send_information(self) -> None:
        w, h = self.resolution
        boot_ms = self._boot_ms(time.monotonic())
        flags = mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE if self.trigger is not None else 0
        nan = float("nan")
        self.link.send(lambda mav: mav.camera_information_send(
            boot_ms, _chars(self.vendor, 32), _chars(self.model, 32), 0, nan, nan, nan, w, h, 0, flags, 0, b""))

    def image_status(self) -> int:
        """CAMERA_CAPTURE_STATUS.image_status: 0 idle, 1 capturing, 2 interval set, 3 both."""
        return self.trigger.image_status if self.trigger is not None else 0

    def _send_status(self) -> None:
        boot_ms = self._boot_ms(time.monotonic())
        period = self.trigger.image_interval if self.trigger is not None else 0.0
        status, count, room = self.image_status(), self.log.image_count, float(self.capacity_mib())
        self.link.send(lambda mav: mav.camera_capture_status_send(boot_ms, status, 0, period, 0, room, count))

    def _on_command(self, msg, t_rx: float) -> None:
        ours = self.link.source_component
        if msg.target_system not in (0, self.link.source_system) or msg.target_component not in (0, ours):
            return
        addressed = msg.target_component == ours
        tel = self.telemetry
        if addressed and not (tel is not None and tel.autopilot == (msg.get_srcSystem(), msg.get_srcComponent())):
            # Whoever commands the camera is a ground station that knows it (has had its heartbeat).
            self._heard_gcs((msg.get_srcSystem(), msg.get_srcComponent()), t_rx, greeted=True)
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            want = int(msg.param1) if math.isfinite(msg.param1) else -1
            if want == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self._send_information()
            elif want == mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS:
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self._send_status()
            elif want == mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
                self._ack(msg, self._request_range(msg.param2, msg.param3))
            elif addressed:
                self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
        elif cmd == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            self._send_information()
        elif cmd == mavlink.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            self._send_status()
        elif cmd == mavlink.MAV_CMD_IMAGE_START_CAPTURE and self.trigger is not None:
            result = self.trigger.start(msg.param1, msg.param2, msg.param3, msg.param4, addressed)
            if result is not None:
                self._ack(msg, result)
        elif cmd == mavlink.MAV_CMD_IMAGE_STOP_CAPTURE and self.trigger is not None:
            self.trigger.stop()
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
        elif addressed:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)

    def _request_range(self, p2: float, p3: float) -> int:
        """MAV_CMD_REQUEST_MESSAGE(263): param2 the first index (-1: all), param3 0 (just that one),
        -1 (to the last) or the last index. Queues the range; returns the ACK's result."""
        if not (math.isfinite(p2) and math.isfinite(p3)) or max(abs(p2), abs(p3)) >= 2**31:
            return mavlink.MAV_RESULT_DENIED  # image_index is an int32
        first, end = int(p2), int(p3)
        count = self.log.image_count
        if first == -1:
            first, last = 0, count - 1
        elif first < 0 or end < -1 or (end > 0 and end < first):
            return mavlink.MAV_RESULT_DENIED
        else:
            last = first if end == 0 else (count - 1 if end == -1 else end)
        if first >= count and p2 != -1:
            # Taken but not yet final (waiting for its pose) is worth a retry; beyond that, it never was.
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if first < self.log.next_index else mavlink.MAV_RESULT_DENIED
        if last >= first:
            with self._lock:
                self._ranges.append([first, min(last, count - 1)])
        return mavlink.MAV_RESULT_ACCEPTED
