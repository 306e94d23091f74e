"""``edge-ground``: the receiving end. Stores keyframes and metadata on the ground and acks them.

Receivers: the HTTP server (ground.http) and the MQTT subscriber (ground.mqtt), both feeding one
:class:`~ground.store.GroundStore`. Secrets are read first: a ground that would run with a
readable key or token file refuses to start.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import sqlite3
import sys
import threading

from edge.outbox.transports.mqtt import MQTTSecurity
from edge.security.secrets import SecretFileError
from edge.security.tls import TLSConfigError, server_context

from .api import GroundAPI
from .http import MAX_BODY_BYTES, GroundHTTPServer
from .mqtt import GroundMQTTSubscriber
from .receiver import RateLimiter, TokenTable
from .store import GroundStore
from .viewer import VIEWER_PATH, Viewer
from .viewer_auth import ViewerAuth

__all__ = ["main"]

log = logging.getLogger("ground")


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
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="edge-ground: %(message)s")
    if not a.http and not a.mqtt:
        p.error("give --http and/or --mqtt")
    if (a.tls_cert is None) != (a.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    if a.client_ca and not a.tls_cert:
        p.error("--client-ca needs --tls-cert/--tls-key")
    if a.viewer_token_file and (not a.http or a.no_viewer):
        p.error("--viewer-token-file is for the viewer, which needs --http (and no --no-viewer)")
    if a.max_body < 1024:
        p.error("--max-body must be >= 1024")
    try:
        # Secrets first: a ground that would run with a readable key or token file refuses to start.
        tokens = TokenTable.load(a.token_file) if a.token_file else None
        viewer_tokens = TokenTable.load(a.viewer_token_file) if a.viewer_token_file else None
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
        if not a.no_viewer:
            auth = ViewerAuth(tokens, viewer_tokens, server.client_ca)
            server.viewer = Viewer(GroundAPI(store), auth, secure=tls is not None, limiter=limiter)
        threading.Thread(target=server.serve_forever, name="http", daemon=True).start()
        parts.append(f"http {server.url} ({server.auth_summary()})")
        if server.viewer is not None:
            parts.append(f"viewer {server.url[: -len(server.path)]}{VIEWER_PATH}")
        if tokens is None and tls is None and not _is_loopback(host):
            log.warning("HTTP receiver on %s without --token-file or --client-ca: anyone who can reach it "
                        "can store keyframes%s", host, "" if a.no_viewer or viewer_tokens else " and see them all")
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
