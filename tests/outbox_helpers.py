"""Helpers for the outbox tests: a loopback Mosquitto, an edge-ground subprocess, JPEG makers,
and (run as a script) the writer that the kill -9 test shoots."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listening on 127.0.0.1:{port} after {timeout} s")


class Mosquitto:
    """A Debian mosquitto broker on a loopback port; stop() and start() again on the same port."""

    def __init__(self, workdir: Path, port: int | None = None):
        if MOSQUITTO is None:
            raise RuntimeError("mosquitto binary not found")
        self.port = port or free_port()
        self.conf = workdir / f"mosquitto-{self.port}.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Mosquitto":
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        wait_port(self.port)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(10)
            self.proc = None


class Ground:
    """edge-ground as a subprocess (so the tests can kill it like a real outage)."""

    def __init__(self, root: Path, http_port: int | None = None, mqtt_port: int | None = None,
                 extra_args: tuple[str, ...] = ()):
        self.root, self.http_port, self.mqtt_port = root, http_port, mqtt_port
        self.extra_args = list(extra_args)
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}/v1/keyframes"

    def start(self) -> "Ground":
        cmd = [sys.executable, "-m", "ground", "--root", str(self.root)]
        if self.http_port is not None:
            cmd += ["--http", f"127.0.0.1:{self.http_port}"]
        if self.mqtt_port is not None:
            cmd += ["--mqtt", f"127.0.0.1:{self.mqtt_port}"]
        cmd += self.extra_args
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline()
        if "ready" not in line:
            raise RuntimeError(f"edge-ground did not start: {line!r}")
        if self.http_port is not None:
            wait_port(self.http_port)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(10)
            self.proc = None

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
            self.proc = None


def ground_db(root: Path):
    import sqlite3

    return sqlite3.connect(root / "ground.db", timeout=10)


def jpeg(rng, w: int = 160, h: int = 120, quality: int = 90) -> bytes:
    """A JPEG of noise (rng: a numpy Generator): large for its size, which is what the budget tests want."""
    import cv2
    import numpy as np

    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def writer(root: str, seed: int) -> None:
    """Enqueue forever, printing 'ACK <id> <sha256 of payload> <evicted ids>' after each enqueue returns;
    every third round also ack the head of the queue, printing 'DONE <id>' after ack() returns."""
    sys.path.insert(0, str(REPO))
    from edge.outbox import Outbox, OutboxConfig

    import random

    rnd = random.Random(seed)  # no numpy here: a light writer starts fast, so 50 cycles stay quick
    box = Outbox(OutboxConfig(root=root, max_items=40, max_bytes=64 << 20, min_free_bytes=0))
    print("READY", flush=True)
    n = 0
    while True:
        # Payloads of 20-400 kB make the kill land inside writes as well as between them.
        size = rnd.randrange(20_000, 400_000)
        payload = b"\xff\xd8" + rnd.randbytes(size)
        r = box.enqueue(payload, {"n": n, "seed": seed}, priority=float(rnd.randrange(0, 5)))
        if r.stored:
            print(f"ACK {r.id} {hashlib.sha256(payload).hexdigest()} {' '.join(r.evicted)}", flush=True)
        if n % 3 == 2:
            # Play the uplink too: the ground acked the item at the head of the queue.
            head = box.next_ready()
            if head is not None and box.ack([head.id]):
                print(f"DONE {head.id}", flush=True)
        n += 1


if __name__ == "__main__":
    if sys.argv[1] == "writer":
        writer(sys.argv[2], int(sys.argv[3]))


def wait_for(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
