"""edge-ground: the receiving end. Stores keyframes and metadata on the ground and acks them.

Receivers: an HTTP server (POST the envelope to /v1/keyframes, a 200 JSON answer is the ack)
and an MQTT subscriber (``<p>/+/keyframes/+``; the ack is published to ``.../<id>/ack``).
Both feed one :class:`GroundStore`, which de-duplicates by item id: a repeated id is acked
again (the drone may have missed the first ack) but stored once.

Layout under ``root``: ``<vehicle>/<id>.jpg`` and ``<vehicle>/<id>.json`` (header + receipt),
and ``ground.db`` (index of keyframes and a log of every arrival, duplicates included).

Who gets in (docs/security.md): the HTTP receiver can require a bearer token per vehicle
(``--token-file``) and/or a client certificate (``--tls-cert/--tls-key --client-ca``); the
vehicle a token or certificate names is the only vehicle it may deliver for. Every request is
checked for path, rate (per vehicle), content type and size before its body is read, and every
envelope header (HTTP and MQTT) against a JSON schema before anything is written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import signal
import socket
import sqlite3
import ssl
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from edge.durable import is_disk_full, write_atomic
from edge.outbox import envelope as env_mod
from edge.outbox.envelope import NAME_PATTERN
from edge.outbox.transports.http import CONTENT_TYPE
from edge.outbox.transports.mqtt import MQTTSecurity, ack_topic, connect_error, new_client, parse_topic
from edge.security.secrets import SecretFileError
from edge.security.tls import TLSConfigError, server_context

from .receiver import HeaderInvalid, RateLimiter, TokenTable, check_header

__all__ = ["GroundStore", "GroundHTTPServer", "GroundMQTTSubscriber", "main", "GroundDiskFull", "GroundRefused"]

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 16 << 20  # default request size limit; a keyframe envelope is well under 1 MB
_NAME = re.compile(NAME_PATTERN)


class GroundDiskFull(OSError):
    pass


class GroundRefused(ValueError):
    """An envelope this sender may not store (HTTP status in ``code``: 403 or 409)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class GroundStore:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.root / "ground.db", isolation_level=None, check_same_thread=False,
                                   timeout=10.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # we ack only what is durable
        self._db.executescript(
            """
            CREATE TABLE IF NOT EXISTS keyframes(
                id TEXT PRIMARY KEY, vehicle TEXT NOT NULL, created REAL, priority REAL,
                received REAL NOT NULL, nbytes INTEGER NOT NULL, via TEXT NOT NULL,
                duplicates INTEGER NOT NULL DEFAULT 0);
            CREATE TABLE IF NOT EXISTS arrivals(
                seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL, t REAL NOT NULL,
                nbytes INTEGER NOT NULL, duplicate INTEGER NOT NULL, via TEXT NOT NULL);
            """
        )

    def store(self, blob: bytes, via: str, vehicle: str | None = None,
              item_id: str | None = None) -> tuple[env_mod.Envelope, bool]:
        """Verify and store one envelope; returns (envelope, was_duplicate).

        ``vehicle``/``item_id``: what the sender is authenticated as / the id it addressed; an
        envelope claiming anything else is refused (GroundRefused 403). An id already stored for
        another vehicle is refused (409) rather than acked as that vehicle's duplicate. Raises
        EnvelopeError on garbage or a header that breaks the schema."""
        t = time.time()
        header, _ = env_mod.decode_header(blob)
        try:
            check_header(header)
        except HeaderInvalid as e:
            raise env_mod.EnvelopeError(str(e)) from None
        if vehicle is not None and header["vehicle"] != vehicle:
            raise GroundRefused(403, f"ground: sender is {vehicle} but the envelope says vehicle {header['vehicle']}")
        if item_id is not None and header["id"] != item_id:
            raise GroundRefused(403, f"ground: sent as {item_id} but the envelope's id is {header['id']}")
        env = env_mod.decode(blob)
        with self._lock:
            row = self._db.execute("SELECT vehicle FROM keyframes WHERE id=?", (env.id,)).fetchone()
            if row is not None and row[0] != env.vehicle:
                raise GroundRefused(409, f"ground: id {env.id} is already stored for another vehicle")
            dup = row is not None
            if not dup:
                vdir = self._vehicle_dir(env.vehicle, env.id)
                header = env.header()
                header["received"] = {"time": t, "via": via, "bytes": len(blob)}
                try:
                    vdir.mkdir(exist_ok=True)
                    write_atomic(vdir / f"{env.id}.jpg", env.payload)
                    write_atomic(vdir / f"{env.id}.json", json.dumps(header, indent=1).encode())
                except OSError as e:
                    if is_disk_full(e):
                        raise GroundDiskFull(e.errno, f"ground: disk full storing {env.id} in {vdir}") from None
                    raise
            try:
                self._db.execute("BEGIN IMMEDIATE")
                if dup:
                    self._db.execute("UPDATE keyframes SET duplicates=duplicates+1 WHERE id=?", (env.id,))
                else:
                    self._db.execute("INSERT INTO keyframes VALUES(?,?,?,?,?,?,?,0)",
                                     (env.id, env.vehicle, env.created, env.priority, t, len(blob), via))
                self._db.execute("INSERT INTO arrivals(id, t, nbytes, duplicate, via) VALUES(?,?,?,?,?)",
                                 (env.id, t, len(blob), int(dup), via))
                self._db.execute("COMMIT")
            except sqlite3.Error as e:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if is_disk_full(e):
                    raise GroundDiskFull(28, f"ground: disk full indexing {env.id}") from None
                raise
        return env, dup

    def _vehicle_dir(self, vehicle: str, item_id: str) -> Path:
        # The schema already refuses separators and dot-names; this is the second lock on the door.
        if not (_NAME.match(vehicle) and _NAME.match(item_id)):
            raise env_mod.EnvelopeError(f"envelope: unsafe vehicle/id {vehicle!r}/{item_id!r}")
        root = self.root.resolve()
        vdir = (root / vehicle).resolve()
        if vdir.parent != root or (vdir / f"{item_id}.jpg").resolve().parent != vdir:
            raise env_mod.EnvelopeError(f"envelope: vehicle/id {vehicle!r}/{item_id!r} leaves the store")
        return vdir

    def ids(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM keyframes ORDER BY received")]

    def count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0]

    def close(self) -> None:
        with self._lock:
            self._db.close()


