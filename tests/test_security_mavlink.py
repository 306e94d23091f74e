"""MAVLink 2 signing on the daemon's link, over UDP loopback: a signed and an unsigned test
autopilot talk to one MavlinkLink that requires signatures."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from edge.mavlink import MavlinkLink, mavlink
from edge.security.mavlink_signing import MavlinkSigning, load_signing_key
from pymavlink import mavutil

from helpers import secret_file

KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout=5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


class TestAutopilot(threading.Thread):
    """sysid N sends HEARTBEAT (and optionally RADIO_STATUS) at 50 Hz, signed with `key` if given."""

    __test__ = False

    def __init__(self, port: int, sysid: int, key: bytes | None, radio_status: bool = False):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, link_id=0)
        self.radio_status = radio_status
        self.stop_event = threading.Event()

    def run(self):
        mav = self.conn.mav
        while not self.stop_event.is_set():
            if self.radio_status:
                mav.radio_status_send(200, 180, 100, 10, 10, 0, 0)
            else:
                mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            time.sleep(0.02)

    def stop(self):
        self.stop_event.set()
        self.join(2)
        self.conn.close()


class Collector:
    def __init__(self, link: MavlinkLink):
        self.seen: list[tuple[int, str]] = []
        link.add_handler("*", lambda m, t: self.seen.append((m.get_srcSystem(), m.get_type())))

    def from_(self, sysid: int) -> list[str]:
        return [t for s, t in self.seen if s == sysid]


@pytest.fixture()
def signed_link():
    port = free_udp_port()
    signing = MavlinkSigning(KEY, require=True)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=1, source_component=100, on_open=[signing.setup])
    got = Collector(link)
    link.start()
    yield port, link, signing, got
    link.stop()


def test_signed_autopilot_is_heard_unsigned_and_wrong_key_are_ignored(signed_link):
    port, link, signing, got = signed_link
    aps = [TestAutopilot(port, 1, KEY), TestAutopilot(port, 2, None), TestAutopilot(port, 3, OTHER_KEY),
           TestAutopilot(port, 4, None, radio_status=True)]
    for a in aps:
        a.start()
    try:
        assert wait_for(lambda: len(got.from_(1)) >= 20 and len(got.from_(4)) >= 5)
        time.sleep(0.2)
    finally:
        for a in aps:
            a.stop()
    assert set(got.from_(1)) == {"HEARTBEAT"}
    assert got.from_(2) == [] and got.from_(3) == []  # unsigned / signed with another key
    assert set(got.from_(4)) == {"RADIO_STATUS"}  # unsigned RADIO_STATUS is allowed (SiK radios inject it)
    st = signing.stats()
    assert st["good"] >= 20 and st["bad_signature"] >= 5 and st["ignored"] >= 10
    assert link.stats.bad_data >= st["ignored"]


def test_required_signing_with_an_empty_allow_list_drops_radio_status_too():
    port = free_udp_port()
    signing = MavlinkSigning(KEY, require=True, allow_unsigned=())
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_open=[signing.setup])
    got = Collector(link)
    link.start()
    ap, radio = TestAutopilot(port, 1, KEY), TestAutopilot(port, 4, None, radio_status=True)
    ap.start()
    radio.start()
    try:
        assert wait_for(lambda: len(got.from_(1)) >= 10)
        time.sleep(0.2)
    finally:
        ap.stop()
        radio.stop()
        link.stop()
    assert got.from_(4) == []


def test_signing_not_required_still_hears_unsigned_and_signs_what_it_sends():
    rx_port, tx_port = free_udp_port(), free_udp_port()
    signing = MavlinkSigning(KEY, require=False)
    link = MavlinkLink(f"udpin:127.0.0.1:{rx_port}", on_open=[signing.setup])
    got = Collector(link)
    link.start()
    ap = TestAutopilot(rx_port, 2, None)
    ap.start()
    # A verifier that knows the key and takes only signed messages, like an autopilot with signing on.
    verifier = mavutil.mavlink_connection(f"udpin:127.0.0.1:{tx_port}", source_system=255)
    verifier.setup_signing(KEY, sign_outgoing=False, allow_unsigned_callback=None)
    out = MavlinkLink(f"udpout:127.0.0.1:{tx_port}", source_system=1, source_component=100,
                      on_open=[MavlinkSigning(KEY).setup])
    out.open()
    try:
        assert wait_for(lambda: len(got.from_(2)) >= 5)
        heard = []
        end = time.monotonic() + 3
        while time.monotonic() < end and not heard:
            out.send(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            m = verifier.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None:
                heard.append(m)
    finally:
        ap.stop()
        link.stop()
        out.stop()
        verifier.close()
    assert heard and heard[0].get_signed() and heard[0].get_srcComponent() == 100


def _signed_heartbeat(key: bytes, timestamp: int, sysid: int = 1, link_id: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing = key, True
    mav.signing.link_id, mav.signing.timestamp = link_id, timestamp
    msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
    return msg.pack(mav)


def _now_ts() -> int:
    return int((time.time() - 1420070400) * 100_000)


def test_replayed_signed_message_is_ignored(signed_link):
    port, link, signing, got = signed_link
    packet = _signed_heartbeat(KEY, _now_ts())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):  # one genuine message, then two replays of the same bytes
            s.sendto(packet, ("127.0.0.1", port))
            time.sleep(0.05)
        assert wait_for(lambda: len(got.from_(1)) >= 1)
        time.sleep(0.2)
    assert got.from_(1) == ["HEARTBEAT"]


def test_a_forged_packet_with_a_huge_timestamp_cannot_lock_the_autopilot_out(signed_link):
    """Stock pymavlink records the timestamp before checking the signature; ours checks first."""
    port, link, signing, got = signed_link
    forged = _signed_heartbeat(OTHER_KEY, 2**48 - 10)  # same stream (link 0, sys 1, comp 1), wrong key
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(forged, ("127.0.0.1", port))
        time.sleep(0.1)
        ts = _now_ts()
        for i in range(5):
            s.sendto(_signed_heartbeat(KEY, ts + i), ("127.0.0.1", port))
        assert wait_for(lambda: len(got.from_(1)) >= 5)
    assert got.from_(1) == ["HEARTBEAT"] * 5


def test_signing_key_file_formats_and_mode(tmp_path):
    hexkey = secret_file(tmp_path / "k.hex", KEY.hex() + "\n")
    assert load_signing_key(str(hexkey)).reveal() == KEY
    raw = tmp_path / "k.bin"
    raw.write_bytes(KEY)
    os.chmod(raw, 0o600)
    assert load_signing_key(str(raw)).reveal() == KEY
    assert KEY.hex() not in repr(load_signing_key(str(hexkey)))
    with pytest.raises(ValueError, match="expected 64 hex characters or 32 raw bytes"):
        load_signing_key(str(secret_file(tmp_path / "short", "abcd")))
    loose = secret_file(tmp_path / "loose.hex", KEY.hex(), mode=0o644)
    with pytest.raises(ValueError, match=r"mode 0644.*chmod 600"):
        load_signing_key(str(loose))
    with pytest.raises(ValueError, match="unknown message 'NOPE'"):
        MavlinkSigning(KEY, allow_unsigned=["NOPE"])


def _signed_daemon_config(tmp_path, port: int, outbox_root, extra_mavlink: str = ""):
    """edge-daemon in selection 'base' (no model needed) on the sample video, listening on ``port``
    with the test key. -> (config path, status file)."""
    key = secret_file(tmp_path / "mavlink-key", KEY.hex() + "\n")
    model = tmp_path / "model.onnx"
    model.write_bytes(b"unused in base mode")
    status_file = tmp_path / "status.json"
    conf = tmp_path / "daemon.toml"
    conf.write_text(f"""
