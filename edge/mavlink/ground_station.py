"""A minimal ground station for the demo and the tests: it keeps saying HEARTBEAT (a udpin peer
such as the daemon answers only peers it has heard from) and records what one component sends."""

from __future__ import annotations

import time

from .link import mavlink, mavutil
from ..worker import Worker

__all__ = ["GroundStation"]


class GroundStation(Worker):
    thread_name = "ground-station"

    def __init__(self, target: str, component: int = mavlink.MAV_COMP_ID_CAMERA, hello_s: float = 0.2):
        Worker.__init__(self)
        self.component = component
        self.hello_s = hello_s
        self.conn = mavutil.mavlink_connection(target, source_system=255, source_component=190)
        self.received: list = []  # messages from ``component``, in arrival order

    def of_type(self, mtype: str) -> list:
        return [m for m in self.received if m.get_type() == mtype]

    def stop(self) -> None:
        super().stop()
        self.conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            t_end = time.monotonic() + self.hello_s
            while time.monotonic() < t_end and not self._stop.is_set():
                m = self.conn.recv_match(blocking=True, timeout=0.1)
                if m is not None and m.get_srcComponent() == self.component:
                    self.received.append(m)
