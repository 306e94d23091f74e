"""edge.mavlink over UDP loopback: a fake autopilot talks to the daemon's link and telemetry (the camera
component is tests/test_camera_protocol.py)."""

from __future__ import annotations

import math
import random
import socket
import threading
import time

import pytest

from edge.mavlink import MavlinkError, MavlinkLink, Telemetry, TimesyncFilter, mavlink, parse_connection
from edge.pose import quat_from_euler
from helpers import free_udp_port, poll
from pymavlink import mavutil

# The fake autopilot "booted" 5 s before this module was imported: its boot clock = monotonic − this.
BOOT_OFFSET_NS = time.monotonic_ns() - 5_000_000_000




class FakeAutopilot(threading.Thread):
    """sysid 1 / compid 1: HEARTBEAT 5 Hz, ATTITUDE_QUATERNION 50 Hz, GLOBAL_POSITION_INT 10 Hz;
    answers TIMESYNC from a boot clock = monotonic − BOOT_OFFSET; ACKs SET_MESSAGE_INTERVAL."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.stop_event = threading.Event()
        self.intervals: list[tuple[int, float]] = []

    def boot_ns(self) -> int:
        return time.monotonic_ns() - BOOT_OFFSET_NS

    def run(self):
        mav = self.conn.mav
        k = 0
        next_tick = time.monotonic()
        while not self.stop_event.is_set():
            if time.monotonic() >= next_tick:  # 50 Hz telemetry
                next_tick += 0.02
                boot_ms = self.boot_ns() // 1_000_000
                if k % 10 == 0:
                    mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
                q = quat_from_euler(0.0, 0.0, 0.01 * k)
                mav.attitude_quaternion_send(boot_ms, *q, 0, 0, 0)
                if k % 5 == 0:
                    mav.global_position_int_send(boot_ms, int(-35.36e7), int(149.16e7), 584_000, 20_000, 0, 0, 0, 0)
                    mav.local_position_ned_send(boot_ms, 1.5, -2.0, -20.0, 0, 0, 0)
                k += 1
            # Answer promptly (like a real autopilot's fast loop): an answer held back makes the
            # round trip asymmetric, which no TIMESYNC filter can see.
            while (m := self.conn.recv_msg()) is not None:
                t = m.get_type()
                if t == "TIMESYNC" and m.tc1 == 0:
                    mav.timesync_send(self.boot_ns(), m.ts1)
                elif t == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.intervals.append((int(m.param1), m.param2))
                    mav.command_ack_send(m.command, mavlink.MAV_RESULT_ACCEPTED)
            self.conn.select(0.002)

    def stop(self):
        self.stop_event.set()
        self.join(2)
        self.conn.close()




def test_parse_connection():
    assert parse_connection("udpin:0.0.0.0:14550").device() == "udpin:0.0.0.0:14550"
    assert parse_connection("tcp:127.0.0.1:5760").kind == "tcp"
    ep = parse_connection("serial:/dev/ttyAMA0:921600")
    assert (ep.kind, ep.address, ep.baud) == ("serial", "/dev/ttyAMA0", 921600)
    assert parse_connection("/dev/ttyACM0", baud=115200).baud == 115200
    for bad in ("udpin:0.0.0.0", "udp4:1.2.3.4:5", "udpin:host:99999", "ttyACM0", "serial:/dev/x:fast"):
        with pytest.raises(MavlinkError):
            parse_connection(bad)


def test_missing_serial_device_is_a_clear_error():
    with pytest.raises(MavlinkError, match="/dev/ttyNOPE0 does not exist"):
        MavlinkLink("serial:/dev/ttyNOPE0:57600").open()


def test_quat_from_euler_matches_known_rotation():
    w, x, y, z = quat_from_euler(0.0, 0.0, math.pi / 2)  # yaw 90°
    assert w == pytest.approx(math.cos(math.pi / 4)) and z == pytest.approx(math.sin(math.pi / 4))
    assert x == pytest.approx(0) and y == pytest.approx(0)


def test_timesync_filter_tracks_offset_rejects_outliers_and_resets():
    f = TimesyncFilter(min_samples=3, convergence_window=50)
    offset = 5_000_000_000  # local − remote
    rng = random.Random(1)
    now = 10_000_000_000
    for _ in range(120):
        rtt = rng.randint(500_000, 2_000_000)
        ts1 = now
        now += rtt
        tc1 = ts1 + rtt // 2 - offset  # symmetric path
        f.update(ts1, tc1, now)
        now += 10_000_000
    assert f.converged
    assert abs(f.offset_ns - offset) < 200_000
    # A slow round trip is rejected.
    assert not f.update(now, now - offset, now + 50_000_000)
    # A jump of the remote clock: rejected until more than 10 in a row, then the filter restarts.
    jumped = [f.update(now + i, now + i - offset - 1_000_000_000 + 500_000, now + i + 1_000_000) for i in range(11)]
    assert not any(jumped) and f.resets == 1 and f.samples == 0


def test_autopilot_telemetry_timesync_rates_and_loss(udpin_link):
    tel = Telemetry(udpin_link, rates_hz={"ATTITUDE_QUATERNION": 50, "GLOBAL_POSITION_INT": 10},
                    timesync_hz=20, timeout_s=0.5)
    atts, poss, local = [], [], []
    tel.on_attitude.append(lambda t, q: atts.append((t, time.monotonic(), q)))
    tel.on_position.append(lambda t, *p: poss.append((t, p)))
    tel.on_local.append(lambda t, *p: local.append((t, p)))
    udpin_link.start()
    tel.start()
    ap = FakeAutopilot(udpin_link.port)
    ap.start()
    try:
        assert poll(lambda: tel.autopilot == (1, 1))
        assert poll(lambda: tel.timesync.usable, timeout=5)
        assert poll(lambda: len(ap.intervals) == 2 and all(tel.interval_acked.values()))
        assert sorted(ap.intervals) == [(31, 20000.0), (33, 100000.0)]
        assert tel.state() == "ok" and tel.clock_source == "timesync"
        # The offset found is the fake autopilot's real one, to well under a frame period.
        assert abs(tel.timesync.offset_ns - BOOT_OFFSET_NS) < 5_000_000  # loopback on a loaded 2-core CI box
        assert poll(lambda: len(atts) > 20 and len(poss) > 2)
        # Samples are stamped on our clock near their arrival, not at the raw boot time.
        late = [t_arr - t for t, t_arr, _ in atts[-10:]]
        assert all(-0.005 < d < 0.05 for d in late), late
        assert poss[-1][1][0] == pytest.approx(-35.36) and poss[-1][1][3] == pytest.approx(20.0)
        assert local and local[-1][1] == pytest.approx((1.5, -2.0, -20.0))
    finally:
        ap.stop()
    assert poll(lambda: tel.state() == "lost", timeout=3)
    tel.stop()


def test_garbage_bytes_never_crash_the_reader(udpin_link):
    seen = []
    udpin_link.add_handler("HEARTBEAT", lambda m, t: seen.append(m))
    udpin_link.add_handler("HEARTBEAT", lambda m, t: 1 / 0)  # a buggy handler must not stop dispatch either
    udpin_link.start()
    rng = random.Random(8)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(400):
        n = rng.randint(1, 600)
        data = bytes(rng.getrandbits(8) for _ in range(n))
        if i % 4 == 0:  # frames that look like MAVLink 1/2 starts with nonsense after them
            data = bytes([rng.choice((0xFD, 0xFE)), rng.randint(0, 255)]) + data
        s.sendto(data, ("127.0.0.1", udpin_link.port))
    time.sleep(0.5)
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udpin_link.port}", source_system=1, source_component=1)
    try:
        # The last garbage may look like the start of a long packet that swallows the next few
        # hundred bytes; a live autopilot keeps sending, so the parser resynchronises.
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            ap.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            time.sleep(0.05)
        assert seen
        assert udpin_link._thread.is_alive()
        assert udpin_link.stats.bad_data > 0
        assert udpin_link.stats.handler_errors >= 1
    finally:
        ap.close()
        s.close()


def _packed(mav, msg):
    msg.pack(mav)  # sets the header (source system/component) as on the wire
    return msg


def test_autopilot_reboot_resets_clock_and_rerequests_rates():
    port = free_udp_port()
    lk = MavlinkLink(f"udpin:127.0.0.1:{port}")  # not opened: messages are dispatched by hand
    tel = Telemetry(lk, rates_hz={"ATTITUDE": 10}, timesync_hz=0)
    sent = []
    lk.send = lambda fn: sent.append(fn) or True
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    lk.dispatch(_packed(ap, ap.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                0, 0, 4)), 100.0)
    assert tel.autopilot == (1, 1) and tel.interval_acked == {"ATTITUDE": None}
    stamps = []
    tel.on_attitude.append(lambda t, q: stamps.append(t))
    lk.dispatch(_packed(ap, ap.attitude_encode(50_000, 0, 0, 0, 0, 0, 0)), 100.0)
    lk.dispatch(_packed(ap, ap.attitude_encode(50_100, 0, 0, 0, 0, 0, 0)), 100.1)
    # Before TIMESYNC, boot time maps by the least-delayed arrival: 50.0 s boot ↔ 100.0 s here.
    assert stamps == [pytest.approx(100.0), pytest.approx(100.1)]
    tel._on_ack(type("Ack", (), {"command": mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 "result": mavlink.MAV_RESULT_ACCEPTED})(), 100.2)
    assert tel.interval_acked == {"ATTITUDE": True}
    lk.dispatch(_packed(ap, ap.attitude_encode(1_000, 0, 0, 0, 0, 0, 0)), 101.0)  # rebooted
    assert tel.reboots == 1 and tel.interval_acked == {"ATTITUDE": None}
    assert stamps[-1] == pytest.approx(101.0)  # mapped afresh, not 49 s in the past
    # A message from another component (a gimbal, the GCS) is not the autopilot's attitude.
    other = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
    lk.dispatch(_packed(other, other.attitude_encode(2_000, 0, 0, 0, 0, 0, 0)), 101.1)
    assert len(stamps) == 3