def _peer_vehicle(conn) -> str | None:
    """The vehicle a verified client certificate names (its subject commonName), if any."""
    if not isinstance(conn, ssl.SSLSocket):
        return None
    cert = conn.getpeercert() or {}
    for rdn in cert.get("subject", ()):
        for k, v in rdn:
            if k == "commonName" and _NAME.match(v):
                return v
    return None


def _handler_for(server: "GroundHTTPServer") -> type[BaseHTTPRequestHandler]:
    store, path = server.store, server.path

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive: the drone reuses one connection
        timeout = 30  # a client that stalls mid-request does not hold a thread forever

        def _reply(self, code: int, obj: dict[str, Any], headers: dict[str, str] | None = None) -> None:
            body = json.dumps(obj).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _refuse(self, code: int, error: str, headers: dict[str, str] | None = None) -> None:
            # Refused before the body was read: the connection cannot be reused.
            self.close_connection = True
            log.info("http %s: %d %s", self.client_address[0], code, error)
            self._reply(code, {"error": error}, {**(headers or {}), "Connection": "close"})

        def _authenticate(self) -> tuple[str | None, tuple[int, str, dict] | None]:
            """-> (vehicle or None when no authentication is configured, refusal or None)."""
            cert_vehicle = _peer_vehicle(self.connection)
            if server.tokens is not None:
                auth = self.headers.get("Authorization", "")
                scheme, _, token = auth.partition(" ")
                if scheme.lower() != "bearer" or not token.strip():
                    return None, (401, "authentication required (Authorization: Bearer TOKEN)",
                                  {"WWW-Authenticate": 'Bearer realm="edge-ground"'})
                vehicle = server.tokens.identify(token.strip())
                if vehicle is None:
                    return None, (401, "invalid token", {"WWW-Authenticate": 'Bearer error="invalid_token"'})
                if server.client_ca and cert_vehicle != vehicle:
                    return None, (403, "client certificate and token name different vehicles", {})
                return vehicle, None
            if server.client_ca:
                if cert_vehicle is None:
                    return None, (403, "client certificate names no valid vehicle (subject CN)", {})
                return cert_vehicle, None
            return None, None

        def do_GET(self) -> None:  # noqa: N802
            if self.path == "/v1/health":
                self._reply(200, {"status": "ok", "keyframes": store.count()})
            else:
                self._reply(404, {"error": f"no such path {self.path}"})

        def do_POST(self) -> None:  # noqa: N802
            # Every check that needs no body comes first: nothing unauthenticated is read or stored.
            if self.path != path:
                return self._refuse(404, f"POST keyframes to {path}")
            vehicle, refusal = self._authenticate()
            limiter = server.limiter
            if refusal is not None:
                # Failed logins are rate limited per address too (no free guessing, no log flood).
                if limiter is not None and not limiter.allow(f"addr:{self.client_address[0]}")[0]:
                    return self._refuse(429, "too many refused requests", {"Retry-After": "1"})
                return self._refuse(refusal[0], refusal[1], refusal[2])
            if limiter is not None:
                ok, wait = limiter.allow(vehicle or f"addr:{self.client_address[0]}")
                if not ok:
                    return self._refuse(429, f"rate limit: at most {limiter.rate:g} keyframes/s per vehicle",
                                        {"Retry-After": str(max(1, math.ceil(wait)))})
            ctype = self.headers.get("Content-Type", "").split(";", 1)[0].strip().lower()
            if ctype != CONTENT_TYPE:
                return self._refuse(415, f"Content-Type must be {CONTENT_TYPE}, got {ctype or 'none'!r}")
            try:
                n = int(self.headers.get("Content-Length", ""))
            except ValueError:
                return self._refuse(411, "Content-Length required")
            if not 0 < n <= server.max_body_bytes:
                return self._refuse(413, f"body must be 1..{server.max_body_bytes} bytes, got {n}")
            blob = self.rfile.read(n)
            if len(blob) != n:
                self.close_connection = True
                return
            item_id = self.headers.get("X-Item-Id")
            try:
                env, dup = store.store(blob, "http", vehicle=vehicle, item_id=item_id)
            except env_mod.EnvelopeError as e:
                return self._reply(400, {"error": str(e)})
            except GroundRefused as e:
                log.warning("http %s: %d %s", self.client_address[0], e.code, e)
                return self._reply(e.code, {"error": str(e)})
            except GroundDiskFull as e:
                return self._reply(507, {"error": str(e)})
            self._reply(200, {"id": env.id, "duplicate": dup})

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("http %s " + fmt, self.address_string(), *args)

    return Handler


