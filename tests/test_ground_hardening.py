"""edge-ground survives any message and any client (issue 19), tried with clients we did not write.

* MQTT: mosquitto_pub as the attacker (metadata nested 5000 deep, NaN/Infinity), a locked
  ground.db, a persistent session that redelivers after a restart; the drone's real uplink must
  still get through.
* HTTP: curl and raw sockets: 400/500 answers instead of dropped connections, a slowloris that
  trickles a byte at a time, 150 clients at once, per-address and global caps, /healthz.
* A receiver thread that dies anyway makes edge-ground exit non-zero; bad flags exit 2 in one line.

Every test here is a row of docs/reliability.md.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import pytest

from edge.outbox import Outbox, OutboxConfig, make_transport
from edge.outbox import envelope as env_mod
from edge.outbox.transports.http import CONTENT_TYPE
from ground.mqtt import GroundMQTTSubscriber
from ground.store import QUARANTINE_DIR, GroundStore

from helpers import REPO, Ground, Mosquitto, drain_all, free_port, ground_db, raw_envelope, wait_for, wait_port

MOSQUITTO_PUB = "/usr/bin/mosquitto_pub"
CURL = "/usr/bin/curl"
_SHA = hashlib.sha256(b"\xff\xd8x").hexdigest().encode()  # of raw_envelope's default payload


def _header(item_id: str, created: bytes = b"1.0", priority: bytes = b"1.0", meta: bytes = b"{}") -> bytes:
    return (b'{"id": "%s", "vehicle": "uav1", "created": %s, "priority": %s, "content_type": "image/jpeg",'
            b' "payload_bytes": 3, "payload_sha256": "%s", "meta": %s}'
            % (item_id.encode(), created, priority, _SHA, meta))


# What the issue tried: metadata nested 5000 deep (RecursionError), NaN and Infinity (written into
# .json files that are not JSON), 1e999 (parses to inf), an integer of 5000 digits (ValueError).
HOSTILE = {"deep": _header("deep", meta=b"[" * 5000 + b"]" * 5000), "nan": _header("nan", priority=b"NaN"),
           "inf": _header("inf", created=b"Infinity"), "big": _header("big", created=b"1e999"),
           "bigint": _header("bigint", meta=b'{"n": ' + b"9" * 5000 + b"}")}


def need(path: str) -> str:
    if not os.path.exists(path):
        pytest.skip(f"{path} not installed (scripts/system-packages.txt)")
    return path


def mosquitto_pub(port: int, topic: str, payload: bytes) -> None:
    subprocess.run([need(MOSQUITTO_PUB), "-h", "127.0.0.1", "-p", str(port), "-q", "1", "-t", topic, "-s"],
                   input=payload, check=True, timeout=20)


def curl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([need(CURL), "-sS", "--max-time", "20", *args], capture_output=True, timeout=30)


def post_with_curl(url: str, body_file, item_id: str, *extra: str) -> tuple[int | None, str, int]:
    """-> (HTTP status or None when the connection was dropped, body, curl's exit code)."""
    r = curl("-o", "-", "-w", "\n%{http_code}", "-H", f"Content-Type: {CONTENT_TYPE}", "-H", f"X-Item-Id: {item_id}",
             "--data-binary", f"@{body_file}", *extra, url)
    text = r.stdout.decode(errors="replace")
    body, _, code = text.rpartition("\n")
    return (int(code) if code.strip().isdigit() and code.strip() != "000" else None), body, r.returncode


def uplink_box(tmp_path, name: str = "box") -> Outbox:
    return Outbox(OutboxConfig(root=str(tmp_path / name), vehicle="uav1", min_free_bytes=0))


def stored_ids(root) -> set[str]:
    with ground_db(root) as db:
        return {r[0] for r in db.execute("SELECT id FROM keyframes")}


def no_json_file_is_invalid(root) -> None:
    for dirpath, _, names in os.walk(root):
        for n in names:
            if n.endswith(".json"):
                with open(os.path.join(dirpath, n)) as f:
                    json.load(f, parse_constant=lambda c: pytest.fail(f"{n} holds {c}: not JSON"))


# -- MQTT ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_poison_mqtt_message_does_not_stop_reception_even_after_a_restart(tmp_path):
    broker = Mosquitto(tmp_path).start()
    root = tmp_path / "ground"
    ground = Ground(root, mqtt_port=broker.port).start()
    try:
        # The attacker publishes (QoS 1, so the broker's session for edge-ground holds them while it is down).
        for name, header in HOSTILE.items():
            mosquitto_pub(broker.port, f"edge/uav1/keyframes/{name}", raw_envelope(header))
        box = uplink_box(tmp_path)
        first = box.enqueue(b"\xff\xd8first", priority=1.0).id
        drain_all(box, make_transport("mqtt", {"host": "127.0.0.1", "port": broker.port}))
        assert first in stored_ids(root)
        ground.kill()  # down, with the poison possibly still queued for its persistent session
        for name, header in HOSTILE.items():
            mosquitto_pub(broker.port, f"edge/uav1/keyframes/{name}", raw_envelope(header))
        ground.start()
        second = box.enqueue(b"\xff\xd8second", priority=1.0).id
        drain_all(box, make_transport("mqtt", {"host": "127.0.0.1", "port": broker.port}))
        assert stored_ids(root) == {first, second}
        assert ground.proc.poll() is None
        no_json_file_is_invalid(root)
        box.close()
    finally:
        ground.stop()
        broker.stop()


@pytest.fixture
def locked_store(tmp_path):
    """A ground store whose ground.db another process holds locked (as `sqlite3 ground.db` with an
    open write transaction would); the store's busy wait is cut to 0.2 s to keep the test short."""
    store = GroundStore(tmp_path / "ground", max_attempts=3)
    store._db.execute("PRAGMA busy_timeout=200")
    holder = sqlite3.connect(tmp_path / "ground" / "ground.db", isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    yield store, holder
    if holder.in_transaction:
        holder.execute("ROLLBACK")
    holder.close()
    store.close()


@pytest.mark.slow
def test_a_locked_database_costs_retries_not_the_mqtt_thread_and_is_quarantined_after_3(tmp_path, locked_store):
    store, holder = locked_store
    broker = Mosquitto(tmp_path).start()
    sub = GroundMQTTSubscriber(store, "127.0.0.1", broker.port, client_id="ground-locked")
    sub.start()
    try:
        assert sub.connected.wait(10)
        acks = []
        import paho.mqtt.client as mqtt

        watcher = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="ack-watcher")
        watcher.on_message = lambda c, u, m: acks.append((m.topic, json.loads(m.payload)))
        watcher.connect("127.0.0.1", broker.port)
        watcher.subscribe("edge/+/keyframes/+/ack", qos=1)
        watcher.loop_start()
        blob = env_mod.encode(env_mod.Envelope("locked1", "uav1", time.time(), 1.0, b"\xff\xd8locked"))
        for attempt in (1, 2):  # the drone resends after each missing ack
            mosquitto_pub(broker.port, "edge/uav1/keyframes/locked1", blob)
            wait_for(lambda: store.failures >= attempt, 20, f"failure {attempt} counted")
        assert sub.alive and not acks
        holder.execute("ROLLBACK")  # the lock goes: the next resend is stored and acked
        mosquitto_pub(broker.port, "edge/uav1/keyframes/locked1", blob)
        wait_for(lambda: acks, 20, "the ack")
        assert acks[-1][1] == {"id": "locked1", "duplicate": False} and store.ids() == ["locked1"]
        # A message that keeps failing is kept aside after 3 attempts, and acked.
        holder.execute("BEGIN EXCLUSIVE")
        stuck = env_mod.encode(env_mod.Envelope("stuck1", "uav1", time.time(), 1.0, b"\xff\xd8stuck"))
        for _ in range(3):
            mosquitto_pub(broker.port, "edge/uav1/keyframes/stuck1", stuck)
        wait_for(lambda: len(acks) == 2, 30, "the quarantine ack")
        assert acks[-1][1] == {"id": "stuck1", "duplicate": False, "quarantined": True}
        kept = sorted(os.listdir(tmp_path / "ground" / QUARANTINE_DIR))
        assert len(kept) == 2 and (tmp_path / "ground" / QUARANTINE_DIR / kept[1]).read_bytes() == stuck
        assert json.loads((tmp_path / "ground" / QUARANTINE_DIR / kept[0]).read_text())["id"] == "stuck1"
        assert sub.alive
        watcher.loop_stop()
    finally:
        sub.stop()
        broker.stop()


@pytest.mark.slow
def test_a_receiver_thread_that_dies_anyway_makes_edge_ground_exit_1(tmp_path, monkeypatch):
    """A bug outside the guarded handler (here: in the callback itself) ends paho's loop; edge-ground
    must notice and exit non-zero, not stay up and "ready" receiving nothing."""
    from ground import cli

    broker = Mosquitto(tmp_path).start()

    def broken(self, client, userdata, msg):
        raise RuntimeError("a bug in the handler")

    monkeypatch.setattr(GroundMQTTSubscriber, "_on_message", broken)
    done = threading.Event()

    def publish_until_done():
        while not done.wait(0.5):  # until edge-ground has subscribed and taken one
            mosquitto_pub(broker.port, "edge/uav1/keyframes/x", b"x")

    threading.Thread(target=publish_until_done, daemon=True).start()
    timer = threading.Timer(30, lambda: os.kill(os.getpid(), signal.SIGTERM))  # the old code never returns
    timer.start()
    try:
        rc = cli.main(["--root", str(tmp_path / "g"), "--mqtt", f"127.0.0.1:{broker.port}", "--client-id", "dies"])
    finally:
        done.set()
        timer.cancel()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        broker.stop()
    assert rc == 3  # a runtime failure (docs/cli.md): systemd restarts it


# -- HTTP --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_http_answers_400_for_hostile_metadata_and_writes_nothing_invalid(tmp_path, serve, name):
    srv = serve()
    body = tmp_path / "body"
    body.write_bytes(raw_envelope(HOSTILE[name]))
    code, text, _ = post_with_curl(srv.url, body, name)
    assert code == 400, text
    assert "envelope" in json.loads(text)["error"]
    assert srv.store.count() == 0
    no_json_file_is_invalid(srv.store.root)


def test_envelope_decoding_caps_depth_and_refuses_non_finite_numbers():
    ok = {"id": "a", "vehicle": "v", "meta": {"pose": [[1.0, 2.0], {"q": [0.1] * 4}]}}
    assert env_mod.decode_header(raw_envelope(ok))[0]["meta"]["pose"][1]["q"] == [0.1] * 4
    nested: object = 1
    for _ in range(env_mod.MAX_DEPTH):
        nested = [nested]
    with pytest.raises(env_mod.EnvelopeError, match="deeper than"):
        env_mod.decode_header(raw_envelope({"id": "a", "vehicle": "v", "meta": {"x": nested}}))
    for text in (b'{"id": "a", "vehicle": "v", "p": NaN}', b'{"id": "a", "vehicle": "v", "p": -Infinity}',
                 b'{"id": "a", "vehicle": "v", "p": 1e400}'):
        with pytest.raises(env_mod.EnvelopeError, match="strict JSON"):
            env_mod.decode_header(raw_envelope(text))
    assert not env_mod.valid_name("uav3\n") and env_mod.valid_name("uav3")


@pytest.mark.slow
def test_http_answers_500_while_the_database_is_locked_then_quarantines(tmp_path, serve, locked_store):
    store, holder = locked_store
    srv = serve(store)
    body = tmp_path / "body"
    body.write_bytes(env_mod.encode(env_mod.Envelope("lk1", "uav1", time.time(), 1.0, b"\xff\xd8locked")))
    for attempt in (1, 2):
        code, text, rc = post_with_curl(srv.url, body, "lk1")
        assert code == 500 and "database is locked" in json.loads(text)["error"], (code, text, rc)
    code, text, _ = post_with_curl(srv.url, body, "lk1")
    assert code == 200 and json.loads(text) == {"id": "lk1", "duplicate": False, "quarantined": True}
    holder.execute("ROLLBACK")
    body.write_bytes(env_mod.encode(env_mod.Envelope("ok1", "uav1", time.time(), 1.0, b"\xff\xd8fine")))
    code, text, _ = post_with_curl(srv.url, body, "ok1")
    assert code == 200 and json.loads(text)["id"] == "ok1" and store.ids() == ["ok1"]


def test_an_unexpected_error_is_a_500_answer_not_a_dropped_connection(tmp_path, serve, monkeypatch):
    srv = serve()
    monkeypatch.setattr(GroundStore, "count", lambda self: 1 // 0)  # a bug in a GET route
    r = curl("-o", "-", "-w", "\n%{http_code}", srv.url.replace("/v1/keyframes", "/v1/health"))
    body, _, code = r.stdout.decode().rpartition("\n")
    assert code == "500" and "ZeroDivisionError" in json.loads(body)["error"], r


def _slow_client(ip: str, port: int, stop: threading.Event, results: dict) -> None:
    """Slowloris: a request that never ends, one byte every 0.3 s (well inside the per-read timeout)."""
    s = socket.socket()
    s.bind((ip, 0))
    s.settimeout(10)
    try:
        s.connect(("127.0.0.1", port))
        s.settimeout(0.3)
        request = b"POST /v1/keyframes HTTP/1.1\r\nHost: x\r\nContent-Type: " + CONTENT_TYPE.encode() + \
            b"\r\nContent-Length: 100000\r\n\r\n" + b"x" * 100000
        for i in range(len(request)):
            if stop.is_set():
                break
            try:
                got = s.recv(4096)
            except socket.timeout:
                got = None
            if got is not None:  # an answer (the 503 of a cap) or the server's close (b"")
                results[s.getsockname()] = got
                return
            s.send(request[i:i + 1])
        results[s.getsockname()] = None  # still open when the test ended
    except OSError as e:
        results[s.getsockname() if s.fileno() >= 0 else (ip, id(s))] = f"error {e.errno}".encode()
    finally:
        s.close()


def _threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("Threads:"))


@pytest.mark.slow
def test_slowloris_and_150_clients_are_capped_and_cut_at_the_deadline(tmp_path):
    port = free_port()
    ground = Ground(tmp_path / "g", http_port=port, extra_args=(
        "--max-connections", "20", "--max-per-ip", "4", "--request-deadline", "8")).start()
    stop = threading.Event()
    results: dict = {}
    try:
        idle_threads = _threads(ground.proc.pid)
        # One address opens 6: 4 are served, 2 get 503 at once.
        same = [threading.Thread(target=_slow_client, args=("127.0.0.2", port, stop, results)) for _ in range(6)]
        for t in same:
            t.start()
        wait_for(lambda: sum(1 for v in results.values() if v and v.startswith(b"HTTP/1.1 503")) >= 2, 20,
                 "two 503s for the fifth and sixth connection from 127.0.0.2")
        # 150 clients from 150 addresses: at most 20 connections (threads) at once, the rest 503.
        many = [threading.Thread(target=_slow_client, args=(f"127.0.1.{i + 1}", port, stop, results))
                for i in range(150)]
        for t in many:
            t.start()
        wait_for(lambda: len(results) >= 136, 30, "the clients beyond the global cap refused")
        assert _threads(ground.proc.pid) <= idle_threads + 20
        refused = [v for v in results.values() if v and v.startswith(b"HTTP/1.1 503")]
        assert not [v for v in results.values() if v and v.startswith(b"error")], results
        assert len(refused) >= 156 - 20  # all connect well within the 8 s deadline: 20 served, the rest refused
        # The per-request deadline ends every trickling connection although each byte came in time...
        wait_for(lambda: len(results) == 156, 40, "every slow client answered (503) or cut off at the deadline")
        assert all(v is not None for v in results.values())
        # ...and the receiver answers again, /healthz included, with curl from yet another address.
        r = curl("-o", "-", "-w", "\n%{http_code}", "--interface", "127.0.0.9", f"http://127.0.0.1:{port}/healthz")
        body, _, code = r.stdout.decode().rpartition("\n")
        report = json.loads(body)
        assert code == "200" and report["status"] == "ok" and report["refused_connections"] >= 130
        assert report["deadline_closed"] >= 4
        assert ground.proc.poll() is None
    finally:
        stop.set()
        for t in same + many:
            t.join(5)
        ground.stop()


@pytest.mark.slow
def test_healthz_follows_a_broker_outage_and_keyframes_wait_on_the_drone(tmp_path):
    broker = Mosquitto(tmp_path).start()
    http_port = free_port()
    root = tmp_path / "g"
    ground = Ground(root, http_port=http_port, mqtt_port=broker.port).start()
    health = f"http://127.0.0.1:{http_port}/healthz"

    def healthz() -> tuple[str, dict]:
        r = curl("-o", "-", "-w", "\n%{http_code}", health)
        body, _, code = r.stdout.decode().rpartition("\n")
        return code, json.loads(body)

    try:
        wait_for(lambda: healthz()[0] == "200", 20, "healthz 200 once subscribed")
        assert healthz()[1]["mqtt"] == "connected"
        broker.kill()
        wait_for(lambda: healthz()[0] == "503", 20, "healthz 503 while the broker is down")
        report = healthz()[1]
        assert report["status"] == "degraded" and report["mqtt"] == "disconnected"
        box = uplink_box(tmp_path)
        ids = {box.enqueue(b"\xff\xd8" + bytes([i]) * 100, priority=1.0).id for i in range(3)}
        broker.start()
        wait_for(lambda: healthz()[0] == "200", 30, "healthz 200 after the broker is back")
        drain_all(box, make_transport("mqtt", {"host": "127.0.0.1", "port": broker.port}), timeout=30)
        assert stored_ids(root) == ids and box.stats().items == 0
        box.close()
    finally:
        ground.stop()
        broker.stop()


# -- the command line ----------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("args, says", [
    (["--http", "127.0.0.1:99999"], "--http must be HOST:PORT with a port in 0..65535"),
    (["--http", "8080"], "--http must be HOST:PORT"),
    (["--mqtt", "127.0.0.1:0"], "--mqtt must be HOST:PORT with a port in 1..65535"),
    (["--http", "127.0.0.1:0", "--rate", "-5"], "--rate must be a finite number >= 0"),
    (["--http", "127.0.0.1:0", "--rate", "nan"], "--rate must be a finite number >= 0"),
    (["--http", "127.0.0.1:0", "--burst", "inf"], "--burst must be a finite number >= 1"),
    (["--http", "127.0.0.1:0", "--rate", "fast"], "argument --rate: invalid float value"),
    (["--http", "127.0.0.1:0", "--max-per-ip", "0"], "--max-per-ip must be a finite number >= 1"),
    (["--mqtt", "192.0.2.7:1883", "--mqtt-username", "ground"], "turn TLS on (--mqtt-ca CA.pem)"),
])
def test_bad_values_get_one_line_and_exit_2(tmp_path, args, says):
    r = subprocess.run([sys.executable, "-m", "ground", "--root", str(tmp_path / "g"), *args], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and says in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "g").exists()


