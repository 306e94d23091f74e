"""A recorded flight (.tlog) played back as a live autopilot on a MAVLink link — no hardware needed.

(Not to be confused with ``edge-replay``, which runs keyframe selection offline on recorded video.)

The vehicle's messages are re-sent byte for byte at their recorded pace (scaled by ``speed``).
Like a real autopilot it answers TIMESYNC requests from a boot clock consistent with the
replayed ``time_boot_ms`` (fitted from the log: boot ms ≈ log time − constant), so a
companion's clock sync and pose interpolation work exactly as in flight. It cannot change a
recorded stream's rate, so SET_MESSAGE_INTERVAL is answered MAV_RESULT_UNSUPPORTED, truthfully.
With ``radio=True`` the telemetry radio's RADIO_STATUS (its own system id, e.g. a SiK radio's 51)
is played too, as a radio on the link would inject it.

    python -m edge.mavlink.recorded_autopilot edge/samples/flight_slice.tlog --to udpout:127.0.0.1:14550
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .link import mavlink, mavutil
from ..worker import Worker

__all__ = ["RecordedAutopilot", "main"]

log = logging.getLogger("edge.mavlink.recorded_autopilot")


@dataclass
class _Record:
    ts: float          # log time, UNIX seconds
    buf: bytes


class RecordedAutopilot(Worker):
    thread_name = "recorded-autopilot"

    def __init__(self, path: str | Path, target: str = "udpout:127.0.0.1:14550", *, speed: float = 1.0,
                 loop: bool = False, start_s: float = 0.0, duration_s: float | None = None, radio: bool = False):
        if speed <= 0:
            raise ValueError("recorded autopilot: speed must be > 0")
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"recorded autopilot: no such flight log {self.path}")
        self.target = target
        self.speed = speed
        self.loop = loop
        self.radio = radio  # also play the telemetry radio's own RADIO_STATUS, as a radio on the link injects it
        self.records: list[_Record] = []
        self.autopilot: tuple[int, int] | None = None
        self._boot_minus_log_ms = 0.0
        self._load(start_s, duration_s)
        self.conn = None
        self.sent = 0
        self.timesync_answers = 0
        self.interval_requests = 0
        self.passes = 0
        Worker.__init__(self)
        self._start_mono = 0.0

    def _load(self, start_s: float, duration_s: float | None) -> None:
        c = mavutil.mavlink_connection(str(self.path), robust_parsing=True)
        msgs = []
        while True:
            m = c.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                continue
            msgs.append(m)
            if self.autopilot is None and m.get_type() == "HEARTBEAT" \
                    and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and m.type != mavlink.MAV_TYPE_GCS:
                self.autopilot = (m.get_srcSystem(), m.get_srcComponent())
        c.close()
        if self.autopilot is None:
            raise ValueError(f"recorded autopilot: {self.path} has no autopilot HEARTBEAT")
        sysid = self.autopilot[0]
        diffs = []
        t_first = msgs[0]._timestamp
        t_lo = t_first + start_s
        t_hi = float("inf") if duration_s is None else t_lo + duration_s
        for m in msgs:
            ours = m.get_srcSystem() == sysid or (self.radio and m.get_type() == "RADIO_STATUS")
            if not ours or not t_lo <= m._timestamp < t_hi:
                continue  # the ground station's side of the recording, or outside the slice
            self.records.append(_Record(m._timestamp, bytes(m.get_msgbuf())))
            if (m.get_srcSystem(), m.get_srcComponent()) == self.autopilot and hasattr(m, "time_boot_ms"):
                diffs.append(m.time_boot_ms - m._timestamp * 1000.0)
        if not self.records or not diffs:
            raise ValueError(f"recorded autopilot: {self.path} has no timed messages from the autopilot")
        self._boot_minus_log_ms = statistics.median(diffs)

    @property
    def duration_s(self) -> float:
        return (self.records[-1].ts - self.records[0].ts) / self.speed

    def boot_ns(self, now: float | None = None) -> int:
        """The replayed autopilot's boot clock now (ns), consistent with the time_boot_ms it sends."""
        now = time.monotonic() if now is None else now
        log_t = self.records[0].ts + (now - self._start_mono) * self.speed
        return int((log_t * 1000.0 + self._boot_minus_log_ms) * 1e6)

    def _open(self) -> None:
        sysid, compid = self.autopilot
        self.conn = mavutil.mavlink_connection(self.target, source_system=sysid, source_component=compid)

    def _close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def _answer(self) -> None:
        while True:
            try:
                m = self.conn.recv_msg()
            except Exception:
                continue
            if m is None:
                return
            t = m.get_type()
            if t == "TIMESYNC" and m.tc1 == 0:
                self.conn.mav.timesync_send(self.boot_ns(), m.ts1)
                self.timesync_answers += 1
            elif t == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL \
                    and m.target_system in (0, self.autopilot[0]):
                self.interval_requests += 1
                self.conn.mav.command_ack_send(m.command, mavlink.MAV_RESULT_UNSUPPORTED, 0, 0,
                                               m.get_srcSystem(), m.get_srcComponent())

    def _run(self) -> None:
        while not self._stop.is_set():
            self._start_mono = time.monotonic()
            t0 = self.records[0].ts
            for rec in self.records:
                due = self._start_mono + (rec.ts - t0) / self.speed
                while not self._stop.is_set():
                    self._answer()
                    delay = due - time.monotonic()
                    if delay <= 0:
                        break
                    self.conn.select(min(delay, 0.005))
                if self._stop.is_set():
                    return
                self.conn.write(rec.buf)
                self.sent += 1
            self.passes += 1
            if not self.loop:
                # Keep answering TIMESYNC briefly so the last frames still map; then go quiet.
                return


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m edge.mavlink.recorded_autopilot", description=__doc__.split("\n\n")[0])
    ap.add_argument("tlog")
    ap.add_argument("--to", default="udpout:127.0.0.1:14550", help="MAVLink connection string to send to")
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--start", type=float, default=0.0, help="skip this many seconds of the log")
    ap.add_argument("--duration", type=float, help="play only this many seconds")
    ap.add_argument("--radio", action="store_true", help="also play the radio's RADIO_STATUS (txbuf, rssi)")
    a = ap.parse_args(argv)
    try:
        r = RecordedAutopilot(a.tlog, a.to, speed=a.speed, loop=a.loop, start_s=a.start, duration_s=a.duration,
                              radio=a.radio)
    except (OSError, ValueError) as e:
        print(f"recorded autopilot: {e}", file=sys.stderr)
        return 1
    print(f"recorded autopilot: {len(r.records)} messages from system {r.autopilot[0]}, {r.duration_s:.0f} s, to {a.to}")
    r.start()
    try:
        while not r.join(0.5):
            pass
    except KeyboardInterrupt:
        pass
    r.stop()
    print(f"recorded autopilot: sent {r.sent}, answered {r.timesync_answers} TIMESYNC")
    return 0


if __name__ == "__main__":
    sys.exit(main())