class GroundHTTPServer(ThreadingHTTPServer):
    """The HTTP receiver. ``tokens``: bearer tokens per vehicle (None: no token needed); ``tls``: a
    server context (edge.security.tls.server_context; with a client CA it is mutual TLS);
    ``limiter``: per-vehicle request rate limit."""

    daemon_threads = True

    def __init__(self, store: GroundStore, host: str = "127.0.0.1", port: int = 8080, path: str = "/v1/keyframes",
                 *, tokens: TokenTable | None = None, tls: ssl.SSLContext | None = None,
                 max_body_bytes: int = MAX_BODY_BYTES, limiter: RateLimiter | None = None):
        self.store, self.path, self.tokens, self.tls, self.limiter = store, path, tokens, tls, limiter
        self.max_body_bytes = max_body_bytes
        self.client_ca = tls is not None and tls.verify_mode == ssl.CERT_REQUIRED
        super().__init__((host, port), _handler_for(self))

    def finish_request(self, request, client_address) -> None:
        # The TLS handshake runs here, in the request's own thread, so a slow or hostile client
        # cannot stall accept() for everyone else.
        if self.tls is None:
            return super().finish_request(request, client_address)
        request.settimeout(30)
        try:
            tls_sock = self.tls.wrap_socket(request, server_side=True)
        except (ssl.SSLError, OSError) as e:
            log.info("http %s: TLS handshake refused: %s", client_address[0], getattr(e, "reason", None) or e)
            return
        try:
            super().finish_request(tls_sock, client_address)
        finally:
            tls_sock.close()  # the plain socket was detached by wrap_socket; this one is ours to close

    def handle_error(self, request, client_address) -> None:
        log.debug("http %s: connection error", client_address[0], exc_info=True)

    def auth_summary(self) -> str:
        parts = []
        if self.tokens is not None:
            parts.append(f"bearer tokens for {len(self.tokens)} vehicle(s)")
        if self.tls is not None:
            parts.append("mutual TLS" if self.client_ca else "TLS")
        if self.limiter is not None:
            parts.append(f"rate {self.limiter.rate:g}/s burst {self.limiter.burst:g}")
        return ", ".join(parts) or "NO AUTHENTICATION"

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        scheme = "https" if self.tls is not None else "http"
        return f"{scheme}://{host}:{port}{self.path}"


