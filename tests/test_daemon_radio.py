"""End to end: the daemon's uplink budget follows the RADIO_STATUS of a real flight.

``edge/samples/flight_slice.tlog`` is 120 s of a real ArduCopter flight recorded with a SiK
radio, whose RADIO_STATUS (system 51) is in the log: txbuf stays at 100 %, rssi dips below 100
for about 25 s near the end. The daemon runs as a subprocess (as systemd runs it) with a spool
uplink and ``[uplink.radio] rssi_min = 100``; the recorded flight and its radio are played over
UDP loopback. The radio's messages are read here with pymavlink itself, and the daemon's status
must show its budget at the full rate while the radio is healthy, cut while rssi is low, and
recovering after, by ArduPilot's rule (docs/outbox.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from edge.daemon.config import SAMPLE_VIDEO, SAMPLES_DIR
from edge.mavlink.recorded_autopilot import RecordedAutopilot
from helpers import free_udp_port

SLICE = SAMPLES_DIR / "flight_slice.tlog"
RATE = 64_000.0
RSSI_MIN = 100


def _radio_status(path):
    conn = mavutil.mavlink_connection(str(path))
    msgs = []
    while (m := conn.recv_match(type="RADIO_STATUS")) is not None:
        msgs.append(m)
    conn.close()
    return msgs


@pytest.mark.slow
def test_uplink_budget_follows_the_flight_logs_radio_status(tmp_path):
    msgs = _radio_status(SLICE)
    first_weak = next(i for i, m in enumerate(msgs) if m.rssi < RSSI_MIN)
    assert 50 < first_weak < len(msgs) - 20 and all(m.txbuf == 100 for m in msgs)

    port = free_udp_port()
    status_file = tmp_path / "status.json"
    model = tmp_path / "unused.onnx"  # mode "quality" runs no model; the pre-flight wants the file
    model.write_bytes(b"not loaded")
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f"""
[camera]
source = "{SAMPLE_VIDEO}"
loop = true
[model]
path = "{model}"
[selection]
mode = "quality"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
[outbox]
root = "{tmp_path / 'outbox'}"
[uplink]
transport = "spool"
rate_bytes_s = {RATE}
[uplink.settings]
directory = "{tmp_path / 'spool'}"
[uplink.radio]
rssi_min = {RSSI_MIN}
[service]
status_file = "{status_file}"
threads = 1
""")
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(cfg)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def status() -> dict:
        try:
            return json.loads(status_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    samples = []
    autopilot = None
    try:
        deadline = time.monotonic() + 60
        while status().get("state") != "running" and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert status().get("state") == "running", proc.stdout.read() if proc.poll() is not None else status()
        autopilot = RecordedAutopilot(SLICE, f"udpout:127.0.0.1:{port}", speed=6.0, radio=True).start()
        deadline = time.monotonic() + autopilot.duration_s + 30
        while time.monotonic() < deadline:
            budget = status().get("budget") or {}
            radio = budget.get("radio") or {}
            if radio.get("updates"):
                samples.append((radio["updates"], radio["rssi"], radio["txbuf"], radio["slowdown_ms"],
                                budget["rate_bytes_s"]))
            if autopilot.join(0) and samples and samples[-1][0] == len(msgs) and \
                    abs(samples[-1][4] - RATE * 1000 / 1200) < 1.0:
                break
            time.sleep(0.1)
    finally:
        if autopilot is not None:
            autopilot.stop()
        proc.terminate()
        out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, out

    assert samples, "the daemon never reported a RADIO_STATUS"
    rssis = {m.rssi for m in msgs}
    assert all(rssi in rssis and txbuf == 100 for _, rssi, txbuf, _, _ in samples)  # the log's radio, as sent
    healthy = [s for s in samples if s[0] <= first_weak]
    assert healthy and all(slowdown == 0 and rate == RATE for *_, slowdown, rate in healthy)
    # rssi below the floor: ArduPilot's +20 ms per report, the budget scaled by 1000 / (1000 + slowdown)
    assert max(s[3] for s in samples) >= 400
    assert min(s[4] for s in samples) <= RATE * 1000 / 1400 + 1.0
    # the radio recovers: -40 ms per report back to 200 ms by the last one, and the budget follows
    last = samples[-1]
    assert last[0] == len(msgs) and last[3] == 200
    assert last[4] == pytest.approx(RATE * 1000 / 1200, abs=1.0)
