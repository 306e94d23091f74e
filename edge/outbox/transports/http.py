"""HTTP transport: POST each envelope to the ground receiver; a 200 answer is the ack.

Security (docs/security.md): an ``https://`` URL verifies the receiver against ``ca_file`` (else
the system CAs); ``cert_file``/``key_file`` add a client certificate (mutual TLS); ``token_file``
holds this vehicle's bearer token (chmod 600). A token is never sent over plain http:// to
anything but a loopback address. Refusals of our credentials (401/403) and rate limiting (429)
back the whole link off; they are not the item's fault.
"""

from __future__ import annotations

import http.client
import json
import ssl
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from ...security.secrets import read_secret
from ...security.tls import client_context, is_loopback
from . import ItemRejected, LinkDown, Transport
from ..config_dict import from_dict

__all__ = ["HTTPConfig", "HTTPTransport", "CONTENT_TYPE"]

CONTENT_TYPE = "application/x-mininet-keyframe"


@dataclass
class HTTPConfig:
    url: str = "http://127.0.0.1:8080/v1/keyframes"  # the edge-ground endpoint
    timeout_s: float = 15.0  # connect + response timeout per item
    token_file: str | None = None  # this vehicle's bearer token for edge-ground --token-file (chmod 600)
    ca_file: str | None = None  # https: verify the receiver against this CA (PEM); default: the system CAs
    cert_file: str | None = None  # https: client certificate (mutual TLS; its CN is the vehicle) ...
    key_file: str | None = None  # ... and its private key (chmod 600)

    def validate(self) -> "HTTPConfig":
        u = urlsplit(self.url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"http.url: must be http(s)://host[:port]/path, got {self.url!r}")
        if not self.timeout_s > 0:
            raise ValueError(f"http.timeout_s: must be > 0, got {self.timeout_s!r}")
        for name in ("token_file", "ca_file", "cert_file", "key_file"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"http.{name}: must be a non-empty string, got {v!r}")
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("http.cert_file and http.key_file go together (mutual TLS needs both)")
        if u.scheme == "http" and (self.ca_file or self.cert_file):
            raise ValueError(f"http.ca_file/cert_file need an https:// url, got {self.url!r}")
        if u.scheme == "http" and self.token_file and not is_loopback(u.hostname):
            raise ValueError(f"http.token_file: would send the token in clear to {u.hostname}; use an https:// url")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "HTTPConfig":
        return from_dict(cls, "http", d)


class HTTPTransport(Transport):
    name = "http"

    def __init__(self, config: HTTPConfig):
        self.config = config.validate()
        u = urlsplit(config.url)
        self._tls = u.scheme == "https"
        self._host, self._port, self._path = u.hostname, u.port or (443 if self._tls else 80), u.path or "/"
        self._conn: http.client.HTTPConnection | None = None
        self._acks: list[str] = []
        # Loaded now, so a missing or world-readable secret stops the uplink before it starts.
        self._token = read_secret(config.token_file, "http token") if config.token_file else None
        self._ctx: ssl.SSLContext | None = None
        if self._tls:
            if config.ca_file:
                self._ctx = client_context(config.ca_file, config.cert_file, config.key_file, who="http")
            else:
                self._ctx = ssl.create_default_context()
                self._ctx.minimum_version = ssl.TLSVersion.TLSv1_2

    def describe(self) -> str:
        auth = "token" if self._token is not None else "no token"
        if self.config.cert_file:
            auth += " + client certificate"
        return f"http {self.config.url} ({auth})"

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            if self._tls:
                self._conn = http.client.HTTPSConnection(self._host, self._port, timeout=self.config.timeout_s,
                                                         context=self._ctx)
            else:
                self._conn = http.client.HTTPConnection(self._host, self._port, timeout=self.config.timeout_s)
        return self._conn

    def send(self, item_id: str, blob: bytes) -> None:
        conn = self._connection()
        headers = {"Content-Type": CONTENT_TYPE, "X-Item-Id": item_id}
        if self._token is not None:
            headers["Authorization"] = "Bearer " + self._token.text()
        try:
            conn.request("POST", self._path, body=blob, headers=headers)
            resp = conn.getresponse()
            body = resp.read()
        except ssl.SSLCertVerificationError as e:
            self.close()
            raise LinkDown(f"http: {self.config.url}: receiver certificate not trusted ({e.verify_message})") from None
        except (OSError, http.client.HTTPException) as e:
            self.close()
            raise LinkDown(f"http: {self.config.url} unreachable: {e}") from None
        if resp.will_close:
            self.close()
        if resp.status == 200:
            try:
                acked = json.loads(body).get("id")
            except (ValueError, AttributeError):
                acked = None
            if acked != item_id:
                raise ItemRejected(f"http: receiver answered 200 without acking {item_id}")
            self._acks.append(item_id)
            return
        msg = body[:200].decode("utf-8", "replace").strip()
        if resp.status >= 500:
            raise LinkDown(f"http: receiver error {resp.status}: {msg}")
        if resp.status in (401, 403):
            # Our token/certificate, or the vehicle it names, is wrong: every item would fail alike.
            raise LinkDown(f"http: receiver refused our credentials: {resp.status} {msg}")
        if resp.status == 429:
            raise LinkDown(f"http: receiver rate limit: {msg}")
        raise ItemRejected(f"http: receiver refused {item_id}: {resp.status} {msg}")

    def poll_acks(self, timeout: float) -> list[str]:
        if not self._acks and timeout > 0:
            # Acks arrive synchronously in send(); nothing can come while we wait.
            import time

            time.sleep(timeout)
        out, self._acks = self._acks, []
        return out

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
