"""The daemon as a MAVLink camera (camera protocol v2), so a ground station sees geotagged captures.

* HEARTBEAT at ``heartbeat_hz`` with MAV_TYPE_CAMERA / MAV_AUTOPILOT_INVALID from our component id
  (default MAV_COMP_ID_CAMERA = 100) — but only while ``healthy()`` says the pipeline is alive:
  the MAVLink heartbeat rule is "no heartbeat from a thread that does not know the component's
  state", the same rule the systemd watchdog follows.
* Answers MAV_CMD_REQUEST_MESSAGE for CAMERA_INFORMATION (259) and for CAMERA_IMAGE_CAPTURED (263)
  by ``image_index`` (param2), so a ground station can recover captures it missed during a link
  outage; MAV_CMD_REQUEST_CAMERA_INFORMATION (521, the older form) too. Other commands addressed
  to us get MAV_RESULT_UNSUPPORTED, so the sender does not wait for a timeout.
* :meth:`image_captured` sends CAMERA_IMAGE_CAPTURED for a selected keyframe: time (boot ms and
  UTC), lat/lon/alt, camera quaternion, a monotonically increasing index and a file URL.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

from .link import MavlinkLink, mavlink
from .telemetry import Telemetry
from ..worker import Worker

__all__ = ["CameraComponent", "Capture", "quat_multiply"]

log = logging.getLogger("edge.mavlink")

_KEEP_CAPTURES = 1000   # re-requestable history (about 40 kB)


@dataclass
class Capture:
    time_boot_ms: int
    time_utc_us: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    relative_alt_mm: int
    q: tuple[float, float, float, float]
    image_index: int
    file_url: str
    ok: bool = True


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


class CameraComponent(Worker):
    thread_name = "mavlink-camera"

    def __init__(
        self,
        link: MavlinkLink,
        telemetry: Telemetry | None = None,
        *,
        healthy: Callable[[], bool] = lambda: True,
        heartbeat_hz: float = 1.0,
        next_index: int = 0,
        vendor: str = "MiniNet Edge",
        model: str = "edge-daemon",
        resolution: tuple[int, int] = (0, 0),
        mount_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    ):
        self.link = link
        self.telemetry = telemetry
        self.healthy = healthy
        self.heartbeat_period = 1.0 / heartbeat_hz if heartbeat_hz > 0 else 0.0
        self.next_index = next_index
        self.vendor, self.model = vendor, model
        self.resolution = resolution
        self.mount_q = tuple(float(v) for v in mount_q)  # camera frame relative to the vehicle body
        self.sent_captures = 0
        self.heartbeats = 0
        self._history: OrderedDict[int, Capture] = OrderedDict()
        self._lock = threading.Lock()
        Worker.__init__(self)
        self._boot = time.monotonic()
        link.add_handler("COMMAND_LONG", self._on_command)

    def _run(self) -> None:
        if not self.heartbeat_period:
            return
        while not self._stop.is_set():
            if self.healthy():
                ok = self.link.send(lambda mav: mav.heartbeat_send(
                    mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
                self.heartbeats += ok
            self._stop.wait(self.heartbeat_period)

    # -- captures ----------------------------------------------------------------------------

    def image_captured(self, t: float, pose=None, *, file_url: str = "", ok: bool = True) -> Capture:
        """Announce a keyframe captured at monotonic time ``t``.

        ``pose`` is anything with ``lat``, ``lon`` (deg), ``alt`` (m MSL), ``relative_alt`` (m)
        and ``q`` (w, x, y, z; vehicle attitude) attributes, or None (then position is 0 and q
        is NaN, which the protocol reads as "unknown"). The quaternion sent is the camera's:
        the vehicle attitude composed with ``mount_q``.
        """
        tel = self.telemetry
        boot_ms = tel.monotonic_to_boot_ms(t) if tel else int((t - self._boot) * 1000) & 0xFFFFFFFF
        utc = tel.utc_us_at(t) if tel else int((time.time() - (time.monotonic() - t)) * 1e6)
        if pose is not None and getattr(pose, "lat", None) is not None:
            lat, lon = int(round(pose.lat * 1e7)), int(round(pose.lon * 1e7))
            alt = int(round(pose.alt * 1000)) if getattr(pose, "alt", None) is not None else 0
            rel = int(round(pose.relative_alt * 1000)) if getattr(pose, "relative_alt", None) is not None else 0
        else:
            lat = lon = alt = rel = 0
        if pose is not None and getattr(pose, "q", None) is not None:
            q = quat_multiply(pose.q, self.mount_q)  # vehicle attitude, then the camera's mounting
        else:
            q = (float("nan"),) * 4
        with self._lock:
            cap = Capture(boot_ms, utc, lat, lon, alt, rel, q, self.next_index, file_url, ok)
            self.next_index += 1
            self._history[cap.image_index] = cap
            while len(self._history) > _KEEP_CAPTURES:
                self._history.popitem(last=False)
        self._send_capture(cap)
        return cap

    def _send_capture(self, c: Capture) -> None:
        if self.link.send(lambda mav: mav.camera_image_captured_send(
                c.time_boot_ms, c.time_utc_us, 0, c.lat_e7, c.lon_e7, c.alt_mm, c.relative_alt_mm,
                list(c.q), c.image_index, 1 if c.ok else 0, _text(c.file_url, 205))):
            self.sent_captures += 1

    # -- commands ----------------------------------------------------------------------------

    def _ack(self, msg, result: int) -> None:
        cmd, sysid, compid = msg.command, msg.get_srcSystem(), msg.get_srcComponent()
        self.link.send(lambda mav: mav.command_ack_send(cmd, result, 0, 0, sysid, compid))

    def _send_information(self) -> None:
        w, h = self.resolution
        boot_ms = int((time.monotonic() - self._boot) * 1000)
        flags = mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE
        self.link.send(lambda mav: mav.camera_information_send(
            boot_ms, _chars(self.vendor, 32), _chars(self.model, 32), 0, 0.0, 0.0, 0.0, w, h, 0, flags, 0, b""))

    def _on_command(self, msg, t_rx: float) -> None:
        if msg.target_system not in (0, self.link.source_system) \
                or msg.target_component not in (0, self.link.source_component):
            return
        addressed = msg.target_component == self.link.source_component
        if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            want = int(msg.param1)
            if want == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self._send_information()
            elif want == mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
                with self._lock:
                    cap = self._history.get(int(msg.param2))
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED if cap else mavlink.MAV_RESULT_FAILED)
                if cap:
                    self._send_capture(cap)
            elif addressed:
                self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
        elif msg.command == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            self._send_information()
        elif addressed:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
