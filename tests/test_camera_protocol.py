"""The MAVLink camera (Camera Protocol v2) as a ground station sees it.

The ground station here is upstream pymavlink's ``mavutil`` (not the project's
edge/mavlink/ground_station.py): it sends HEARTBEAT as a GCS, records what component 100 sends
and sends commands. In-process tests drive ``CameraComponent`` over UDP loopback; the slow
tests run ``edge-daemon`` as a subprocess on the built-in sample video and flight log, with the
ground station started before the daemon, and (when installed) MAVProxy's camera module.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge.keyframes import KeyframeSelector, SelectorConfig
from edge.mavlink import CameraComponent, CaptureLog, CaptureLogError, mavlink
from edge.mavlink.camera_component import quat_multiply
from edge.mavlink.capture_log import UNKNOWN_POSITION, Capture
from edge.pose import quat_from_euler
from helpers import REPO, free_udp_port, make_red_text_model, pan, poll, texture
from pymavlink import mavutil

INT32_MAX = 2**31 - 1




class UpstreamGCS(threading.Thread):
    """A ground station made of upstream pymavlink only: HEARTBEAT (MAV_TYPE_GCS) every
    ``hello_s`` once started, and every message from ``component`` kept with its arrival time."""

    def __init__(self, port: int, component: int = 100, hello_s: float = 1.0):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.component = component
        self.hello_s = hello_s
        self.received: list[tuple[float, object]] = []   # (time.monotonic() at arrival, message)
        self.stop_event = threading.Event()
        self._send_lock = threading.Lock()

    def run(self):
        next_hello = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= next_hello:
                next_hello = now + self.hello_s
                with self._send_lock:
                    self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_srcComponent() == self.component:
                self.received.append((time.monotonic(), m))

    def command(self, cmd: int, *params: float, target: int = 100) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        with self._send_lock:
            self.conn.mav.command_long_send(1, target, cmd, 0, *p)

    def of_type(self, mtype: str) -> list:
        return [m for _, m in list(self.received) if m.get_type() == mtype]

    def acks(self, cmd: int) -> list[int]:
        return [m.result for m in self.of_type("COMMAND_ACK") if m.command == cmd]

    def captures(self) -> list:
        return self.of_type("CAMERA_IMAGE_CAPTURED")

    def close(self):
        self.stop_event.set()
        self.join(2)
        self.conn.close()


class P:
    """A pose as the pose buffer gives one."""

    def __init__(self, lat=-35.3627, lon=149.1654, alt=600.5, relative_alt=15.25, q=(1.0, 0.0, 0.0, 0.0),
                 extrapolated=False):
        self.lat, self.lon, self.alt, self.relative_alt, self.q = lat, lon, alt, relative_alt, q
        self.extrapolated = extrapolated




def _capture(cam: CameraComponent, pose=None, *, stored=True, t=None, manual=False) -> int:
    item = f"item{cam.log.next_index}"
    index = cam.reserve(item)
    cam.image_captured(index, time.monotonic() if t is None else t, pose, stored=stored, item_id=item, manual=manual)
    return index


# -- the capture log -----------------------------------------------------------------------------

def test_capture_log_keeps_indexes_across_restarts_and_finalises_what_a_crash_left(tmp_path):
    path = tmp_path / "state" / "captures.db"
    url = lambda item, index: f"http://ground/{item}.jpg"  # noqa: E731
    box = CaptureLog(path, url)
    assert (box.next_index, box.image_count) == (0, 0)
    for i in range(3):
        assert box.reserve(f"id{i}") == i
    box.mark_stored(0, True)
    box.finalise(Capture(1000, 5, 1, 2, 3, 4, (1.0, 0.0, 0.0, 0.0), 0, url("id0", 0), True, "id0"))
    box.mark_stored(1, True)   # stored, then the process died before its pose was known
    box.close()                # index 2: reserved, died before the outbox returned
    again = CaptureLog(path, url)
    assert again.recovered == 2 and again.next_index == 3 and again.image_count == 3
    first, stored, lost = again.range(0, 10)
    assert first.time_boot_ms == 1000 and first.q == (1.0, 0.0, 0.0, 0.0)
    assert stored.ok and stored.lat_e7 == UNKNOWN_POSITION and stored.file_url == "http://ground/id1.jpg"
    assert stored.time_boot_ms == 0 and stored.time_utc_us == 0 and all(math.isnan(v) for v in stored.q)
    assert not lost.ok and lost.file_url == ""
    assert again.reserve("id3") == 3  # never hands out an index twice
    again.close()
    # A log whose indexes have holes was edited or mixed up: refused with the reason, not reused.
    import sqlite3

    db = sqlite3.connect(path)
    db.execute("DELETE FROM captures WHERE image_index = 1")
    db.commit()
    db.close()
    with pytest.raises(CaptureLogError, match="indexes are not 0..2"):
        CaptureLog(path)
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"not a database at all" * 100)
    with pytest.raises(CaptureLogError, match=f"capture log {garbage}: cannot open: file is not a database"):
        CaptureLog(garbage)


def test_file_url_is_the_receivers_item_url_or_the_viewers_scheme(monkeypatch):
    from edge.daemon.build import capture_log_path, file_url_for
    from edge.daemon.config import ConfigError, parse_config

    monkeypatch.delenv("STATE_DIRECTORY", raising=False)  # outside systemd: beside the outbox

    cfg = parse_config({"outbox": {"root": "/srv/edge/outbox", "vehicle": "uav3"}})
    assert file_url_for(cfg)("abc", 4) == "mininet-edge://uav3/abc"
    assert capture_log_path(cfg) == Path("/srv/edge/captures.db")  # the state directory
    http = {"transport": "http", "settings": {"url": "https://ground.local:8443/v1/keyframes"}}
    cfg = parse_config({"uplink": http, "outbox": {"vehicle": "uav3"}})
    assert file_url_for(cfg)("abc", 4) == "https://ground.local:8443/v1/keyframes/uav3/abc.jpg"
    cfg = parse_config({"mavlink": {"file_url": "http://viewer:8080/{vehicle}/{index}/{id}.jpg",
                                    "capture_log": "/data/caps.db"}})
    assert file_url_for(cfg)("abc", 4) == "http://viewer:8080/drone/4/abc.jpg"
    assert capture_log_path(cfg) == Path("/data/caps.db")
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/mininet-edge")  # under the unit's StateDirectory=
    assert capture_log_path(parse_config({})) == Path("/var/lib/mininet-edge/captures.db")
    with pytest.raises(ConfigError, match=r"\[mavlink\] file_url must be a URL template of at most 205"):
        parse_config({"mavlink": {"file_url": "http://x/{nope}"}})
    # The ground reads each form back to (vehicle, item id); the fragment is not part of the name.
    from edge.file_url import parse

    assert parse("mininet-edge://uav3/abc#position=unknown") == ("uav3", "abc")
    assert parse("https://ground.local:8443/v1/keyframes/uav3/abc.jpg") == ("uav3", "abc")
    assert parse("outbox:abc") == (None, "abc")
    for bad in ("mininet-edge://uav3/../x", "http://g/v1/keyframes/abc", "file:///etc/passwd", ""):
        assert parse(bad) is None, bad


# -- announcements -------------------------------------------------------------------------------

def test_captures_wait_for_a_ground_station_and_our_heartbeat(udpin_link):
    """Captures made before any ground station was heard are not lost: they go out, in order,
    right after it has had our HEARTBEAT."""
    cam = CameraComponent(udpin_link, None, heartbeat_hz=5)
    udpin_link.start()
    cam.start()
    gcs = None
    try:
        for _ in range(3):
            _capture(cam, P())
        assert poll(lambda: cam.log.image_count == 3)
        time.sleep(0.3)
        assert cam.sent_captures == 0 and not cam.gcs_present()
        gcs = UpstreamGCS(udpin_link.port, hello_s=1.0)
        gcs.start()
        assert poll(lambda: len(gcs.captures()) == 3), gcs.received
        kinds = [m.get_type() for _, m in gcs.received]
        assert kinds.index("HEARTBEAT") < kinds.index("CAMERA_IMAGE_CAPTURED")
        caps = gcs.captures()
        assert [c.image_index for c in caps] == [0, 1, 2]
        assert caps[0].lat == -353627000 and caps[0].relative_alt == 15250 and caps[0].capture_result == 1
        _capture(cam, P())  # with a ground station listening it goes out at once
        assert poll(lambda: len(gcs.captures()) == 4)
        assert poll(lambda: cam.sent_captures == 4)
    finally:
        cam.stop()
        if gcs is not None:
            gcs.close()


def test_capture_status_and_range_rerequests(udpin_link):
    cam = CameraComponent(udpin_link, None, heartbeat_hz=10, capacity_mib=lambda: 123.5)
    udpin_link.start()
    cam.start()
    gcs = UpstreamGCS(udpin_link.port, hello_s=0.2)
    gcs.start()
    try:
        for _ in range(6):
            _capture(cam, P())
        assert poll(lambda: len(gcs.captures()) == 6)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS)
        assert poll(lambda: gcs.of_type("CAMERA_CAPTURE_STATUS"))
        st = gcs.of_type("CAMERA_CAPTURE_STATUS")[-1]
        assert st.image_count == 6 and st.image_status == 0 and st.available_capacity == pytest.approx(123.5)
        gcs.command(mavlink.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS, 1)  # the older command
        assert poll(lambda: len(gcs.of_type("CAMERA_CAPTURE_STATUS")) == 2)

        def ask(p2, p3):
            before = len(gcs.captures())
            n_acks = len(gcs.acks(mavlink.MAV_CMD_REQUEST_MESSAGE))
            gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 263, p2, p3)
            assert poll(lambda: len(gcs.acks(mavlink.MAV_CMD_REQUEST_MESSAGE)) > n_acks)
            result = gcs.acks(mavlink.MAV_CMD_REQUEST_MESSAGE)[-1]
            time.sleep(0.5)  # paced at resend_hz: 20/s
            return result, [c.image_index for c in gcs.captures()[before:]]

        assert ask(2, 0) == (mavlink.MAV_RESULT_ACCEPTED, [2])               # just that one
        assert ask(1, 3) == (mavlink.MAV_RESULT_ACCEPTED, [1, 2, 3])         # 1 to 3
        assert ask(4, -1) == (mavlink.MAV_RESULT_ACCEPTED, [4, 5])           # 4 to the last
        assert ask(-1, 0) == (mavlink.MAV_RESULT_ACCEPTED, [0, 1, 2, 3, 4, 5])  # all
        assert ask(9, 0) == (mavlink.MAV_RESULT_DENIED, [])                  # never taken
        assert ask(3, 1) == (mavlink.MAV_RESULT_DENIED, [])                  # end before start
        assert ask(-2, 0) == (mavlink.MAV_RESULT_DENIED, [])
        assert ask(float("nan"), 0) == (mavlink.MAV_RESULT_DENIED, [])
        assert ask(3e12, 0) == (mavlink.MAV_RESULT_DENIED, [])              # beyond int32: garbage
        assert cam.resent_captures == 1 + 3 + 2 + 6
        # CAMERA_INFORMATION: no autopilot here, so our own start is the one time base.
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
        assert poll(lambda: gcs.of_type("CAMERA_INFORMATION"))
        info = gcs.of_type("CAMERA_INFORMATION")[-1]
        assert info.flags == 0  # no capture trigger wired: image capture is not advertised
        times = [m.time_boot_ms for m in (info, st, *gcs.captures()[:6])]
        assert max(times) - min(times) < 10_000 and min(times) >= 0
        # Anything else addressed to us is refused at once, not left to time out.
        gcs.command(mavlink.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, 1)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_SETTINGS)
        assert poll(lambda: gcs.acks(mavlink.MAV_CMD_IMAGE_START_CAPTURE) == [mavlink.MAV_RESULT_UNSUPPORTED])
        assert poll(lambda: gcs.acks(mavlink.MAV_CMD_REQUEST_MESSAGE)[-1] == mavlink.MAV_RESULT_UNSUPPORTED)
    finally:
        gcs.close()
        cam.stop()


def test_image_start_capture_single_interval_and_stop(udpin_link):
    asked: list[float] = []
    flowing = threading.Event()
    flowing.set()

    def request_capture() -> bool:
        if flowing.is_set():
            asked.append(time.monotonic())
        return flowing.is_set()

    cam = CameraComponent(udpin_link, None, heartbeat_hz=10, request_capture=request_capture)
    udpin_link.start()
    cam.start()
    gcs = UpstreamGCS(udpin_link.port, hello_s=0.2)
    gcs.start()
    start = mavlink.MAV_CMD_IMAGE_START_CAPTURE
    try:
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
        assert poll(lambda: gcs.of_type("CAMERA_INFORMATION"))
        assert gcs.of_type("CAMERA_INFORMATION")[-1].flags & mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE
        gcs.command(start, 0, 0, 1, 1)          # one image, sequence 1
        gcs.command(start, 0, 0, 1, 1)          # the same command retransmitted: no second image
        gcs.command(start, 0, 0, 1, 2)
        assert poll(lambda: len(gcs.acks(start)) == 3)
        assert gcs.acks(start) == [mavlink.MAV_RESULT_ACCEPTED] * 3 and len(asked) == 2
        assert cam.image_status() == 1  # two captures asked for, none delivered yet
        _capture(cam, P(), manual=True)
        _capture(cam, P(), manual=True)
        assert cam.image_status() == 0
        gcs.command(start, 7, 0, 1, 3)          # not one of our sensors
        gcs.command(start, 0, 0, 2, 0)          # several images need an interval
        assert poll(lambda: len(gcs.acks(start)) == 5)
        assert gcs.acks(start)[3:] == [mavlink.MAV_RESULT_DENIED] * 2 and len(asked) == 2
        flowing.clear()                         # no frames: try again later
        gcs.command(start, 0, 0, 1, 4)
        assert poll(lambda: len(gcs.acks(start)) == 6)
        assert gcs.acks(start)[-1] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        flowing.set()
        # An interval of 0.2 s for 3 images, then one that runs until IMAGE_STOP_CAPTURE.
        n = len(asked)
        gcs.command(start, 0, 0.2, 3, 0)
        assert poll(lambda: len(asked) == n + 3, timeout=3)
        time.sleep(0.5)
        assert len(asked) == n + 3 and cam.image_status() in (1, 0)
        gcs.command(start, 0, 0.2, 0, 0)
        assert poll(lambda: cam.image_status() >= 2)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS)
        assert poll(lambda: gcs.of_type("CAMERA_CAPTURE_STATUS"))
        st = gcs.of_type("CAMERA_CAPTURE_STATUS")[-1]
        assert st.image_status >= 2 and st.image_interval == pytest.approx(0.2)
        time.sleep(0.5)
        gcs.command(mavlink.MAV_CMD_IMAGE_STOP_CAPTURE)
        assert poll(lambda: gcs.acks(mavlink.MAV_CMD_IMAGE_STOP_CAPTURE) == [mavlink.MAV_RESULT_ACCEPTED])
        m = len(asked)
        assert m >= n + 3 + 2
        time.sleep(0.5)
        assert len(asked) == m and cam.image_status() < 2
    finally:
        gcs.close()
        cam.stop()


# -- honest captures -----------------------------------------------------------------------------

def _offline(link) -> None:
    link.send = lambda fn: True  # not opened: only what the log records is checked


def test_a_capture_without_a_pose_is_position_unknown_never_0_0(udpin_link):
    _offline(udpin_link)
    cam = CameraComponent(udpin_link, None, heartbeat_hz=0, pose_wait_s=0.2,
                          file_url=lambda item, index: f"http://ground/v1/keyframes/drone/{item}.jpg").start()
    try:
        _capture(cam, None)
        _capture(cam, P(extrapolated=True))     # only the nearest sample, not an interpolation
        _capture(cam, P(), stored=False)        # the outbox could not keep it
        assert poll(lambda: cam.log.image_count == 3)
        none, nearest, failed = cam.log.range(0, 2)
        for c in (none, nearest):
            assert c.ok and c.lat_e7 == UNKNOWN_POSITION == c.lon_e7 and not c.position_known
            assert all(math.isnan(v) for v in c.q)
            assert c.file_url.endswith(".jpg#position=unknown")
        assert not failed.ok and failed.file_url == ""
    finally:
        cam.stop()


def test_a_capture_is_held_until_its_pose_can_be_interpolated(udpin_link):
    """Selected before the pose is known (the samples after the frame have not arrived yet): the
    announcement waits and then carries the interpolated pose."""
    _offline(udpin_link)
    poses = {"now": P(extrapolated=True)}
    cam = CameraComponent(udpin_link, None, heartbeat_hz=0, pose_wait_s=5.0, pose_at=lambda t: poses["now"]).start()
    try:
        _capture(cam, None)
        time.sleep(0.3)
        assert cam.log.image_count == 0  # still waiting, not announced with a guess
        poses["now"] = P(lat=-35.0, lon=149.0)
        assert poll(lambda: cam.log.image_count == 1, timeout=2)
        c = cam.log.get(0)
        assert (c.lat_e7, c.lon_e7) == (-350000000, 1490000000) and c.ok
    finally:
        cam.stop()


def test_capture_quaternion_is_vehicle_attitude_composed_with_the_mount(udpin_link):
    _offline(udpin_link)
    down = quat_from_euler(0.0, math.radians(-90), 0.0)
    cam = CameraComponent(udpin_link, None, heartbeat_hz=0, mount_q=down).start()
    yaw_east = quat_from_euler(0.0, 0.0, math.radians(90))
    try:
        _capture(cam, P(lat=1.0, lon=2.0, alt=3.0, relative_alt=None, q=yaw_east))
        assert poll(lambda: cam.log.image_count == 1)
        c = cam.log.get(0)
    finally:
        cam.stop()
    assert c.q == pytest.approx(quat_multiply(yaw_east, down))
    # Level camera pitched down, vehicle yawed 90°: the camera's optical axis (body x) points down.
    w, x, y, z = c.q
    axis_x = (1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y))
    assert axis_x == pytest.approx((0.0, 0.0, 1.0), abs=1e-9)  # NED: +z is down
    assert c.relative_alt_mm == 0 and c.alt_mm == 3000  # unknown relative altitude is 0, not a crash


# -- the manual trigger in the selector ----------------------------------------------------------

class _FirstFrameOnly:
    """A base trigger that fires once, at the first frame: later keyframes come only from the operator."""

    tracked = True

    def __init__(self):
        self.calls = 0

    def update(self, gray, t, pose):
        self.calls += 1
        return "first" if self.calls == 1 else None


@pytest.mark.parametrize("mode", ["quality", "base"])
def test_select_now_takes_the_best_frame_since_the_last_keyframe(mode):
    import cv2

    sharp = pan(texture(3), 0)
    sel = KeyframeSelector(SelectorConfig(mode=mode, max_window=12, new_content_only=False), profile=False,
                           trigger=_FirstFrameOnly())
    out = []
    for i in range(10):
        img = sharp if i == 6 else cv2.GaussianBlur(sharp, (0, 0), 4)  # one sharp frame among blurred ones
        out += sel.push(img, i / 25)
    assert [k.base_reason for k in out] == ["first"]
    manual = sel.select_now()
    assert len(manual) == 1 and manual[0].base_reason == "manual"
    assert manual[0].frame == (6 if mode == "quality" else 9)  # base mode: the frame now
    assert out[0].frame < manual[0].frame
    again = sel.select_now()  # only frames after the manual keyframe compete
    if mode == "base":
        assert again == []  # nothing new since: the loop asks again after the next frame
    else:
        assert len(again) == 1 and again[0].frame in (7, 8, 9)
    sel.push(sharp, 10 / 25)
    assert [k.frame for k in sel.select_now()] == [10]


# -- the daemon, end to end ---------------------------------------------------------------------

SAMPLES = REPO / "edge" / "samples"


def _daemon_config(tmp_path: Path, port: int, model: Path, extra: str = "") -> Path:
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f"""
[camera]
source = "{SAMPLES / 'text_sign.mp4'}"
loop = true
[model]
path = "{model}"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
timesync_hz = 10
pose_wait_s = 2.0
[outbox]
root = "{tmp_path / 'state' / 'outbox'}"
vehicle = "drone7"
[service]
status_file = "{tmp_path / 'status.json'}"
threads = 1
{extra}
""")
    return cfg


def _start_daemon(cfg: Path, log_path: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    with open(log_path, "a") as log_file:
        return subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(cfg)], env=env, cwd=REPO,
                                stdout=log_file, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(10)


@pytest.mark.slow
def test_a_ground_station_started_before_the_daemon_gets_every_capture(tmp_path):
    from edge.mavlink.recorded_autopilot import RecordedAutopilot
    from edge.outbox import Outbox, OutboxConfig

    port = free_udp_port()
    model = make_red_text_model(tmp_path / "red.onnx")
    cfg = _daemon_config(tmp_path, port, model)
    log_path = tmp_path / "daemon.log"
    gcs = UpstreamGCS(port)       # first: the ground station, before anything else exists
    gcs.start()
    time.sleep(1.5)
    proc = _start_daemon(cfg, log_path)
    autopilot = None
    try:
        # No autopilot yet: the first capture has neither pose nor time; after pose_wait_s it is
        # announced as captured with position and time unknown, never at 0, 0.
        assert poll(lambda: gcs.captures(), timeout=60), log_path.read_text()
        first = gcs.captures()[0]
        assert first.image_index == 0 and first.capture_result == 1
        assert first.lat == INT32_MAX and first.lon == INT32_MAX and first.time_utc == 0
        assert first.file_url.startswith("mininet-edge://drone7/") and first.file_url.endswith("#position=unknown")
        # Now the autopilot: the real flight (its 2015 GPS time, not this host's clock).
        autopilot = RecordedAutopilot(SAMPLES / "flight_slice.tlog", f"udpout:127.0.0.1:{port}").start()
        assert poll(lambda: any(c.lat != INT32_MAX for c in gcs.captures()), timeout=40), log_path.read_text()
        # The operator's trigger: one image now, the best frame since the last keyframe.
        gcs.command(mavlink.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, 1)
        assert poll(lambda: gcs.acks(mavlink.MAV_CMD_IMAGE_START_CAPTURE), timeout=5)
        assert gcs.acks(mavlink.MAV_CMD_IMAGE_START_CAPTURE) == [mavlink.MAV_RESULT_ACCEPTED]
        n_before = len(gcs.captures())
        assert poll(lambda: len(gcs.captures()) > n_before, timeout=10)
        # image_count from CAMERA_CAPTURE_STATUS, and every index below it received exactly once.
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS)
        assert poll(lambda: gcs.of_type("CAMERA_CAPTURE_STATUS"), timeout=5)
        count = gcs.of_type("CAMERA_CAPTURE_STATUS")[-1].image_count
        time.sleep(0.5)
        firsts = [c.image_index for c in gcs.captures()]
        assert count >= 3 and firsts[:count] == list(range(count)), firsts
        # A range again (1..2), then everything (-1).
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 263, 1, 2)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 263, -1, 0)
        assert poll(lambda: sum(1 for c in gcs.captures() if c.image_index == 1) == 3, timeout=10)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
        assert poll(lambda: gcs.of_type("CAMERA_INFORMATION"), timeout=5)
        boot_now = autopilot.boot_ns() / 1e6
        t_info = next(t for t, m in reversed(gcs.received) if m.get_type() == "CAMERA_INFORMATION")
        info = gcs.of_type("CAMERA_INFORMATION")[-1]
    finally:
        rc = _stop(proc)
        time.sleep(0.5)
        gcs.close()
        if autopilot is not None:
            autopilot.stop()
    log = log_path.read_text()
    assert rc == 0, log
    # One time base: the autopilot's boot clock, for CAMERA_INFORMATION as for the captures.
    assert abs(info.time_boot_ms - autopilot.boot_ns(t_info) / 1e6) < 500, (info.time_boot_ms, boot_now)
    assert info.flags & mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE
    status_times = [(t, m.time_boot_ms) for t, m in gcs.received if m.get_type() == "CAMERA_CAPTURE_STATUS"]
    assert all(abs(ms - autopilot.boot_ns(t) / 1e6) < 500 for t, ms in status_times)
    caps = gcs.captures()
    posed = [c for c in caps if c.lat != INT32_MAX]
    assert posed and all(abs(c.lat / 1e7 + 35.3623) < 0.01 and abs(c.lon / 1e7 - 149.1657) < 0.01 for c in posed)
    assert all(0 < c.time_boot_ms <= autopilot.boot_ns() / 1e6 for c in posed)
    # time_utc: the flight's GPS time (July 2015), never this host's clock.
    assert all(c.time_utc == 0 or 1.43e15 < c.time_utc < 1.44e15 for c in caps)
    assert any(c.time_utc for c in posed)
    assert all(c.lat != 0 for c in caps)
    # Every capture stored was announced at least once, and the indexes are exactly 0..N-1.
    with Outbox(OutboxConfig(root=str(tmp_path / "state" / "outbox"), vehicle="drone7")) as box:
        items = box.list()
    assert (tmp_path / "state" / "captures.db").is_file()
    n = len(items)
    assert sorted(it.meta["image_index"] for it in items) == list(range(n))
    assert sorted({c.image_index for c in caps}) == list(range(n))
    assert any(it.meta["base_reason"] == "manual" for it in items)
    by_index = {it.meta["image_index"]: it.id for it in items}
    # The capture's time_boot_ms is the autopilot's boot clock at the frame's own time (meta t is
    # the frame's monotonic time, the same clock in every process here).
    t_by_index = {it.meta["image_index"]: it.meta["t"] for it in items}
    for c in posed:
        assert abs(c.time_boot_ms - autopilot.boot_ns(t_by_index[c.image_index]) / 1e6) < 100, c
    assert all(c.file_url.split("#")[0] == f"mininet-edge://drone7/{by_index[c.image_index]}" for c in caps)

    # A restart on the same state directory: the indexes carry on and image_count says so.
    gcs = UpstreamGCS(port)
    gcs.start()
    proc = _start_daemon(cfg, log_path)
    try:
        assert poll(lambda: any(c.image_index >= n for c in gcs.captures()), timeout=60), log_path.read_text()
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS)
        assert poll(lambda: gcs.of_type("CAMERA_CAPTURE_STATUS"), timeout=5)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 263, 0, 0)  # from the last run
        assert poll(lambda: any(c.image_index == 0 for c in gcs.captures()), timeout=5)
    finally:
        assert _stop(proc) == 0, log_path.read_text()
        gcs.close()
    new_run = [c.image_index for c in gcs.captures() if c.image_index >= n]
    assert new_run == list(range(n, n + len(new_run)))
    assert gcs.of_type("CAMERA_CAPTURE_STATUS")[-1].image_count > n


@pytest.mark.slow
def test_file_url_fetches_the_image_from_the_ground_receiver_once_delivered(tmp_path):
    """With an HTTP uplink, file_url is the item's URL on edge-ground: curl with the vehicle's
    token gets the JPEG the ground stored once it is delivered; without a token, nothing."""
    from helpers import Ground, free_port, ground_db, secret_file

    token = "drone7-" + "k" * 40
    tokens = secret_file(tmp_path / "tokens", f"drone7 {token}\n")
    mine = secret_file(tmp_path / "drone-token", token + "\n")
    ground = Ground(tmp_path / "ground", http_port=free_port(), extra_args=("--token-file", str(tokens))).start()
    port = free_udp_port()
    cfg = _daemon_config(tmp_path, port, make_red_text_model(tmp_path / "red.onnx"), extra=f"""
