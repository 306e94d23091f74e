"""The ground viewer: one page (``/viewer/``) and the JSON API it reads (``/v1/...``), served by
edge-ground's HTTP server under the same credentials (ground.viewer_auth). Read-only.

The page (ground/static/) is static and holds no data: it logs in, then polls the API every
couple of seconds. The API is documented in docs/ground.md. Every answer carries headers that
keep the page to this host (a Content-Security-Policy of 'self' only) and out of caches and frames.
"""

from __future__ import annotations

import json
import logging
import math
import re
import sqlite3
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from edge.outbox.envelope import NAME_PATTERN

from .api import GroundAPI
from .http import _peer_vehicle
from .receiver import RateLimiter
from .viewer_auth import Principal, ViewerAuth

__all__ = ["Viewer", "VIEWER_PATH"]

log = logging.getLogger(__name__)

VIEWER_PATH = "/viewer/"
STATIC_DIR = Path(__file__).with_name("static")
_STATIC = {"": ("index.html", "text/html; charset=utf-8"), "viewer.js": ("viewer.js", "text/javascript; charset=utf-8"),
           "viewer.css": ("viewer.css", "text/css; charset=utf-8"), "icon.svg": ("icon.svg", "image/svg+xml")}
_NAME = re.compile(NAME_PATTERN)
_SEGMENT = r"[A-Za-z0-9_.-]{1,64}"  # each one is then checked against NAME_PATTERN (no dot-only names)
_ROUTE = re.compile(rf"^/v1/vehicles/(?P<v>{_SEGMENT})(?:/(?P<what>keyframes|track|stats)"
                    rf"(?:/(?P<id>{_SEGMENT})(?:/(?P<part>image|mask))?)?)?$")
MAX_LOGIN_BYTES = 4096
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
        "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
_HEADERS = {"X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY",
            "Content-Security-Policy": _CSP}


class _BadRequest(ValueError):
    pass


def _param(q: dict[str, list[str]], name: str, default: float, cast=float) -> Any:
    if name not in q:
        return default
    try:
        v = cast(q[name][-1])
    except ValueError:
        raise _BadRequest(f"{name} must be a number, got {q[name][-1]!r}") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise _BadRequest(f"{name} must be finite")
    return v


