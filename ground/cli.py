"""``edge-ground``: the receiving end. Stores keyframes and metadata on the ground and acks them.

Receivers: the HTTP server (ground.http) and the MQTT subscriber (ground.mqtt), both feeding one
:class:`~ground.store.GroundStore`. Secrets are read first: a ground that would run with a
readable key or token file refuses to start. Bad values get one line and exit 2. If a receiver's
thread dies anyway, edge-ground exits 3 (a runtime failure, docs/cli.md), so systemd
(Restart=on-failure) starts it again rather than it staying up and "ready" while it receives nothing.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sqlite3
import sys
import threading

from edge import cli
from edge.outbox.transports.mqtt import MQTTSecurity
from edge.security.secrets import SecretFileError
from edge.security.tls import TLSConfigError, is_loopback, server_context

from .api import GroundAPI
from .http import MAX_BODY_BYTES, MAX_CONNECTIONS, MAX_PER_IP, REQUEST_DEADLINE_S, GroundHTTPServer
from .mqtt import GroundMQTTSubscriber
from .receiver import RateLimiter, TokenTable
from .store import GroundStore
from .viewer import VIEWER_PATH, Viewer
from .viewer_auth import ViewerAuth

__all__ = ["main", "build_parser"]

log = logging.getLogger("ground")


class BadArgument(ValueError):
    """A command-line value edge-ground cannot use (one line, exit 2)."""


def _hostport(s: str, what: str, port_zero: bool = False) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    lowest = 0 if port_zero else 1
    if not sep or not port.isdigit() or not lowest <= int(port) <= 65535:
        raise BadArgument(f"{what} must be HOST:PORT with a port in {lowest}..65535, got {s!r}")
    return host.strip("[]") or "127.0.0.1", int(port)


def _check_numbers(a: argparse.Namespace) -> None:
    for flag, value, ok, means in (
            ("--rate", a.rate, a.rate >= 0, ">= 0 (0: no limit)"),
            ("--burst", a.burst, a.burst >= 1, ">= 1"),
            ("--max-body", a.max_body, a.max_body >= 1024, ">= 1024"),
            ("--max-connections", a.max_connections, a.max_connections >= 1, ">= 1"),
            ("--max-per-ip", a.max_per_ip, a.max_per_ip >= 1, ">= 1"),
            ("--request-deadline", a.request_deadline, a.request_deadline > 0, "> 0 seconds"),
            ("--quarantine-after", a.quarantine_after, a.quarantine_after >= 1, ">= 1")):
        if not (math.isfinite(value) and ok):  # NaN compares false everywhere: it would disable the limit
            raise BadArgument(f"{flag} must be a finite number {means}, got {value!r}")


def build_parser() -> cli.Parser:
    p = cli.make_parser("edge-ground", "Receive keyframes from drones, store and ack them; serve the viewer.")
    cli.add_out(p, "the store: the folder keyframes and their metadata are kept in (required)")
    cli.add_alias(p, "--root", dest="out")  # the spelling before -o/--out
    p.add_argument("--http", metavar="HOST:PORT", help="serve HTTP POST /v1/keyframes here (port 0: any free port)")
    p.add_argument("--mqtt", metavar="HOST:PORT", help="subscribe to keyframes on this MQTT broker")
    p.add_argument("--topic-prefix", default="edge", help="MQTT topics are PREFIX/VEHICLE/keyframes/ID")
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
    h.add_argument("--max-connections", type=int, default=MAX_CONNECTIONS, metavar="N",
                   help=f"open connections at once, all clients (default {MAX_CONNECTIONS}; 503 beyond)")
    h.add_argument("--max-per-ip", type=int, default=MAX_PER_IP, metavar="N",
                   help=f"open connections at once from one address (default {MAX_PER_IP})")
    h.add_argument("--request-deadline", type=float, default=REQUEST_DEADLINE_S, metavar="S",
                   help=f"a request must arrive whole within this, idle wait included (default {REQUEST_DEADLINE_S:g};"
                        " keep it above max body / the slowest link's rate)")
    p.add_argument("--quarantine-after", type=int, default=3, metavar="N",
                   help="a message whose storing fails N times is kept in ROOT/ground.quarantine/ and acked"
                        " (default 3)")
    v = p.add_argument_group("the viewer (docs/ground.md): a page and a JSON API on the --http server, read-only")
    v.add_argument("--viewer-token-file", help="tokens that may view every vehicle and deliver nothing, one "
                                               "'NAME TOKEN' per line (chmod 600); a vehicle's token views that vehicle")
    v.add_argument("--no-viewer", action="store_true", help="serve the receiver only")
    m = p.add_argument_group("MQTT security")
    m.add_argument("--mqtt-ca", help="TLS to the broker, verified against this CA (PEM)")
    m.add_argument("--mqtt-cert", help="client certificate for the broker (PEM) ...")
    m.add_argument("--mqtt-key", help="... and its private key (chmod 600)")
    m.add_argument("--mqtt-username", help="broker login ...")
    m.add_argument("--mqtt-password-file", help="... with the password in this file (chmod 600)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.out is None:
        p.error("give the store folder: -o/--out DIR")
    a.root = a.out
    logging.basicConfig(level={-1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}[a.verbosity],
                        format="edge-ground: %(message)s")
    return cli.run_command("edge-ground", lambda: _run(p, a))


def _run(p: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    if not a.http and not a.mqtt:
        p.error("give --http and/or --mqtt")
    if (a.tls_cert is None) != (a.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    if a.client_ca and not a.tls_cert:
        p.error("--client-ca needs --tls-cert/--tls-key")
    if a.viewer_token_file and (not a.http or a.no_viewer):
        p.error("--viewer-token-file is for the viewer, which needs --http (and no --no-viewer)")
    try:
        _check_numbers(a)
        http_at = _hostport(a.http, "--http", port_zero=True) if a.http else None
        mqtt_at = _hostport(a.mqtt, "--mqtt") if a.mqtt else None
        # Secrets first: a ground that would run with a readable key or token file refuses to start.
        tokens = TokenTable.load(a.token_file) if a.token_file else None
        viewer_tokens = TokenTable.load(a.viewer_token_file) if a.viewer_token_file else None
        tls = server_context(a.tls_cert, a.tls_key, a.client_ca, who="edge-ground") if a.tls_cert else None
        limiter = RateLimiter(a.rate, a.burst) if a.rate > 0 else None
        mqtt_sec = MQTTSecurity(a.mqtt_ca, a.mqtt_cert, a.mqtt_key, a.mqtt_username, a.mqtt_password_file,
                                who="edge-ground mqtt", host=mqtt_at[0],
                                tls_option="--mqtt-ca CA.pem") if mqtt_at else None
    except (SecretFileError, TLSConfigError, ValueError) as e:
        return cli.fail("edge-ground", str(e))
    try:
        store = GroundStore(a.root, max_attempts=a.quarantine_after)
    except (OSError, sqlite3.Error) as e:
        print(f"edge-ground: error: cannot open store {a.root}: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    server = sub = http_thread = None
    parts = []
    if http_at:
        host, port = http_at
        try:
            server = GroundHTTPServer(store, host, port, tokens=tokens, tls=tls, max_body_bytes=a.max_body,
                                      limiter=limiter, max_connections=a.max_connections, max_per_ip=a.max_per_ip,
                                      request_deadline_s=a.request_deadline)
        except OSError as e:
            print(f"edge-ground: error: cannot listen on {a.http}: {e.strerror or e}", file=sys.stderr)
            return 2
        if not a.no_viewer:
            auth = ViewerAuth(tokens, viewer_tokens, server.client_ca)
            server.viewer = Viewer(GroundAPI(store), auth, secure=tls is not None, limiter=limiter)
        http_thread = threading.Thread(target=_serve, args=(server,), name="http", daemon=True)
        http_thread.start()
        parts.append(f"http {server.url} ({server.auth_summary()})")
        if server.viewer is not None:
            parts.append(f"viewer {server.url[: -len(server.path)]}{VIEWER_PATH}")
        if tokens is None and tls is None and not is_loopback(host):
            log.warning("HTTP receiver on %s without --token-file or --client-ca: anyone who can reach it "
                        "can store keyframes%s", host, "" if a.no_viewer or viewer_tokens else " and see them all")
    if mqtt_at:
        host, port = mqtt_at
        sub = GroundMQTTSubscriber(store, host, port, a.topic_prefix, a.client_id, security=mqtt_sec)
        sub.start()
        parts.append(f"mqtt {host}:{port} {a.topic_prefix}/+/keyframes/+ ({mqtt_sec.describe()})")
    if server is not None:
        server.health = lambda: _health(store, server, sub)
    print(f"edge-ground: ready; storing in {a.root}; " + "; ".join(parts), flush=True)
    rc = 0
    while not stop.wait(0.5):
        dead = [name for name, alive in (("http", server is None or http_thread.is_alive()),
                                         ("mqtt", sub is None or sub.alive)) if not alive]
        if dead:
            log.critical("%s receiver thread died (%s); exiting so that systemd restarts edge-ground",
                         " and ".join(dead), sub.died if sub is not None and "mqtt" in dead else "see above")
            rc = cli.EXIT_RUNTIME
            break
    if server is not None:
        server.shutdown()
    if sub is not None:
        sub.stop()
    store.close()
    return rc


def _serve(server: GroundHTTPServer) -> None:
    try:
        server.serve_forever()
    except BaseException:  # noqa: BLE001 - logged here; main() sees the thread gone and exits 1
        log.critical("http receiver thread died", exc_info=True)


def _health(store: GroundStore, server: GroundHTTPServer, sub: GroundMQTTSubscriber | None) -> tuple[bool, dict]:
    """GET /healthz: 200 while every receiver is up (MQTT: connected to its broker), else 503."""
    mqtt = "off" if sub is None else "dead" if not sub.alive else "connected" if sub.connected.is_set() \
        else "disconnected"
    ok = mqtt in ("off", "connected")
    return ok, {"status": "ok" if ok else "degraded", "http": "up", "mqtt": mqtt, "failures": store.failures,
                "quarantined": store.quarantined, "connections": server.active,
                "refused_connections": server.refused_connections, "deadline_closed": server.deadline_closed}


if __name__ == "__main__":
    sys.exit(main())