[uplink]
transport = "http"
[uplink.settings]
url = "{ground.url}"
token_file = "{mine}"
""")
    log_path = tmp_path / "daemon.log"
    gcs = UpstreamGCS(port)
    gcs.start()
    proc = _start_daemon(cfg, log_path)
    try:
        assert poll(lambda: gcs.captures(), timeout=60), log_path.read_text()
        cap = gcs.captures()[0]
        url = cap.file_url.split("#")[0]
        item = url.rsplit("/", 1)[1][: -len(".jpg")]
        assert url == f"{ground.url}/drone7/{item}.jpg"

        def delivered() -> bool:
            with ground_db(tmp_path / "ground") as db:
                return db.execute("SELECT 1 FROM keyframes WHERE id = ?", (item,)).fetchone() is not None

        assert poll(delivered, timeout=30), log_path.read_text()
        out = tmp_path / "got.jpg"
        r = subprocess.run(["curl", "-s", "-o", str(out), "-w", "%{http_code} %{content_type}",
                            "-H", f"Authorization: Bearer {token}", cap.file_url], capture_output=True, text=True,
                           timeout=30)
        assert r.stdout == "200 image/jpeg", r.stdout + r.stderr
        assert out.read_bytes() == (tmp_path / "ground" / "drone7" / f"{item}.jpg").read_bytes()
        r = subprocess.run(["curl", "-s", "-o", "/dev/null", "-w", "%{http_code}", url], capture_output=True,
                           text=True, timeout=30)
        assert r.stdout == "401"
    finally:
        rc = _stop(proc)
        gcs.close()
        ground.stop()
    assert rc == 0, log_path.read_text()


MAVPROXY = shutil.which("mavproxy.py") or next(
    (str(p) for p in (Path(sys.executable).parent / "mavproxy.py",) if p.exists()), None)


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (scripts/setup.sh installs it)")
def test_mavproxy_camera_module_sees_the_daemon(tmp_path):
    """MAVProxy (upstream, headless) as the ground station with its camera module: it discovers
    the camera, prints each capture, its `camera photo` is accepted and gives a capture, and
    `camera info` shows the photo count from CAMERA_CAPTURE_STATUS."""
    from edge.mavlink.recorded_autopilot import RecordedAutopilot

    port = free_udp_port()
    model = make_red_text_model(tmp_path / "red.onnx")
    cfg = _daemon_config(tmp_path, port, model)
    log_path = tmp_path / "daemon.log"
    mp_out = tmp_path / "mavproxy.out"
    env = {**os.environ, "MAVLINK20": "1"}
    with open(mp_out, "w") as out:
        mp = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{port}", "--mav20",
                               "--nowait", "--no-state", "--source-system=255", "--target-system=1",
                               "--default-modules=camera"],
                              stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT, text=True, env=env,
                              cwd=tmp_path)
    autopilot = RecordedAutopilot(SAMPLES / "flight_slice.tlog", f"udpout:127.0.0.1:{port}", loop=True).start()
    proc = _start_daemon(cfg, log_path)

    def said(text: str) -> bool:
        return text in mp_out.read_text(errors="replace")

    def command(line: str) -> None:
        mp.stdin.write(line + "\n")
        mp.stdin.flush()

    try:
        assert poll(lambda: said("Camera 100 image 0 captured at mininet-edge://drone7/"), timeout=60), \
            mp_out.read_text()[-3000:] + log_path.read_text()[-3000:]
        command("camera status")
        assert poll(lambda: said("MiniNet Edge edge-daemon (1:100)"), timeout=10), mp_out.read_text()[-3000:]
        text = mp_out.read_text()
        n = text.count("Camera 100 image")
        command("camera photo")
        assert poll(lambda: mp_out.read_text().count("Camera 100 image") > n, timeout=15), mp_out.read_text()[-3000:]

        def photos() -> list[int]:
            return [int(w.split("=")[1]) for w in mp_out.read_text(errors="replace").split() if w.startswith("photos=")]

        # `camera info` prints the CAMERA_CAPTURE_STATUS the module last asked for (it asks every 5 s).
        deadline = time.monotonic() + 15
        while not (photos() and photos()[-1] >= 1) and time.monotonic() < deadline:
            command("camera info")
            time.sleep(1.0)
        assert photos() and photos()[-1] >= 1, mp_out.read_text()[-3000:]
    finally:
        rc = _stop(proc)
        autopilot.stop()
        try:
            mp.stdin.close()  # end of input ends MAVProxy
            mp.wait(10)
        except (OSError, subprocess.TimeoutExpired):
            mp.kill()
            mp.wait(10)
    text = mp_out.read_text(errors="replace")
    assert rc == 0, log_path.read_text()
    assert "rejected by 1:100" not in text
    announced = [line for line in text.splitlines() if line.startswith("Camera 100 image")]
    assert announced and all(" captured at " in line for line in announced), announced
    assert "Time has wrapped" not in text  # one time_boot_ms base for everything component 100 sends
