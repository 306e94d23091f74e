"""The tests' shared helpers (test modules import from here, never from each other).

* processes and sockets: free ports, a loopback Mosquitto (plain and with TLS, passwords and an
  ACL), edge-ground as a subprocess, a fake systemd notify socket;
* data: JPEGs of noise, a textured panorama to pan over, an ICDAR-layout folder, synthetic
  .tlog flights, a tiny ONNX "segmenter" whose text class is pure red;
* security: a throwaway CA (openssl) and secret files with the right mode;
* a real browser: Debian's headless Chromium driven over the DevTools protocol (no driver package);
* and (run as a script) the outbox writer that the kill -9 test shoots.
"""

from __future__ import annotations

import contextlib
import getpass
import hashlib
import json
import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

import pytest

# numpy, cv2 and edge are imported where used: the writer runs as a script, 50 times
# in the kill -9 test, and must start fast.

REPO = Path(__file__).resolve().parents[1]
MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None)


def need_file(path: Path) -> Path:
    """``path`` (under the ``shared_data`` fixture's folder), or skip the test when it is absent."""
    if not path.exists():
        pytest.skip(f"shared data not present: {path}")
    return path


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


class Subprocess:
    """A helper process the tests start, then stop (SIGTERM) or kill (an outage) and start again."""

    proc: subprocess.Popen | None = None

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


class Mosquitto(Subprocess):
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


class Ground(Subprocess):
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
        cmd = [sys.executable, "-m", "ground", "-o", str(self.root)]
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