class GroundMQTTSubscriber:
    def __init__(self, store: GroundStore, host: str = "127.0.0.1", port: int = 1883,
                 topic_prefix: str = "edge", client_id: str = "edge-ground", security: MQTTSecurity | None = None):
        self.store, self.host, self.port, self.prefix = store, host, port, topic_prefix
        self.connected = threading.Event()
        self.client = new_client(client_id)
        if security is not None:
            security.apply(self.client)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = lambda *a: self.connected.clear()
        self.client.on_connect_fail = self._on_connect_fail
        self.refused = ""
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(min_delay=1, max_delay=10)

    def start(self) -> None:
        self.client.connect_async(self.host, self.port, keepalive=30)
        self.client.loop_start()

    def stop(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    def _on_connect(self, client, userdata, flags, reason_code, properties=None) -> None:
        if reason_code.is_failure:
            log.warning("ground mqtt: broker refused: %s", reason_code)
            return
        self.refused = ""
        client.subscribe(f"{self.prefix}/+/keyframes/+", qos=1)
        self.connected.set()
        log.info("ground mqtt: subscribed on %s:%d", self.host, self.port)

    def _on_connect_fail(self, client, userdata) -> None:
        why = connect_error()
        if why != self.refused:
            log.warning("ground mqtt: %s:%d: %s", self.host, self.port, why)
        self.refused = why

    def _on_message(self, client, userdata, msg) -> None:
        parsed = parse_topic(self.prefix, msg.topic)
        if parsed is None or parsed[2]:
            return
        vehicle, item_id, _ = parsed
        try:
            # The topic's vehicle is who the broker's ACL let publish there: the envelope must agree.
            env, dup = self.store.store(msg.payload, "mqtt", vehicle=vehicle, item_id=item_id)
        except env_mod.EnvelopeError as e:
            log.error("ground mqtt: dropped garbage on %s: %s", msg.topic, e)
            return
        except GroundRefused as e:
            log.error("ground mqtt: refused %s: %s", msg.topic, e)
            return
        except OSError as e:
            log.error("ground mqtt: cannot store %s (%s); not acking, the drone will retry", item_id, e)
            return
        client.publish(ack_topic(self.prefix, vehicle, item_id), json.dumps({"id": item_id, "duplicate": dup}),
                       qos=1)


def _is_loopback(host: str) -> bool:
    try:
        import ipaddress

        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _hostport(s: str, what: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit():
        raise SystemExit(f"edge-ground: error: {what} must be HOST:PORT, got {s!r}")
    return host or "127.0.0.1", int(port)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-ground", description="Receive keyframes from drones, store and ack them.")
    p.add_argument("--root", required=True, help="directory to store keyframes in")
    p.add_argument("--http", metavar="HOST:PORT", help="serve HTTP POST /v1/keyframes here (port 0: any free port)")
    p.add_argument("--mqtt", metavar="HOST:PORT", help="subscribe to keyframes on this MQTT broker")
    p.add_argument("--topic-prefix", default="edge")
    p.add_argument("--client-id", default="edge-ground", help="MQTT client id (stable: the broker keeps its session)")
    h = p.add_argument_group("HTTP security (docs/security.md)")
    h.add_argument("--token-file", help="bearer tokens, one 'VEHICLE TOKEN' per line (chmod 600); required then")
    h.add_argument("--tls-cert", help="serve HTTPS with this certificate (PEM) ...")
    h.add_argument("--tls-key", help="... and its private key (chmod 600)")
    h.add_argument("--client-ca", help="mutual TLS: only clients with a certificate signed by this CA; the "
                                       "certificate's CN is the vehicle")
    h.add_argument("--max-body", type=int, default=MAX_BODY_BYTES, metavar="BYTES",
                   help=f"largest request accepted (default {MAX_BODY_BYTES})")
    h.add_argument("--rate", type=float, default=10.0, metavar="PER_S",
                   help="keyframes per second accepted per vehicle (default 10; 0: no limit)")
    h.add_argument("--burst", type=float, default=30.0, help="rate limit burst (default 30)")
    m = p.add_argument_group("MQTT security")
    m.add_argument("--mqtt-ca", help="TLS to the broker, verified against this CA (PEM)")
    m.add_argument("--mqtt-cert", help="client certificate for the broker (PEM) ...")
    m.add_argument("--mqtt-key", help="... and its private key (chmod 600)")
    m.add_argument("--mqtt-username", help="broker login ...")
    m.add_argument("--mqtt-password-file", help="... with the password in this file (chmod 600)")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="edge-ground: %(message)s")
    if not a.http and not a.mqtt:
        p.error("give --http and/or --mqtt")
    if (a.tls_cert is None) != (a.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    if a.client_ca and not a.tls_cert:
        p.error("--client-ca needs --tls-cert/--tls-key")
    if a.max_body < 1024:
        p.error("--max-body must be >= 1024")
    try:
        # Secrets first: a ground that would run with a readable key or token file refuses to start.
        tokens = TokenTable.load(a.token_file) if a.token_file else None
        tls = server_context(a.tls_cert, a.tls_key, a.client_ca, who="edge-ground") if a.tls_cert else None
        limiter = RateLimiter(a.rate, max(1.0, a.burst)) if a.rate > 0 else None
        mqtt_sec = MQTTSecurity(a.mqtt_ca, a.mqtt_cert, a.mqtt_key, a.mqtt_username, a.mqtt_password_file,
                                who="edge-ground mqtt") if a.mqtt else None
    except (SecretFileError, TLSConfigError, ValueError) as e:
        print(f"edge-ground: error: {e}", file=sys.stderr)
        return 2
    try:
        store = GroundStore(a.root)
    except (OSError, sqlite3.Error) as e:
        print(f"edge-ground: error: cannot open store {a.root}: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    server = sub = None
    parts = []
    if a.http:
        host, port = _hostport(a.http, "--http")
        try:
            server = GroundHTTPServer(store, host, port, tokens=tokens, tls=tls, max_body_bytes=a.max_body,
                                      limiter=limiter)
        except OSError as e:
            print(f"edge-ground: error: cannot listen on {a.http}: {e.strerror}", file=sys.stderr)
            return 2
        threading.Thread(target=server.serve_forever, name="http", daemon=True).start()
        parts.append(f"http {server.url} ({server.auth_summary()})")
        if tokens is None and tls is None and not _is_loopback(host):
            log.warning("HTTP receiver on %s without --token-file or --client-ca: anyone who can reach it "
                        "can store keyframes", host)
    if a.mqtt:
        host, port = _hostport(a.mqtt, "--mqtt")
        sub = GroundMQTTSubscriber(store, host, port, a.topic_prefix, a.client_id, security=mqtt_sec)
        sub.start()
        parts.append(f"mqtt {host}:{port} {a.topic_prefix}/+/keyframes/+ ({mqtt_sec.describe()})")
    print(f"edge-ground: ready; storing in {a.root}; " + "; ".join(parts), flush=True)
    stop.wait()
    if server is not None:
        server.shutdown()
    if sub is not None:
        sub.stop()
    store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