[camera]
loop = true
[model]
path = "{model}"
[selection]
mode = "base"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
signing_key_file = "{key}"
{extra_mavlink}
[outbox]
root = "{outbox_root}"
[service]
status_file = "{status_file}"
threads = 1
""")
    return conf, status_file


@pytest.mark.slow
def test_daemon_with_a_signing_key_hears_only_the_signed_autopilot(tmp_path):
    """edge-daemon end to end (selection 'base': no model needed): an unsigned autopilot speaks
    first, a signed one after it; the daemon locks on to the signed one and signs its own HEARTBEAT."""
    import json
    import signal
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    port = free_udp_port()
    conf, status_file = _signed_daemon_config(tmp_path, port, tmp_path / "outbox", "telemetry_timeout_s = 1.0")
    log_path = tmp_path / "daemon.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(conf)], cwd=repo,
                                stdout=log_file, stderr=subprocess.STDOUT)
    unsigned, signed = TestAutopilot(port, 2, None), TestAutopilot(port, 1, KEY)

    def status() -> dict:
        try:
            return json.loads(status_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    heartbeats = []
    try:
        unsigned.start()
        time.sleep(1.0)
        signed.start()
        assert wait_for(lambda: status().get("telemetry", {}).get("link") == "ok" or proc.poll() is not None, 60), \
            log_path.read_text()
        assert proc.poll() is None, log_path.read_text()
        # the daemon answers the last sender; the signed autopilot's connection reads its camera HEARTBEAT
        signed.conn.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None, link_id=0)
        end = time.monotonic() + 5
        while time.monotonic() < end and not heartbeats:
            m = signed.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == 100:
                heartbeats.append(m)
        s = status()
    finally:
        unsigned.stop()
        signed.stop()
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    log = log_path.read_text()
    assert s["telemetry"]["autopilot"] == [1, 1], s
    assert "mavlink: signing on" in log and "ignored" in log and "unsigned" in log, log
    assert heartbeats and heartbeats[0].get_signed()


# -- replays after a restart (issue 19): the signing state survives in the state directory ----

def _run_link(port: int, state_file, packets: list[bytes]) -> tuple[list[str], MavlinkSigning]:
    """One daemon lifetime of the link: start, hear ``packets`` (sent as an attacker would, raw
    over UDP), stop and save as the daemon's shutdown does. -> (what the handlers saw, signing)."""
    signing = MavlinkSigning(KEY, require=True, state_file=str(state_file) if state_file else None)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_open=[signing.setup])
    got = Collector(link)
    link.add_handler("*", signing.save_if_due)
    link.start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for p in packets:
                s.sendto(p, ("127.0.0.1", port))
                time.sleep(0.02)
        time.sleep(0.3)
    finally:
        link.stop()
        signing.save()
    return got.from_(1), signing