class Viewer:
    """Routes for :class:`ground.http.GroundHTTPServer`: ``handle_get``/``handle_post`` answer
    and return True for the paths that are the viewer's, else return False and leave the request
    to the receiver. ``secure``: the server speaks TLS (the cookie is then marked Secure)."""

    def __init__(self, api: GroundAPI, auth: ViewerAuth, secure: bool = False, limiter: RateLimiter | None = None):
        self.api, self.auth, self.secure, self.limiter = api, auth, secure, limiter
        self._static = {k: ((STATIC_DIR / f).read_bytes(), ctype) for k, (f, ctype) in _STATIC.items()}

    # -- answers ----------------------------------------------------------------------------

    @staticmethod
    def _send(h, code: int, body: bytes, ctype: str, headers: dict[str, str] | None = None,
              cache: str = "no-store") -> None:
        h.send_response(code)
        h.send_header("Content-Type", ctype)
        h.send_header("Content-Length", str(len(body)))
        h.send_header("Cache-Control", cache)
        for k, v in {**_HEADERS, **(headers or {})}.items():
            h.send_header(k, v)
        h.end_headers()
        h.wfile.write(body)

    def _json(self, h, code: int, obj: Any, headers: dict[str, str] | None = None) -> None:
        self._send(h, code, json.dumps(obj, allow_nan=False).encode(), "application/json", headers)

    def _refuse_auth(self, h, what: str) -> None:
        # Failed logins are rate limited per address, as the receiver's are.
        if self.limiter is not None and not self.limiter.allow(f"addr:{h.client_address[0]}")[0]:
            return self._json(h, 429, {"error": "too many refused requests"}, {"Retry-After": "1"})
        log.info("viewer %s: 401 %s", h.client_address[0], what)
        self._json(h, 401, {"error": what}, {"WWW-Authenticate": 'Bearer realm="edge-ground"'})

    def _who(self, h) -> Principal | None:
        return self.auth.identify(h.headers.get("Authorization"), h.headers.get("Cookie"), _peer_vehicle(h.connection))

    # -- GET --------------------------------------------------------------------------------

    def handle_get(self, h) -> bool:
        url = urlsplit(h.path)
        path = url.path
        if path == "/":
            self._send(h, 302, b"", "text/plain", {"Location": VIEWER_PATH})
            return True
        if path.startswith(VIEWER_PATH) and path[len(VIEWER_PATH):] in self._static:
            body, ctype = self._static[path[len(VIEWER_PATH):]]
            self._send(h, 200, body, ctype)  # the page and its code hold no data: no login needed
            return True
        item_url = self._item_url(h, path)
        if not (path in ("/v1/me", "/v1/vehicles", "/v1/resolve") or path.startswith("/v1/vehicles/") or item_url):
            return False
        who = self._who(h)
        if who is None:
            self._refuse_auth(h, "log in: Authorization: Bearer TOKEN, or POST the token to /v1/session")
            return True
        if item_url:  # the receiver's item URL, which the daemon's CAMERA_IMAGE_CAPTURED.file_url names
            path = f"/v1/vehicles/{item_url[0]}/keyframes/{item_url[1]}/image"
        try:
            self._api_get(h, who, path, parse_qs(url.query))
        except _BadRequest as e:
            self._json(h, 400, {"error": str(e)})
        except sqlite3.Error as e:  # a broken or locked index: say so, in one line
            log.error("viewer: cannot read the store's index: %s", e)
            self._json(h, 500, {"error": f"ground: cannot read the store's index: {e}"})
        return True

    def _api_get(self, h, who: Principal, path: str, q: dict[str, list[str]]) -> None:
        api = self.api
        if path == "/v1/me":
            return self._json(h, 200, {**who.to_dict(), "open": self.auth.open})
        if path == "/v1/vehicles":
            return self._json(h, 200, api.vehicles(who.vehicles))
        if path == "/v1/resolve":
            found = api.resolve((q.get("file_url") or [""])[-1])
            if found is None or not who.may_see(found[0]):
                return self._json(h, 404, {"error": "that file_url names no keyframe stored here"})
            base = f"/v1/vehicles/{found[0]}/keyframes/{found[1]}"
            return self._json(h, 200, {"vehicle": found[0], "id": found[1], "url": base, "image_url": f"{base}/image"})
        m = _ROUTE.match(path)
        if m is not None and not all(_NAME.match(g) for g in (m["v"], m["id"]) if g is not None):
            m = None
        vehicle = m and m["v"]
        if m is None or not who.may_see(vehicle) or not api.has_vehicle(vehicle):
            return self._json(h, 404, {"error": f"no such vehicle or path {path}"})  # others' vehicles do not show
        what, item_id, part = m["what"], m["id"], m["part"]
        if what is None:
            return self._json(h, 200, api.stats(vehicle))
        if what in ("track", "stats") and item_id is not None:
            return self._json(h, 404, {"error": f"no such path {path}"})
        if what == "track":
            return self._json(h, 200, api.track(vehicle, _param(q, "limit", 20000, int)))
        if what == "stats":
            try:
                return self._json(h, 200, api.stats(vehicle, _param(q, "window_s", 600.0), _param(q, "bin_s", 10.0)))
            except ValueError as e:
                raise _BadRequest(str(e)) from None
        if item_id is None:
            try:
                page = api.keyframes(vehicle, _param(q, "limit", 100, int), (q.get("before") or [None])[-1],
                                     (q.get("order") or ["captured"])[-1])
            except ValueError as e:
                raise _BadRequest(str(e)) from None
            return self._json(h, 200, page)
        if part is None:
            rec = api.keyframe(vehicle, item_id)
            return self._json(h, 200, rec) if rec is not None else self._json(h, 404, {"error": f"no keyframe {item_id}"})
        if part == "image":
            img = api.image(vehicle, item_id)
            if img is None:
                return self._json(h, 404, {"error": f"no image for {item_id}"})
            return self._send(h, 200, img[0], img[1], cache="private, max-age=86400")  # a stored image never changes
        png = api.mask(vehicle, item_id)
        if png is None:
            return self._json(h, 404, {"error": f"keyframe {item_id} came without a text mask"})
        self._send(h, 200, png, "image/png", cache="private, max-age=86400")

    @staticmethod
    def _item_url(h, path: str) -> tuple[str, str] | None:
        """(vehicle, id) when ``path`` is ``<receiver path>/<vehicle>/<id>.jpg``."""
        prefix = h.server.path.rstrip("/") + "/"
        if not (path.startswith(prefix) and path.endswith(".jpg")):
            return None
        parts = path[len(prefix): -len(".jpg")].split("/")
        if len(parts) != 2 or not all(_NAME.match(x) for x in parts):
            return None
        return parts[0], parts[1]

    # -- POST (log in, log out) ---------------------------------------------------------------

    def handle_post(self, h) -> bool:
        path = urlsplit(h.path).path
        if path not in ("/v1/session", "/v1/session/logout"):
            return False
        try:
            n = int(h.headers.get("Content-Length", "0"))
        except ValueError:
            n = -1
        if not 0 <= n <= MAX_LOGIN_BYTES:
            h.close_connection = True
            self._json(h, 413, {"error": f"body must be 0..{MAX_LOGIN_BYTES} bytes"}, {"Connection": "close"})
            return True
        body = h.rfile.read(n) if n else b""
        if path == "/v1/session/logout":
            self._json(h, 200, {"logged_out": True}, {"Set-Cookie": self.auth.clear_cookie(self.secure)})
            return True
        if not self.auth.takes_tokens:
            self._json(h, 400, {"error": "this ground takes no tokens: " + (
                "it is open" if self.auth.open else "your client certificate logs you in")})
            return True
        ctype = h.headers.get("Content-Type", "").split(";", 1)[0].strip().lower()
        try:
            if ctype == "application/json":
                token = json.loads(body or b"{}").get("token", "")
            else:  # a plain HTML form or curl -d token=...
                token = (parse_qs(body.decode("utf-8", "strict")).get("token") or [""])[-1]
        except (ValueError, AttributeError):
            token = None
        if not isinstance(token, str):
            self._json(h, 400, {"error": 'send {"token": "..."} as JSON or token=... as a form'})
            return True
        who = self.auth.login(token, _peer_vehicle(h.connection))
        if who is None:
            self._refuse_auth(h, "invalid token")
            return True
        log.info("viewer %s: %s %s logged in", h.client_address[0], who.kind, who.name)
        self._json(h, 200, {**who.to_dict(), "expires_in_s": self.auth.session_s},
                   {"Set-Cookie": self.auth.set_cookie(who, self.secure)})
        return True
