"""Autopilot telemetry on a :class:`~edge.mavlink.link.MavlinkLink`: rates, clock, pose samples, loss.

* Finds the autopilot from its HEARTBEAT (autopilot != MAV_AUTOPILOT_INVALID) and asks it for the
  messages we need with MAV_CMD_SET_MESSAGE_INTERVAL, one at a time until each is ACKed (or
  given up after 3 tries: the autopilot then sends what it sends, and we use that).
* Maps ``time_boot_ms`` onto ``time.monotonic()``: by the TIMESYNC filter
  (:class:`~edge.mavlink.timesync.TimesyncFilter`) once it is usable, before that by the lower
  envelope of (arrival − boot time), i.e. the least-delayed message seen recently. We also
  answer the autopilot's own TIMESYNC requests, as MAVROS does. An autopilot reboot
  (``time_boot_ms`` going back) resets both.
* Emits attitude (quaternion w,x,y,z; from ATTITUDE_QUATERNION, or ATTITUDE when the former
  never came), position (GLOBAL_POSITION_INT) and local NED position (LOCAL_POSITION_NED, what
  a GPS-less indoor flight has) samples, stamped on our monotonic clock, to the callbacks the
  daemon attaches (the pose ring buffer).
* ``state()`` is "waiting" (never heard the autopilot), "ok", or "lost" (silent for
  ``timeout_s``); selection carries on without poses while it is lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable

from ..pose import quat_from_euler
from .link import MavlinkLink, mavlink
from .timesync import TimesyncFilter
from ..worker import Worker

__all__ = ["Telemetry", "DEFAULT_RATES_HZ"]

log = logging.getLogger("edge.mavlink")

DEFAULT_RATES_HZ = {"ATTITUDE_QUATERNION": 50.0, "GLOBAL_POSITION_INT": 20.0, "LOCAL_POSITION_NED": 20.0,
                    "SYSTEM_TIME": 1.0}
_BOOT_JUMP_BACK_MS = 1000
_ENVELOPE_LEN = 200
_INTERVAL_TRIES = 3
_INTERVAL_RETRY_S = 1.0


class Telemetry(Worker):
    thread_name = "mavlink-telemetry"

    def __init__(
        self,
        link: MavlinkLink,
        *,
        rates_hz: dict[str, float] | None = None,
        timesync_hz: float = 2.0,
        timeout_s: float = 2.0,
        timesync: TimesyncFilter | None = None,
    ):
        self.link = link
        self.rates_hz = dict(DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
        for name in self.rates_hz:
            if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
                raise ValueError(f"mavlink: unknown message {name!r} in the requested rates")
        self.timesync_period = 1.0 / timesync_hz if timesync_hz > 0 else 0.0
        self.timeout_s = timeout_s
        self.timesync = timesync or TimesyncFilter()
        self.autopilot: tuple[int, int] | None = None
        self.last_rx = 0.0                         # monotonic time of the last autopilot message
        self.on_attitude: list[Callable[[float, tuple], None]] = []
        self.on_position: list[Callable[[float, float, float, float, float], None]] = []
        self.on_local: list[Callable[[float, float, float, float], None]] = []
        self.interval_acked: dict[str, bool | None] = {}   # True acked, False gave up, None pending
        self._pending_intervals: deque[str] = deque()
        self._interval_tries = 0
        self._interval_sent_at = 0.0
        self._last_boot_ms: int | None = None
        self._envelope: deque[int] = deque(maxlen=_ENVELOPE_LEN)
        self._utc_minus_boot_us: int | None = None
        self._sent_ts1: deque[int] = deque(maxlen=32)
        self._have_attitude_q = False
        self._lock = threading.Lock()
        Worker.__init__(self)
        self.reboots = 0
        for mtype, fn in (("HEARTBEAT", self._on_heartbeat), ("TIMESYNC", self._on_timesync),
                          ("COMMAND_ACK", self._on_ack), ("ATTITUDE_QUATERNION", self._on_att_q),
                          ("ATTITUDE", self._on_att), ("GLOBAL_POSITION_INT", self._on_gpi), ("LOCAL_POSITION_NED", self._on_local),
                          ("SYSTEM_TIME", self._on_system_time), ("*", self._on_any)):
            link.add_handler(mtype, fn)

    # -- lifecycle ---------------------------------------------------------------------------

    def _run(self) -> None:
        next_sync = 0.0
        while not self._stop.wait(0.05):
            now = time.monotonic()
            if self.timesync_period and self.autopilot is not None and now >= next_sync:
                next_sync = now + self.timesync_period
                ts1 = time.monotonic_ns()
                self._sent_ts1.append(ts1)
                self.link.send(lambda mav: mav.timesync_send(0, ts1))
            self._service_intervals(now)

    # -- state -------------------------------------------------------------------------------

    def age(self, now: float | None = None) -> float | None:
        """Seconds since the autopilot was last heard; None if never."""
        if not self.last_rx:
            return None
        return (time.monotonic() if now is None else now) - self.last_rx

    def state(self, now: float | None = None) -> str:
        age = self.age(now)
        if age is None:
            return "waiting"
        return "ok" if age <= self.timeout_s else "lost"

    # -- clock mapping -----------------------------------------------------------------------

    def boot_ms_to_monotonic(self, time_boot_ms: int) -> float | None:
        """Autopilot boot time → our time.monotonic() seconds (None before any estimate)."""
        t = self.timesync.remote_to_local_ns(int(time_boot_ms) * 1_000_000)
        if t is None:
            with self._lock:
                if not self._envelope:
                    return None
                t = int(time_boot_ms) * 1_000_000 + min(self._envelope)
        return t / 1e9

    def monotonic_to_boot_ms(self, t: float) -> int:
        ns = self.timesync.local_to_remote_ns(int(t * 1e9))
        if ns is None:
            with self._lock:
                if not self._envelope:
                    return 0
                ns = int(t * 1e9) - min(self._envelope)
        return max(0, ns // 1_000_000) & 0xFFFFFFFF

    def gps_utc_us_at(self, t: float) -> int | None:
        """UNIX µs at monotonic ``t`` by the autopilot's GPS time (SYSTEM_TIME); None without one."""
        if self._utc_minus_boot_us is None:
            return None
        boot_ms = self.monotonic_to_boot_ms(t)
        return boot_ms * 1000 + self._utc_minus_boot_us if boot_ms else None

    def utc_us_at(self, t: float) -> int:
        """UNIX µs at monotonic ``t``: autopilot SYSTEM_TIME if it has GPS time, else our wall clock."""
        gps = self.gps_utc_us_at(t)
        return gps if gps is not None else int((time.time() - (time.monotonic() - t)) * 1e6)

    @property
    def clock_source(self) -> str:
        if self.timesync.usable:
            return "timesync"
        return "arrival" if self._envelope else "none"

    def _note_boot_time(self, time_boot_ms: int, t_rx: float) -> None:
        last = self._last_boot_ms
        if last is not None and time_boot_ms + _BOOT_JUMP_BACK_MS < last:
            self.reboots += 1
            log.warning("mavlink: autopilot boot time went back (%d → %d ms): reboot; resetting clock sync",
                        last, time_boot_ms)
            self.timesync.reset()
            with self._lock:
                self._envelope.clear()
            self._request_intervals()
        self._last_boot_ms = time_boot_ms
        with self._lock:
            self._envelope.append(int(t_rx * 1e9) - int(time_boot_ms) * 1_000_000)

    # -- handlers ----------------------------------------------------------------------------

    def _from_autopilot(self, msg) -> bool:
        return self.autopilot is not None and msg.get_srcSystem() == self.autopilot[0] \
            and msg.get_srcComponent() == self.autopilot[1]

    def _on_any(self, msg, t_rx: float) -> None:
        if self._from_autopilot(msg):
            self.last_rx = t_rx

    def _on_heartbeat(self, msg, t_rx: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type == mavlink.MAV_TYPE_GCS:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.autopilot != src:
            log.info("mavlink: autopilot is system %d component %d (type %d)", src[0], src[1], msg.type)
            self.autopilot = src
            self.last_rx = t_rx
            self._request_intervals()

    def _request_intervals(self) -> None:
        self._pending_intervals = deque(self.rates_hz)
        self.interval_acked = {name: None for name in self.rates_hz}
        self._interval_tries = 0
        self._interval_sent_at = 0.0

    def _service_intervals(self, now: float) -> None:
        if not self._pending_intervals or self.autopilot is None:
            return
        if self._interval_sent_at and now - self._interval_sent_at < _INTERVAL_RETRY_S:
            return
        name = self._pending_intervals[0]
        if self._interval_tries >= _INTERVAL_TRIES:
            log.warning("mavlink: autopilot did not ACK SET_MESSAGE_INTERVAL for %s; using its own rate", name)
            self.interval_acked[name] = False
            self._pending_intervals.popleft()
            self._interval_tries = 0
            self._interval_sent_at = 0.0
            return
        hz = self.rates_hz[name]
        interval_us = int(1e6 / hz) if hz > 0 else -1
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
        sysid, compid = self.autopilot
        self.link.send(lambda mav: mav.command_long_send(
            sysid, compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0))
        self._interval_tries += 1
        self._interval_sent_at = now

    def _on_ack(self, msg, t_rx: float) -> None:
        if msg.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL or not self._pending_intervals:
            return
        name = self._pending_intervals.popleft()
        ok = msg.result == mavlink.MAV_RESULT_ACCEPTED
        self.interval_acked[name] = ok
        if not ok:
            log.warning("mavlink: autopilot refused a %g Hz rate for %s (result %d)",
                        self.rates_hz[name], name, msg.result)
        self._interval_tries = 0
        self._interval_sent_at = 0.0

    def _on_timesync(self, msg, t_rx: float) -> None:
        now_ns = time.monotonic_ns()
        if msg.tc1 == 0:
            # A request from the other side: answer with our clock (MAVROS does the same).
            ts1 = msg.ts1
            self.link.send(lambda mav: mav.timesync_send(now_ns, ts1))
            return
        if msg.ts1 in self._sent_ts1 and self._from_autopilot(msg):
            self.timesync.update(msg.ts1, msg.tc1, now_ns)

    def _on_att_q(self, msg, t_rx: float) -> None:
        if not self._from_autopilot(msg):
            return
        self._have_attitude_q = True
        self._emit_attitude(msg.time_boot_ms, t_rx, (msg.q1, msg.q2, msg.q3, msg.q4))

    def _on_att(self, msg, t_rx: float) -> None:
        if not self._from_autopilot(msg) or self._have_attitude_q:
            return
        self._emit_attitude(msg.time_boot_ms, t_rx, tuple(quat_from_euler(msg.roll, msg.pitch, msg.yaw)))

    def _emit_attitude(self, boot_ms: int, t_rx: float, q: tuple) -> None:
        self._note_boot_time(boot_ms, t_rx)
        t = self.boot_ms_to_monotonic(boot_ms)
        for fn in self.on_attitude:
            fn(t, q)

    def _on_gpi(self, msg, t_rx: float) -> None:
        if not self._from_autopilot(msg):
            return
        self._note_boot_time(msg.time_boot_ms, t_rx)
        t = self.boot_ms_to_monotonic(msg.time_boot_ms)
        for fn in self.on_position:
            fn(t, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, msg.relative_alt / 1000.0)

    def _on_local(self, msg, t_rx: float) -> None:
        if not self._from_autopilot(msg):
            return
        self._note_boot_time(msg.time_boot_ms, t_rx)
        t = self.boot_ms_to_monotonic(msg.time_boot_ms)
        for fn in self.on_local:
            fn(t, msg.x, msg.y, msg.z)

    def _on_system_time(self, msg, t_rx: float) -> None:
        if not self._from_autopilot(msg):
            return
        # MAVROS's sanity bound: before GPS time the autopilot reports a near-zero UNIX time.
        if msg.time_unix_usec > 1234567890 * 1_000_000:
            self._utc_minus_boot_us = msg.time_unix_usec - msg.time_boot_ms * 1000
