"""The HTTP receiver: POST the envelope to /v1/keyframes; a 200 JSON answer is the ack.

Who gets in (docs/security.md): a bearer token per vehicle (``tokens``) and/or a client
certificate (mutual TLS); the vehicle a token or certificate names is the only vehicle it may
deliver for. Every request is checked for path, rate (per vehicle), content type and size before
its body is read.

Robustness (docs/reliability.md): every request gets an answer, 500 when something unexpected
fails, never a dropped connection; a connection holds a thread for at most ``request_deadline_s``
per request (the socket timeout alone applies per read, so a client sending a byte every 25 s
would hold it forever); at most ``max_connections`` connections, ``max_per_ip`` from one address
(503 beyond); ``GET /healthz`` says whether the receivers are up.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import ssl
import threading
import time
from collections import defaultdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

from edge.outbox import envelope as env_mod
from edge.outbox.transports.http import CONTENT_TYPE

from .receiver import RateLimiter, TokenTable
from .store import GroundDiskFull, GroundFailed, GroundRefused, GroundStore

__all__ = ["GroundHTTPServer", "MAX_BODY_BYTES", "MAX_CONNECTIONS", "MAX_PER_IP", "REQUEST_DEADLINE_S"]

log = logging.getLogger(__name__)

MAX_BODY_BYTES = 16 << 20  # default request size limit; a keyframe envelope is well under 1 MB
MAX_CONNECTIONS = 64  # connections (= threads) at once, all clients together
MAX_PER_IP = 8  # connections at once from one address (a drone needs one)
REQUEST_DEADLINE_S = 60.0  # one request, idle wait included, start to answer; > max body / slowest link


def _peer_vehicle(conn) -> str | None:
    """The vehicle a verified client certificate names (its subject commonName), if any."""
    if not isinstance(conn, ssl.SSLSocket):
        return None
    cert = conn.getpeercert() or {}
    for rdn in cert.get("subject", ()):
        for k, v in rdn:
            if k == "commonName" and env_mod.valid_name(v):
                return v
    return None


def _shutdown_fd(fd: int) -> None:
    """shutdown(2) on a socket by its descriptor, leaving the owner's socket object to close it."""
    s = socket.socket(fileno=fd)
    try:
        s.shutdown(socket.SHUT_RDWR)
    finally:
        s.detach()


def _handler_for(server: "GroundHTTPServer") -> type[BaseHTTPRequestHandler]:
    store, path = server.store, server.path

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive: the drone reuses one connection
        sender: str | None = None  # the vehicle the request authenticated as (refusals are counted under it)
        timeout = 30  # a client that stalls mid-request does not hold a thread forever

        def handle_one_request(self) -> None:
            # Each request, the wait for it included, must be over within the deadline (service_actions).
            server.arm_deadline(self.connection)
            self.replied = False
            super().handle_one_request()

        def _guarded(self, method: Callable[[], None]) -> None:
            try:
                method()
            except (ConnectionError, TimeoutError, socket.timeout):
                self.close_connection = True  # the client went away or stalled: nobody to answer
            except Exception as e:  # a bug must cost one request a 500, never the connection without an answer
                log.exception("http %s: %s %s failed", self.client_address[0], self.command, self.path)
                self.close_connection = True
                if not self.replied:
                    self._reply(500, {"error": f"internal error ({type(e).__name__}); see the ground's log"},
                                {"Connection": "close"})

        def _reply(self, code: int, obj: dict[str, Any], headers: dict[str, str] | None = None) -> None:
            self.replied = True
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
            self._guarded(self._get)

        def do_POST(self) -> None:  # noqa: N802
            self._guarded(self._post)

        def _get(self) -> None:
            if self.path == "/healthz":
                ok, report = server.health()
                return self._reply(200 if ok else 503, report)
            if server.viewer is not None and server.viewer.handle_get(self):
                return  # the viewer's page and JSON API (ground.viewer)
            if self.path == "/v1/health":
                self._reply(200, {"status": "ok", "keyframes": store.count()})
            else:
                self._reply(404, {"error": f"no such path {self.path}"})

        def _post(self) -> None:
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
                got = store.receive(blob, "http", vehicle=vehicle, item_id=item_id)
            except env_mod.EnvelopeError as e:
                return self._reply(400, {"error": str(e)})
            except GroundRefused as e:
                log.warning("http %s: %d %s", self.client_address[0], e.code, e)
                return self._reply(e.code, {"error": str(e)})
            except GroundDiskFull as e:
                return self._reply(507, {"error": str(e)})
            except GroundFailed as e:
                return self._reply(500, {"error": str(e)})
            self._reply(200, {"id": got.id, "duplicate": got.duplicate, **({"quarantined": True}
                                                                         if got.quarantined else {})})

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("http %s " + fmt, self.address_string(), *args)

    return Handler


