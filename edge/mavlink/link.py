"""One MAVLink connection with one reader thread that dispatches messages by type.

Connection strings (``parse_connection``):

==========================  =====================================================
``udpin:HOST:PORT``         listen (the autopilot / mavlink-router sends to us)
``udpout:HOST:PORT``        send to HOST:PORT (we speak first)
``tcp:HOST:PORT``           TCP client (e.g. SITL on 5760), reconnecting
``tcpin:HOST:PORT``         TCP server
``serial:/dev/ttyX[:BAUD]`` a UART / USB serial port; a bare ``/dev/ttyX`` works too
==========================  =====================================================

Robustness: pymavlink's parser runs with ``robust_parsing`` so garbage becomes ``BAD_DATA``
(counted, never dispatched); any exception from parsing or from a handler is caught, counted and
logged at most once every 10 s, so a noisy link or a bug in one handler cannot stop the reader.

Signing (MAVLink 2): ``MavlinkLink(..., on_open=[fn])`` calls each ``fn(connection)`` right after
the connection opens and before any byte is sent; that is where ``conn.setup_signing(key, ...)``
goes (see docs/daemon.md).
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable

# MAVLink 2 must be chosen before pymavlink builds its dialect: CAMERA_IMAGE_CAPTURED (263) and
# other ids > 255 do not exist in MAVLink 1.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from ..worker import Worker  # noqa: E402

__all__ = ["MavlinkLink", "MavlinkError", "parse_connection", "LinkStats", "mavlink"]

log = logging.getLogger("edge.mavlink")

DIALECT = "ardupilotmega"
if mavutil.mavlink is None or getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0" \
        or mavutil.current_dialect != DIALECT:
    mavutil.set_dialect(DIALECT)
mavlink = mavutil.mavlink

_HOSTPORT = re.compile(r"^(?P<host>[A-Za-z0-9_.\-]+|\[[0-9a-fA-F:]+\]):(?P<port>\d{1,5})$")


class MavlinkError(RuntimeError):
    """A MAVLink connection that cannot be opened, with a one-line reason."""


@dataclass(frozen=True)
class Endpoint:
    kind: str          # udpin | udpout | tcp | tcpin | serial
    address: str       # host:port, or a device path
    baud: int = 57600

    def device(self) -> str:
        return self.address if self.kind == "serial" else f"{self.kind}:{self.address}"


def parse_connection(conn: str, baud: int = 57600) -> Endpoint:
    """Validate a connection string; raises MavlinkError naming what is wrong."""
    s = conn.strip()
    if s.startswith("/dev/"):
        s = "serial:" + s
    kind, sep, rest = s.partition(":")
    if not sep:
        raise MavlinkError(f"mavlink: connection {conn!r} has no type; use udpin:HOST:PORT, udpout:HOST:PORT, "
                           "tcp:HOST:PORT, tcpin:HOST:PORT or serial:/dev/ttyX[:BAUD]")
    if kind == "serial":
        path, _, b = rest.partition(":")
        if b:
            if not b.isdigit():
                raise MavlinkError(f"mavlink: baud in {conn!r} is not a number")
            baud = int(b)
        if not path.startswith("/"):
            raise MavlinkError(f"mavlink: serial device in {conn!r} must be a path like /dev/ttyACM0")
        return Endpoint("serial", path, baud)
    if kind not in ("udpin", "udpout", "tcp", "tcpin"):
        raise MavlinkError(f"mavlink: unknown connection type {kind!r} in {conn!r}")
    m = _HOSTPORT.match(rest)
    if not m or not 0 < int(m["port"]) < 65536:
        raise MavlinkError(f"mavlink: {conn!r} is not {kind}:HOST:PORT")
    return Endpoint(kind, rest, baud)


@dataclass
class LinkStats:
    received: int = 0
    bad_data: int = 0
    errors: int = 0              # exceptions while reading (socket errors, parser errors)
    handler_errors: int = 0
    sent: int = 0
    send_errors: int = 0
    last_rx: float = 0.0         # time.monotonic() of the last good message, 0 = never
    by_type: dict = field(default_factory=lambda: defaultdict(int))


Handler = Callable[[object, float], None]   # (message, t_rx_monotonic)


class MavlinkLink(Worker):
    """One connection and its reader thread (edge.worker lifecycle)."""

    thread_name = "mavlink-reader"

    def __init__(
        self,
        connection: str,
        *,
        baud: int = 57600,
        source_system: int = 1,
        source_component: int = 100,
        on_open: list[Callable[[object], None]] | None = None,
    ):
        self.endpoint = parse_connection(connection, baud)
        self.source_system = source_system
        self.source_component = source_component
        self.on_open = list(on_open or [])
        self.conn = None
        self.stats = LinkStats()
        self._handlers: dict[str, list[Handler]] = defaultdict(list)
        self._send_lock = threading.Lock()
        Worker.__init__(self)
        self._last_log: dict[str, float] = {}

    # -- set-up ------------------------------------------------------------------------------

    def add_handler(self, msg_type: str, fn: Handler) -> None:
        """Call ``fn(msg, t_rx)`` for every message of ``msg_type`` ("*" = every message)."""
        self._handlers[msg_type].append(fn)

    def open(self) -> None:
        ep = self.endpoint
        if ep.kind == "serial" and not os.path.exists(ep.address):
            raise MavlinkError(f"mavlink: serial device {ep.address} does not exist")
        try:
            self.conn = mavutil.mavlink_connection(
                ep.device(), baud=ep.baud, source_system=self.source_system,
                source_component=self.source_component, autoreconnect=True,
                robust_parsing=True, dialect=DIALECT,
            )
        except Exception as e:  # pymavlink raises bare OSError/SerialException/socket errors
            raise MavlinkError(f"mavlink: cannot open {ep.device()}: {e}") from e
        for fn in self.on_open:
            fn(self.conn)

    def _open(self) -> None:
        if self.conn is None:
            self.open()

    def _close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass
            self.conn = None

    # -- sending -----------------------------------------------------------------------------

    def send(self, fn: Callable[[object], None]) -> bool:
        """Run ``fn(conn.mav)`` under the send lock (pymavlink's encoder is not thread-safe)."""
        conn = self.conn
        if conn is None:
            return False
        with self._send_lock:
            try:
                fn(conn.mav)
                self.stats.sent += 1
                return True
            except Exception as e:
                self.stats.send_errors += 1
                self._log_limited("send", f"mavlink: send failed: {e}")
                return False

    # -- reading -----------------------------------------------------------------------------

    def _log_limited(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -1e9) >= 10.0:
            self._last_log[key] = now
            log.warning(text)

    def _run(self) -> None:
        while not self._stop.is_set():
            conn = self.conn
            if conn is None:
                return
            try:
                msg = conn.recv_msg()
            except Exception as e:
                self.stats.errors += 1
                self._log_limited("recv", f"mavlink: read error ({type(e).__name__}: {e}); continuing")
                self._stop.wait(0.05)
                continue
            if msg is None:
                conn.select(0.05)
                continue
            self.dispatch(msg, time.monotonic())

    def dispatch(self, msg, t_rx: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or msg.get_msgId() < 0:
            self.stats.bad_data += 1
            return
        self.stats.received += 1
        self.stats.last_rx = t_rx
        self.stats.by_type[mtype] += 1
        for fn in (*self._handlers.get(mtype, ()), *self._handlers.get("*", ())):
            try:
                fn(msg, t_rx)
            except Exception as e:
                self.stats.handler_errors += 1
                self._log_limited(f"h:{mtype}", f"mavlink: handler for {mtype} failed: {type(e).__name__}: {e}")
