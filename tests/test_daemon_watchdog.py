"""WATCHDOG=1 goes to systemd only while frames flow: a live stream that dies stops the pings
(so systemd's WatchdogSec restarts the service) while STATUS keeps saying why."""

from __future__ import annotations

import functools
import http.server
import threading
import time


import pytest

from edge.daemon.config import parse_config
from edge.daemon.service import Daemon
from edge.sdnotify import Notifier

from helpers import NotifySocket, need_file

MOTION = "videos/pexels_sample_video_for_motion.mp4"


@pytest.mark.slow
def test_watchdog_only_while_frames_flow(tmp_path, monkeypatch, shared_data):
    motion = need_file(shared_data / MOTION)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(motion.parent))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/{motion.name}"
    cfg = parse_config({
        "camera": {"source": url, "buffer": 4, "backoff_max_s": 0.5},
        "selection": {"mode": "quality"},       # no model needed for this
        "mavlink": {"enabled": False},
        "outbox": {"root": str(tmp_path / "outbox")},
        "service": {"status_file": str(tmp_path / "status.json"), "stall_s": 1.0},
    })
    monkeypatch.setenv("WATCHDOG_USEC", "400000")  # ping every 0.2 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    fake = NotifySocket()
    d = Daemon(cfg, notifier=Notifier(fake.name))
    d.setup()
    rc: list[int] = []
    runner = threading.Thread(target=lambda: rc.append(d.run()), daemon=True)
    runner.start()
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (fake.has("READY", "1") and fake.has("WATCHDOG", "1")):
            time.sleep(0.05)
        assert fake.has("READY", "1") and fake.has("WATCHDOG", "1")
        # The stream dies: the server goes away, reconnects are refused.
        server.shutdown()
        server.server_close()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and d.state != "stalled (no frames)":
            time.sleep(0.1)
        assert d.state == "stalled (no frames)"
        assert not d.healthy()
        n_wd = sum("WATCHDOG" in m for m in fake.messages)
        n_status = sum("STATUS" in m for m in fake.messages)
        time.sleep(1.5)
        assert sum("WATCHDOG" in m for m in fake.messages) == n_wd  # no pings while stalled
        assert sum("STATUS" in m for m in fake.messages) > n_status  # but the status goes on
        assert fake.messages[-1].get("STATUS", "").startswith("stalled")
        assert d.camera.stats.read_failures > 0 and not d.camera.stats.connected
    finally:
        d.request_stop("test")
        runner.join(30)
        fake.close()
    assert rc == [0]