class GroundHTTPServer(ThreadingHTTPServer):
    """The HTTP receiver. ``tokens``: bearer tokens per vehicle (None: no token needed); ``tls``: a
    server context (edge.security.tls.server_context; with a client CA it is mutual TLS);
    ``limiter``: per-vehicle request rate limit."""

    daemon_threads = True
    request_queue_size = 128  # listen backlog: a burst of connections is answered (503 beyond the caps), not dropped

    def __init__(self, store: GroundStore, host: str = "127.0.0.1", port: int = 8080, path: str = "/v1/keyframes",
                 *, tokens: TokenTable | None = None, tls: ssl.SSLContext | None = None,
                 max_body_bytes: int = MAX_BODY_BYTES, limiter: RateLimiter | None = None,
                 max_connections: int = MAX_CONNECTIONS, max_per_ip: int = MAX_PER_IP,
                 request_deadline_s: float = REQUEST_DEADLINE_S):
        if not (max_connections >= 1 and max_per_ip >= 1 and math.isfinite(request_deadline_s)
                and request_deadline_s > 0):
            raise ValueError("http: max_connections and max_per_ip must be >= 1 and the request deadline > 0")
        self.store, self.path, self.tokens, self.tls, self.limiter = store, path, tokens, tls, limiter
        self.max_body_bytes = max_body_bytes
        self.client_ca = tls is not None and tls.verify_mode == ssl.CERT_REQUIRED
        self.viewer = None  # a ground.viewer.Viewer serves its page and API beside the receiver
        self.max_connections, self.max_per_ip, self.request_deadline_s = max_connections, max_per_ip, request_deadline_s
        # GET /healthz: (healthy, report); edge-ground's CLI sets one that covers the MQTT receiver too.
        self.health: Callable[[], tuple[bool, dict]] = lambda: (True, {"status": "ok"})
        self._conn_lock = threading.Lock()
        self._deadlines: dict[int, float] = {}  # socket fd -> monotonic deadline of its current request
        self._per_ip: defaultdict[str, int] = defaultdict(int)
        self.active = 0
        self.refused_connections = 0
        self.deadline_closed = 0
        self._last_cap_log = -1e9
        super().__init__((host, port), _handler_for(self))

    # -- connection caps and the per-request deadline ------------------------------------------

    def process_request(self, request, client_address) -> None:
        ip = client_address[0]
        with self._conn_lock:
            full = self.active >= self.max_connections or self._per_ip[ip] >= self.max_per_ip
            if not full:
                self.active += 1
                self._per_ip[ip] += 1
                self._deadlines[request.fileno()] = time.monotonic() + self.request_deadline_s
        if full:
            return self._refuse_connection(request, client_address)
        try:
            super().process_request(request, client_address)
        except BaseException:  # no thread to be had: give the slot back
            self._release(request.fileno(), ip)
            self.shutdown_request(request)
            raise

    def process_request_thread(self, request, client_address) -> None:
        fd = request.fileno()
        try:
            self.finish_request(request, client_address)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self._release(fd, client_address[0])  # before the close: the fd must not be reused while tracked
            self.shutdown_request(request)

    def _release(self, fd: int, ip: str) -> None:
        with self._conn_lock:
            self._deadlines.pop(fd, None)
            self.active -= 1
            self._per_ip[ip] -= 1
            if self._per_ip[ip] <= 0:
                del self._per_ip[ip]

    def _refuse_connection(self, request, client_address) -> None:
        self.refused_connections += 1
        now = time.monotonic()
        if now - self._last_cap_log >= 10.0:
            self._last_cap_log = now
            log.warning("http: connection limit reached (%d open, at most %d, %d per address); refusing %s"
                        " (%d refused so far)", self.active, self.max_connections, self.max_per_ip,
                        client_address[0], self.refused_connections)
        if self.tls is None:  # a TLS client cannot read a plain answer; it just sees the close
            body = b'{"error": "too many connections; try again later"}'
            try:
                request.settimeout(0.5)
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Retry-After: 5\r\nConnection: close\r\nContent-Length: %d\r\n\r\n%s"
                                % (len(body), body))
            except OSError:
                pass
        self.shutdown_request(request)

    def arm_deadline(self, conn) -> None:
        """A new request on ``conn`` (keep-alive): its own deadline starts now."""
        with self._conn_lock:
            fd = conn.fileno()
            if fd in self._deadlines:
                self._deadlines[fd] = time.monotonic() + self.request_deadline_s

    def service_actions(self) -> None:
        # Called by serve_forever between polls (0.5 s): end the connections past their deadline.
        now = time.monotonic()
        with self._conn_lock:
            for fd, deadline in list(self._deadlines.items()):
                if deadline <= now:
                    self._deadlines[fd] = math.inf  # once is enough
                    self.deadline_closed += 1
                    try:  # a thread blocked reading from it wakes up with EOF and ends
                        _shutdown_fd(fd)
                    except OSError:
                        pass

    def finish_request(self, request, client_address) -> None:
        # The TLS handshake runs here, in the request's own thread, so a slow or hostile client
        # cannot stall accept() for everyone else.
        if self.tls is None:
            return super().finish_request(request, client_address)
        request.settimeout(30)
        fd = request.fileno()
        try:
            tls_sock = self.tls.wrap_socket(request, server_side=True)
        except (ssl.SSLError, OSError) as e:
            log.info("http %s: TLS handshake refused: %s", client_address[0], getattr(e, "reason", None) or e)
            return
        try:
            super().finish_request(tls_sock, client_address)
        finally:
            with self._conn_lock:  # the fd closes here, before process_request_thread releases the slot
                self._deadlines.pop(fd, None)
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