def test_mqtt_login_without_tls_is_refused_for_any_broker_but_loopback(tmp_path):
    from helpers import secret_file

    pw = secret_file(tmp_path / "pw", "secret")
    for host in ("10.0.0.7", "ground.example", "192.168.1.20"):
        with pytest.raises(ValueError) as e:
            make_transport("mqtt", {"host": host, "vehicle": "uav1", "username": "uav1", "password_file": str(pw)})
        assert f"to {host} in clear" in str(e.value) and "mqtt.ca_file" in str(e.value) and "\n" not in str(e.value)
    for host in ("127.0.0.1", "localhost", "::1"):
        make_transport("mqtt", {"host": host, "vehicle": "uav1", "username": "uav1", "password_file": str(pw)})
    make_transport("mqtt", {"host": "10.0.0.7", "vehicle": "uav1"})  # no login: nothing to leak


def test_quarantined_messages_stay_out_of_the_vehicle_namespace(tmp_path):
    store = GroundStore(tmp_path / "g")
    blob = env_mod.encode(env_mod.Envelope("x1", QUARANTINE_DIR, time.time(), 1.0, b"\xff\xd8x"))
    with pytest.raises(env_mod.EnvelopeError, match="reserved"):
        store.store(blob, "http")
    assert store.count() == 0 and not (tmp_path / "g" / QUARANTINE_DIR).exists()
    store.close()
