"""The HTTP receiver: POST the envelope to /v1/keyframes; a 200 JSON answer is the ack.

Who gets in (docs/security.md): a bearer token per vehicle (``tokens``) and/or a client
certificate (mutual TLS); the vehicle a token or certificate names is the only vehicle it may
deliver for. Every request is checked for path, rate (per vehicle), content type and size before
its body is read.
"""

from __future__ import annotations

import json
import logging
import math
import re
import ssl
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from edge.outbox import envelope as env_mod
from edge.outbox.envelope import NAME_PATTERN
from edge.outbox.transports.http import CONTENT_TYPE

from .receiver import RateLimiter, TokenTable
from .store import GroundDiskFull, GroundRefused, GroundStore

__all__ = ["GroundHTTPServer", "MAX_BODY_BYTES"]

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 16 << 20  # default request size limit; a keyframe envelope is well under 1 MB
_NAME = re.compile(NAME_PATTERN)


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
        sender: str | None = None  # the vehicle the request authenticated as (refusals are counted under it)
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
            store.note_refusal(self.sender, code, error)  # the link health the viewer shows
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
            if server.viewer is not None and server.viewer.handle_get(self):
                return  # the viewer's page and JSON API (ground.viewer)
            if self.path == "/v1/health":
                self._reply(200, {"status": "ok", "keyframes": store.count()})
            else:
                self._reply(404, {"error": f"no such path {self.path}"})

        def do_POST(self) -> None:  # noqa: N802
            if server.viewer is not None and server.viewer.handle_post(self):
                return  # the viewer's log-in and log-out
            # Every check that needs no body comes first: nothing unauthenticated is read or stored.
            self.sender = None
            if self.path != path:
                return self._refuse(404, f"POST keyframes to {path}")
            vehicle, refusal = self._authenticate()
            self.sender = vehicle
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
        self.viewer = None  # a ground.viewer.Viewer serves its page and API beside the receiver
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
