"""Who may look at the ground viewer and its JSON API (docs/ground.md, "Who may look").

The credentials are edge-ground's own. A vehicle's bearer token (``--token-file``) shows that
vehicle only. A viewer token (``--viewer-token-file``: the token file's format, with a viewer's
name in place of the vehicle) shows every vehicle and cannot deliver anything. Under mutual TLS
with no tokens, the client certificate's vehicle is who is looking. Without any of these the
viewer is open, as the receiver is.

A browser logs in once with a token and gets a session cookie derived from it,
``kind~name~expiry~HMAC-SHA256(key=SHA-256(token), kind|name|expiry)``. The browser never keeps
the token, the ground keeps no session state, and a cookie stops working when its token leaves
the file (at the ground's next start) or when it expires. Everything these credentials open is
read-only.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import time
from dataclasses import dataclass

from edge.outbox.envelope import NAME_PATTERN

from .receiver import TokenTable

__all__ = ["Principal", "ViewerAuth", "COOKIE", "SESSION_S"]

COOKIE = "edge_ground_session"
SESSION_S = 12 * 3600
_NAME = re.compile(NAME_PATTERN)
_KINDS = ("vehicle", "viewer")  # the kinds a session cookie may carry: those that log in with a token


@dataclass(frozen=True)
class Principal:
    name: str  # the vehicle or viewer; "" on an open ground
    kind: str  # "vehicle", "viewer", "certificate" or "open"
    vehicles: frozenset[str] | None  # the vehicles it may see; None: all of them

    def may_see(self, vehicle: str) -> bool:
        return self.vehicles is None or vehicle in self.vehicles

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind,
                "vehicles": None if self.vehicles is None else sorted(self.vehicles)}


class ViewerAuth:
    def __init__(self, tokens: TokenTable | None = None, viewer_tokens: TokenTable | None = None,
                 client_ca: bool = False, session_s: float = SESSION_S, clock=time.time):
        self.tokens, self.viewer_tokens, self.client_ca = tokens, viewer_tokens, client_ca
        self.session_s, self._clock = session_s, clock

    @property
    def open(self) -> bool:
        return self.tokens is None and self.viewer_tokens is None and not self.client_ca

    @property
    def takes_tokens(self) -> bool:
        return self.tokens is not None or self.viewer_tokens is not None

    def _principal(self, kind: str, name: str, cert_vehicle: str | None) -> Principal | None:
        if kind == "viewer":
            return Principal(name, "viewer", None)
        # A vehicle's token under mutual TLS must come with that vehicle's certificate (as on upload).
        if self.client_ca and cert_vehicle != name:
            return None
        return Principal(name, "vehicle", frozenset({name}))

    def login(self, token: str, cert_vehicle: str | None = None) -> Principal | None:
        """The principal a presented token stands for, else None."""
        token = token.strip()
        if not token:
            return None
        if self.viewer_tokens is not None and (name := self.viewer_tokens.identify(token)) is not None:
            return self._principal("viewer", name, cert_vehicle)
        if self.tokens is not None and (name := self.tokens.identify(token)) is not None:
            return self._principal("vehicle", name, cert_vehicle)
        return None

    def identify(self, authorization: str | None, cookie_header: str | None,
                 cert_vehicle: str | None = None) -> Principal | None:
        """Who sent a request: its bearer token, else its session cookie, else (no tokens
        configured) its client certificate; on an open ground, everyone. None: nobody we know."""
        if self.open:
            return Principal("", "open", None)
        if self.takes_tokens:
            scheme, _, token = (authorization or "").partition(" ")
            if scheme.lower() == "bearer":
                return self.login(token, cert_vehicle)
            session = _cookie(cookie_header, COOKIE)
            return self._from_session(session, cert_vehicle) if session else None
        return Principal(cert_vehicle, "certificate", frozenset({cert_vehicle})) if cert_vehicle else None

    def _key(self, kind: str, name: str) -> bytes | None:
        table = self.viewer_tokens if kind == "viewer" else self.tokens
        return table.digest(name) if table is not None else None

    @staticmethod
    def _mac(key: bytes, kind: str, name: str, expiry: int) -> str:
        return hmac.new(key, f"edge-ground viewer session|{kind}|{name}|{expiry}".encode(), hashlib.sha256).hexdigest()

    def session_value(self, principal: Principal) -> str:
        key = self._key(principal.kind, principal.name)
        if principal.kind not in _KINDS or key is None:
            raise ValueError(f"no session for a {principal.kind} principal")
        expiry = int(self._clock() + self.session_s)
        return f"{principal.kind}~{principal.name}~{expiry}~{self._mac(key, principal.kind, principal.name, expiry)}"

    def _from_session(self, value: str, cert_vehicle: str | None) -> Principal | None:
        parts = value.split("~")
        if len(parts) != 4 or parts[0] not in _KINDS or not _NAME.match(parts[1]) or not parts[2].isdigit():
            return None
        kind, name, expiry = parts[0], parts[1], int(parts[2])
        key = self._key(kind, name)
        if key is None or expiry < self._clock() or not hmac.compare_digest(parts[3], self._mac(key, kind, name, expiry)):
            return None
        return self._principal(kind, name, cert_vehicle)

    def set_cookie(self, principal: Principal, secure: bool) -> str:
        """The Set-Cookie value that logs ``principal`` in (HttpOnly, SameSite=Strict)."""
        return (f"{COOKIE}={self.session_value(principal)}; Path=/; Max-Age={int(self.session_s)}; HttpOnly; "
                f"SameSite=Strict" + ("; Secure" if secure else ""))

    @staticmethod
    def clear_cookie(secure: bool) -> str:
        return f"{COOKIE}=; Path=/; Max-Age=0; HttpOnly; SameSite=Strict" + ("; Secure" if secure else "")


def _cookie(header: str | None, name: str) -> str | None:
    for part in (header or "").split(";"):
        k, sep, v = part.strip().partition("=")
        if sep and k == name:
            return v.strip()
    return None