def test_signed_packets_replayed_after_a_restart_are_ignored(tmp_path):
    state = tmp_path / "mavlink-signing.json"
    now = _now_ts()
    # The autopilot's genuine packets, 50 s and 5 s old and current; an attacker on the radio records them.
    recorded = [_signed_heartbeat(KEY, now - 50 * 100_000), _signed_heartbeat(KEY, now - 5 * 100_000),
                _signed_heartbeat(KEY, now)]
    heard, _ = _run_link(free_udp_port(), state, recorded)
    assert heard == ["HEARTBEAT"] * 3
    assert oct(os.stat(state).st_mode & 0o777) == "0o600"
    # The daemon restarts; the attacker replays what it recorded; the autopilot goes on signing.
    heard, signing = _run_link(free_udp_port(), state, recorded + [_signed_heartbeat(KEY, _now_ts() + 10)])
    assert heard == ["HEARTBEAT"]  # only the new one
    assert signing.restored_streams == 1 and signing.stats()["ignored"] == 3
    # What it was before: a restart forgot the stream, and both old packets got in again.
    heard, _ = _run_link(free_udp_port(), None, recorded[:2])
    assert heard == ["HEARTBEAT"] * 2


def test_a_corrupt_signing_state_is_one_warning_and_a_fresh_start(tmp_path, caplog):
    state = tmp_path / "mavlink-signing.json"
    state.write_text('{"version": 1, "timestamp": "x"')
    heard, signing = _run_link(free_udp_port(), state, [_signed_heartbeat(KEY, _now_ts())])
    assert heard == ["HEARTBEAT"] and signing.restored_streams == 0
    assert "signing state" in caplog.text and "unusable" in caplog.text
    import json

    assert json.loads(state.read_text())["streams"]  # rewritten whole at the next save


@pytest.mark.slow
def test_daemon_restart_refuses_replays_of_the_last_run(tmp_path):
    """edge-daemon twice on one state directory (SIGTERM between, as `systemctl restart` does);
    replays of packets it heard in its first run count as BAD_DATA in its second."""
    import json
    import signal
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    port = free_udp_port()
    conf, status_file = _signed_daemon_config(tmp_path, port, tmp_path / "state" / "outbox")

    def status() -> dict:
        try:
            return json.loads(status_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def run_daemon(packets: list[bytes]) -> int:
        """-> BAD_DATA counted while ``packets`` were sent (then the daemon is stopped)."""
        status_file.unlink(missing_ok=True)
        log = open(tmp_path / "daemon.log", "a")
        proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(conf)], cwd=repo, stdout=log,
                                stderr=subprocess.STDOUT)
        try:
            assert wait_for(lambda: status().get("state") == "running" or proc.poll() is not None, 60)
            assert proc.poll() is None, (tmp_path / "daemon.log").read_text()
            before = status()["telemetry"]["bad_data"]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for p in packets:
                    s.sendto(p, ("127.0.0.1", port))
                    time.sleep(0.05)
            time.sleep(1.5)  # two status periods
            return status()["telemetry"]["bad_data"] - before
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
            log.close()

    now = _now_ts()
    recorded = [_signed_heartbeat(KEY, now - 50 * 100_000), _signed_heartbeat(KEY, now - 5 * 100_000)]
    assert run_daemon(recorded) == 0  # genuine the first time
    assert run_daemon(recorded) == 2, (tmp_path / "daemon.log").read_text()  # replays after the restart
    assert (tmp_path / "state" / "mavlink-signing.json").is_file()  # in the state directory