def poll(cond, timeout: float = 5.0, step: float = 0.02) -> bool:
    """True as soon as ``cond()`` is, else False after ``timeout`` s (for ``assert poll(...), detail``)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


def wait_for(cond, timeout: float, what: str) -> None:
    if not poll(cond, timeout, 0.05):
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# -- envelopes as an attacker writes them ------------------------------------------------------

def raw_envelope(header: dict | bytes, payload: bytes = b"\xff\xd8x") -> bytes:
    """An envelope with a hand-written header (bypasses the encoder's checks, as an attacker would):
    a dict is completed with valid fields and JSON-encoded; bytes are the header text as is."""
    import struct

    from edge.outbox import envelope as env_mod

    if isinstance(header, dict):
        h = {"created": 1.0, "priority": 0.0, "content_type": "image/jpeg", "payload_bytes": len(payload),
             "payload_sha256": hashlib.sha256(payload).hexdigest(), "meta": {}, **header}
        header = json.dumps(h).encode()
    return env_mod.MAGIC + struct.pack(">I", len(header)) + header + payload


# -- disks: a size-capped filesystem to fill ---------------------------------------------------

@contextlib.contextmanager
def small_tmpfs(tmp_path: Path, size: str = "4m"):
    """A tmpfs of ``size`` mounted under ``tmp_path`` (needs root / CAP_SYS_ADMIN, else the test skips)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a size-capped tmpfs here (needs root / CAP_SYS_ADMIN): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill_disk(path: Path) -> None:
    """Another writer takes every free byte (as a full SD card would have it)."""
    import errno

    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        chunk = b"\0" * 65536
        while True:
            try:
                if os.write(fd, chunk) < len(chunk):
                    chunk = b"\0" * 512  # the last few blocks
            except OSError as e:
                assert e.errno == errno.ENOSPC
                if len(chunk) == 512:
                    break
                chunk = b"\0" * 512
    finally:
        os.close(fd)
    os.sync()


# -- security: a CA, secret files, a broker with TLS and an ACL --------------------------------

OPENSSL = shutil.which("openssl")
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or (
    "/usr/bin/mosquitto_passwd" if os.path.exists("/usr/bin/mosquitto_passwd") else None)


def _run(*args: str, cwd: Path) -> None:
    r = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {r.stderr.strip()}")


class TestPKI:
    """A CA (ca.crt) and leaf certificates it signs; keys are written chmod 600."""

    __test__ = False  # not a test class

    def __init__(self, d: Path, name: str = "ca"):
        if OPENSSL is None:
            raise RuntimeError("openssl not installed")
        self.dir = d
        d.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.ca = d / f"{name}.crt"
        self._ca_key = d / f"{name}.key"
        _run(OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(self._ca_key), "-out", str(self.ca), "-days", "2", "-subj", f"/CN=test {name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=d)
        os.chmod(self._ca_key, 0o600)

    def leaf(self, cn: str, server: bool = False) -> tuple[Path, Path]:
        """-> (cert, key) for CN=cn; a server certificate is valid for 127.0.0.1 and localhost."""
        key, csr, crt = self.dir / f"{cn}.key", self.dir / f"{cn}.csr", self.dir / f"{cn}.crt"
        ext = self.dir / f"{cn}.ext"
        lines = ["basicConstraints=critical,CA:FALSE", "subjectKeyIdentifier=hash", "authorityKeyIdentifier=keyid",
                 "keyUsage=critical,digitalSignature,keyEncipherment"]
        lines.append("extendedKeyUsage=serverAuth" if server else "extendedKeyUsage=clientAuth")
        if server:
            lines.append("subjectAltName=IP:127.0.0.1,DNS:localhost")
        ext.write_text("\n".join(lines) + "\n")
        _run(OPENSSL, "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={cn}", cwd=self.dir)
        _run(OPENSSL, "x509", "-req", "-in", str(csr), "-CA", str(self.ca), "-CAkey", str(self._ca_key),
             "-CAcreateserial", "-out", str(crt), "-days", "2", "-extfile", str(ext), cwd=self.dir)
        os.chmod(key, 0o600)
        return crt, key


def secret_file(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    os.chmod(path, mode)
    return path


class SecureMosquitto(Mosquitto):
    """Mosquitto on loopback with TLS only, no anonymous clients, a password file and an ACL that
    lets vehicle <u> write edge/<u>/keyframes/+ and read edge/<u>/keyframes/+/ack; user 'ground'
    reads every vehicle's keyframes and writes the acks."""

    def __init__(self, workdir: Path, pki: TestPKI, users: dict[str, str], require_certificate: bool = False):
        if MOSQUITTO is None or MOSQUITTO_PASSWD is None:
            raise RuntimeError("mosquitto / mosquitto_passwd not installed")
        super().__init__(workdir)
        crt, key = pki.leaf("localhost", server=True)
        passwd = workdir / f"passwd-{self.port}"
        passwd.write_text("")
        for user, pw in users.items():
            _run(MOSQUITTO_PASSWD, "-b", str(passwd), user, pw, cwd=workdir)
        os.chmod(passwd, 0o600)
        acl = workdir / f"acl-{self.port}"
        acl.write_text(
            "user ground\n"
            "topic read edge/+/keyframes/+\n"
            "topic write edge/+/keyframes/+/ack\n"
            "\n"
            "pattern write edge/%u/keyframes/+\n"
            "pattern read edge/%u/keyframes/+/ack\n"
        )
        os.chmod(acl, 0o600)
        self.conf.write_text(
            f"user {getpass.getuser()}\n"  # run as us: as root, mosquitto would drop to 'mosquitto'
            "per_listener_settings false\n"
            "persistence false\n"
            "allow_anonymous false\n"
            f"password_file {passwd}\n"
            f"acl_file {acl}\n"
            f"listener {self.port} 127.0.0.1\n"
            f"cafile {pki.ca}\n"
            f"certfile {crt}\n"
            f"keyfile {key}\n"
            f"require_certificate {'true' if require_certificate else 'false'}\n"
        )


# Uplink settings that drain a test queue in seconds (the real defaults pace for a radio link).
FAST = dict(rate_bytes_s=2_000_000, burst_bytes=200_000, ack_timeout_s=2.0, retry_base_s=0.2, retry_max_s=1.0,
            link_retry_max_s=0.3)


def drain_all(box, transport, timeout: float = 20) -> None:
    """Deliver everything queued in ``box`` over ``transport``; fails with the uplink's last error."""
    from edge.outbox import Uplink, UplinkConfig

    up = Uplink(box, transport, UplinkConfig(**FAST))
    try:
        assert up.drain(timeout), up.stats.last_error
    finally:
        up.stop()


# -- systemd ---------------------------------------------------------------------------------

class NotifySocket:
    """A fake systemd: an abstract-namespace datagram socket collecting notifications."""

    def __init__(self):
        self.name = f"@mininet-edge-test-{os.getpid()}-{time.monotonic_ns()}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.settimeout(0.2)
        self.messages: list[dict] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            self.messages.append(dict(line.split("=", 1) for line in data.decode().split("\n") if "=" in line))

    def has(self, key: str, value: str | None = None) -> bool:
        return any(key in m and (value is None or m[key] == value) for m in self.messages)

    def close(self):
        self._stop.set()
        self._t.join(1)
        self.sock.close()


# -- the drone install: torch made unimportable ---------------------------------------------------

# Python source that makes ``import torch`` (and torchvision) fail, as on the drone install; run it
# first in a fresh interpreter (``python -c BLOCK_TORCH + rest``).
BLOCK_TORCH = r"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "torchvision"}:
            raise ImportError(f"blocked: {name}")
        return None
sys.meta_path.insert(0, Block())
"""


# -- models and data ---------------------------------------------------------------------------

def model_metadata(width: int, height: int, classes=("background", "text"), precision="fp32") -> dict[str, str]:
    from edge.contract import (INPUT_CONTRACT, META_ARCHITECTURE, META_CLASS_NAMES, META_INPUT_HEIGHT,
                               META_INPUT_WIDTH, META_PRECISION)

    return {
        META_ARCHITECTURE: "test",
        META_CLASS_NAMES: json.dumps(list(classes)),
        META_INPUT_WIDTH: str(width),
        META_INPUT_HEIGHT: str(height),
        META_PRECISION: precision,
        **INPUT_CONTRACT.to_metadata(),
    }


def make_red_text_model(path: Path, width: int = 128, height: int = 64, metadata: dict | None = None,
                        batch: int | str = "N") -> Path:
    """A 1×1-conv "segmenter" whose text class is saturated red: deterministic ground truth for tests.

    With the contract's x/255 − 0.5 on BGR input, text logit = R − (B + G)/2 is 1.0 on pure red and
    ≤ 0 on grey/white/black, against a constant 0.5 background logit.
    """
    import numpy as np

    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    w = np.zeros((2, 3, 1, 1), np.float32)
    w[1, :, 0, 0] = [-0.5, -0.5, 1.0]  # B, G, R
    b = np.array([0.5, 0.0], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["image", "w", "b"], ["logits"])],
        "red_text",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [batch, 3, height, width])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [batch, 2, height, width])],
        [helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.ravel()),
         helper.make_tensor("b", TensorProto.FLOAT, b.shape, b)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (model_metadata(width, height) if metadata is None else metadata).items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(model, str(path))
    return path


def texture(seed: int, w: int = 900, h: int = 160) -> np.ndarray:
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 4, w // 4), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def pan(tex: np.ndarray, i: int, speed: int = 3, w: int = 160, h: int = 120) -> np.ndarray:
    import numpy as np

    x = (i * speed) % (tex.shape[1] - w)
    return np.ascontiguousarray(tex[:h, x : x + w])


def make_icdar_folder(root: Path, n: int = 3, size=(320, 200)) -> Path:
    """A small ICDAR-layout folder: grey images with white rectangles as words, one ``###``
    region per image, a BOM and a comma-containing transcription in the first file."""
    import cv2
    import numpy as np

    (root / "images").mkdir(parents=True)
    (root / "gt").mkdir()
    rng = np.random.default_rng(0)
    w, h = size
    for i in range(1, n + 1):
        img = np.full((h, w, 3), 90, np.uint8)
        lines = []
        for _ in range(2):
            x, y = int(rng.integers(0, w - 80)), int(rng.integers(0, h - 30))
            img[y:y + 20, x:x + 60] = 250
            lines.append(f"{x},{y},{x + 59},{y},{x + 59},{y + 19},{x},{y + 19},HELLO, WORLD")
        lines.append(f"{w - 40},{h - 30},{w - 10},{h - 30},{w - 10},{h - 10},{w - 40},{h - 10},###")
        cv2.imwrite(str(root / "images" / f"img_{i}.jpg"), img)
        (root / "gt" / f"gt_img_{i}.txt").write_text("\ufeff" + "\n".join(lines) + "\n", encoding="utf-8")
    return root


def write_tlog(path: Path, messages, garbage_every: int = 0) -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = random.Random(1)
    with open(path, "wb") as f:
        for i, (recv_unix, msg) in enumerate(messages):
            f.write(struct.pack(">Q", int(recv_unix * 1e6) & ~3) + msg.pack(mav))
            if garbage_every and i % garbage_every == 0:
                f.write(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))))


def synthetic_flight(t0_unix=1.7e9):
    """North at 2 m/s, yawing at 0.5 rad/s; received with 50–400 ms radio delay; one reboot at 20 s."""
    from pymavlink.dialects.v20 import common as mavlink2

    rng = random.Random(0)
    msgs = []
    for k in range(300):  # 10 Hz for 30 s
        t = k * 0.1
        boot_ms = int(t * 1000) + 5000 if t < 20 else int((t - 20) * 1000) + 1000  # reboot at t = 20 s
        delay = 0.05 + 0.35 * rng.random()
        msgs.append((t0_unix + t + delay, mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.5 * t, 0, 0, 0)))
        msgs.append((t0_unix + t + delay, mavlink2.MAVLink_local_position_ned_message(boot_ms, 2.0 * t, 0.0, -10.0, 2, 0, 0)))
    msgs.sort(key=lambda m: m[0])
    return msgs


# -- a real browser ----------------------------------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")


class Chromium:
    """Debian's headless Chromium, driven over the DevTools protocol on a pipe
    (``--remote-debugging-pipe``: JSON messages ending in NUL, on the browser's fds 3 and 4), so no
    driver package and no debugging port. :meth:`page` opens a tab in a fresh browser context,
    with its own cookies and storage: to a site, a new browser."""

    def __init__(self, workdir: Path, width: int = 1400, height: int = 900):
        if CHROMIUM is None:
            pytest.skip("chromium not installed (Debian package 'chromium', scripts/system-packages.txt)")
        import tempfile

        self.width, self.height = width, height
        profile = Path(tempfile.mkdtemp(prefix="chromium-profile-", dir=workdir))
        ours_r, chrome_w = os.pipe()
        chrome_r, ours_w = os.pipe()

        def to_fds_3_and_4():  # in the child, before exec
            a, b = os.dup(chrome_r), os.dup(chrome_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.log = profile.with_suffix(".log")
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(
                [CHROMIUM, *CHROMIUM_FLAGS, "--remote-debugging-pipe", f"--user-data-dir={profile}",
                 f"--window-size={width},{height}", "about:blank"],
                pass_fds=(3, 4), preexec_fn=to_fds_3_and_4, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=log)
        os.close(chrome_r)
        os.close(chrome_w)
        self._r, self._w = ours_r, ours_w
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []

    def call(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30.0) -> dict:
        import select

        self._id += 1
        mid = self._id
        msg = {"id": mid, "method": method, "params": params or {}, **({"sessionId": session} if session else {})}
        data = json.dumps(msg).encode() + b"\0"
        while data:
            data = data[os.write(self._w, data):]
        end = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, _, self._buf = self._buf.partition(b"\0")
                m = json.loads(raw)
                if m.get("id") == mid:
                    if "error" in m:
                        raise RuntimeError(f"chromium {method}: {m['error'].get('message')}")
                    return m.get("result", {})
                self.events.append(m)
            ready, _, _ = select.select([self._r], [], [], max(0.0, end - time.monotonic()))
            if not ready:
                raise TimeoutError(f"chromium did not answer {method} within {timeout} s")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError(f"chromium exited: {self.log.read_text(errors='replace')[-800:]}")
            self._buf += chunk

    def page(self) -> "BrowserPage":
        ctx = self.call("Target.createBrowserContext")["browserContextId"]
        target = self.call("Target.createTarget", {"url": "about:blank", "browserContextId": ctx})["targetId"]
        return BrowserPage(self, self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


class BrowserPage:
    """One tab: navigate, run script, wait for a condition, click with the mouse, screenshot."""

    def __init__(self, browser: Chromium, session: str):
        self.browser, self.session = browser, session
        for domain in ("Page", "Runtime", "Network", "Log"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": browser.width, "height": browser.height, "deviceScaleFactor": 1, "mobile": False})

    def call(self, method: str, params: dict | None = None, timeout: float = 30.0) -> dict:
        return self.browser.call(method, params, self.session, timeout)

    def goto(self, url: str, timeout: float = 30.0) -> None:
        from urllib.parse import urlsplit

        origin = "{0.scheme}://{0.netloc}".format(urlsplit(url))
        self.call("Page.navigate", {"url": url})
        self.wait(f"location.origin === {json.dumps(origin)} && document.readyState === 'complete'", timeout,
                  f"{origin} to load")

    def eval(self, expression: str, timeout: float = 30.0):
        r = self.call("Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True},
                      timeout)
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            raise RuntimeError(f"page script failed: {d.get('exception', {}).get('description') or d.get('text')}")
        return r["result"].get("value")

    def wait(self, expression: str, timeout: float = 20.0, what: str | None = None):
        end = time.monotonic() + timeout
        while True:
            value = self.eval(expression)
            if value:
                return value
            if time.monotonic() > end:
                raise TimeoutError(f"waited {timeout:g} s for {what or expression}; it is {value!r}")
            time.sleep(0.1)

    def click(self, selector: str) -> None:
        """A real mouse click (move, press, release) on the middle of the first match of ``selector``."""
        at = self.eval(f"""(() => {{ const e = document.querySelector({json.dumps(selector)});
            if (!e) return null; e.scrollIntoView({{block: "center"}}); const r = e.getBoundingClientRect();
            return [r.left + r.width / 2, r.top + r.height / 2]; }})()""")
        if at is None:
            raise LookupError(f"nothing on the page matches {selector!r}")
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": at[0], "y": at[1], "button": "left",
                                                   "buttons": 1 if kind == "mousePressed" else 0, "clickCount": 1})

    def type_into(self, selector: str, text: str) -> None:
        self.eval(f"document.querySelector({json.dumps(selector)}).focus()")
        self.call("Input.insertText", {"text": text})

    def press(self, key: str) -> None:
        for kind in ("keyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", {"type": kind, "key": key, "code": key})

    def screenshot(self, path: Path) -> Path:
        import base64

        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"]))
        return path

    def _events(self, method: str) -> list[dict]:
        return [e["params"] for e in self.browser.events if e.get("sessionId") == self.session and e.get("method") == method]

    @property
    def requests(self) -> list[str]:
        """Every URL this tab asked for (Network.requestWillBeSent)."""
        return [p["request"]["url"] for p in self._events("Network.requestWillBeSent")]

    @property
    def errors(self) -> list[str]:
        """Script exceptions and the browser's error log (failed loads, CSP violations)."""
        return ([p["exceptionDetails"].get("text", "") + " " + str(p["exceptionDetails"].get("exception", {})
                                                                     .get("description", ""))
                 for p in self._events("Runtime.exceptionThrown")]
                + [f"{p['entry'].get('source')}: {p['entry'].get('text')} {p['entry'].get('url', '')}"
                   for p in self._events("Log.entryAdded") if p["entry"].get("level") == "error"])


if __name__ == "__main__":
    if sys.argv[1] == "writer":
        writer(sys.argv[2], int(sys.argv[3]))
