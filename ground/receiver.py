"""What edge-ground checks before it stores anything: who is sending (bearer tokens), how often
(per-vehicle rate limits) and whether the envelope header is what a drone writes (JSON schema).

Token file (a secret file, chmod 600), one vehicle per line; the token names the vehicle, so a
drone can only deliver keyframes as itself::

    # vehicle  token (>= 32 characters; `edge-keygen token` makes one)
    uav1       3f0a...
    uav2       9b1c...
"""

from __future__ import annotations

import hashlib
import hmac
import re
import threading
import time
from typing import Any

from edge.outbox.envelope import NAME_PATTERN, valid_name
from edge.security.secrets import SecretFileError, read_secret
from edge.token_bucket import TokenBucket

__all__ = ["TokenTable", "RateLimiter", "HEADER_SCHEMA", "check_header", "HeaderInvalid", "MIN_TOKEN_CHARS"]

MIN_TOKEN_CHARS = 32
_TOKEN_CHARS = re.compile(r"^[\x21-\x7e]+$")  # printable, no spaces: it travels in an HTTP header


class TokenTable:
    """vehicle -> token, compared in constant time (as SHA-256 digests, so lengths do not show)."""

    def __init__(self, tokens: dict[str, bytes], source: str = ""):
        self._digests = {v: hashlib.sha256(t).digest() for v, t in tokens.items()}
        self.source = source

    @classmethod
    def load(cls, path: str) -> "TokenTable":
        secret = read_secret(path, "ground token")
        tokens: dict[str, bytes] = {}
        for n, line in enumerate(secret.text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            # Never echo the line: it holds a token.
            if len(parts) != 2:
                raise SecretFileError(f"ground token file {secret.source} line {n}: expected 'VEHICLE TOKEN'")
            vehicle, token = parts
            if not valid_name(vehicle):
                raise SecretFileError(f"ground token file {secret.source} line {n}: vehicle {vehicle!r} must "
                                      "be 1-64 of [A-Za-z0-9_.-]")
            if len(token) < MIN_TOKEN_CHARS or not _TOKEN_CHARS.fullmatch(token):
                raise SecretFileError(f"ground token file {secret.source} line {n}: the token for {vehicle} must "
                                      f"be >= {MIN_TOKEN_CHARS} printable characters without spaces "
                                      "(make one with `edge-keygen token`)")
            if vehicle in tokens:
                raise SecretFileError(f"ground token file {secret.source} line {n}: vehicle {vehicle} listed twice")
            tokens[vehicle] = token.encode()
        if not tokens:
            raise SecretFileError(f"ground token file {secret.source} lists no vehicles")
        if len(set(tokens.values())) != len(tokens):
            raise SecretFileError(f"ground token file {secret.source}: two vehicles share a token "
                                  "(each vehicle needs its own, or one could pose as the other)")
        return cls(tokens, secret.source)

    def identify(self, presented: str | None) -> str | None:
        """The vehicle whose token this is, else None. Every entry is compared (no early exit)."""
        if not presented:
            return None
        got = hashlib.sha256(presented.encode("utf-8", "replace")).digest()
        found = None
        for vehicle, digest in self._digests.items():
            if hmac.compare_digest(got, digest):
                found = vehicle
        return found

    def digest(self, name: str) -> bytes | None:
        """SHA-256 of ``name``'s token: the key of values derived from it (the viewer's session cookie)."""
        return self._digests.get(name)

    def __len__(self) -> int:
        return len(self._digests)

    def __repr__(self) -> str:
        return f"TokenTable(<{len(self._digests)} vehicles from {self.source or '?'}>)"


class RateLimiter:
    """A token bucket (edge.token_bucket) per key: vehicle, or client address for refused requests."""

    def __init__(self, rate_per_s: float, burst: float, clock=time.monotonic, max_keys: int = 10_000):
        if not rate_per_s > 0 or not burst >= 1:
            raise ValueError(f"rate limit: rate must be > 0 and burst >= 1, got {rate_per_s!r}/{burst!r}")
        self.rate, self.burst, self._clock, self.max_keys = float(rate_per_s), float(burst), clock, max_keys
        self._buckets: dict[str, TokenBucket] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, float]:
        """(allowed, seconds until the next request would be allowed)."""
        now = self._clock()
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                self._forget_full(now)
                bucket = self._buckets[key] = TokenBucket(self.rate, self.burst, self._clock, now)
            wait = bucket.wait_time(now, need=1.0)
            if wait == 0.0:
                bucket.consume(1.0, now)
            return wait == 0.0, wait

    def _forget_full(self, now: float) -> None:
        if len(self._buckets) >= self.max_keys:
            # Many source addresses: forget buckets that have refilled (they would allow anyway).
            for k in [k for k, b in self._buckets.items() if b.refill(now) >= self.burst]:
                del self._buckets[k]


# The header edge.outbox.envelope writes. Anything else is refused before a byte is stored.
HEADER_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "additionalProperties": False,
    "required": ["id", "vehicle", "created", "priority", "content_type", "payload_bytes", "payload_sha256", "meta"],
    "properties": {
        "id": {"type": "string", "pattern": NAME_PATTERN},
        "vehicle": {"type": "string", "pattern": NAME_PATTERN},
        "created": {"type": "number", "minimum": 0},
        "priority": {"type": "number"},
        "content_type": {"type": "string", "pattern": r"^image/[a-z0-9.+-]{1,32}$"},
        "payload_bytes": {"type": "integer", "minimum": 1},
        "payload_sha256": {"type": "string", "pattern": r"^[0-9a-f]{64}$"},
        "meta": {"type": "object", "maxProperties": 256},
        "extra": {"type": "object", "maxProperties": 64},
    },
}


class HeaderInvalid(ValueError):
    pass


_validator = None


def check_header(header: Any) -> None:
    """Raise HeaderInvalid naming the first field that breaks HEADER_SCHEMA."""
    global _validator
    if _validator is None:
        from jsonschema import Draft202012Validator

        _validator = Draft202012Validator(HEADER_SCHEMA)
    err = next(iter(sorted(_validator.iter_errors(header), key=lambda e: list(e.absolute_path))), None)
    if err is not None:
        where = "/".join(str(p) for p in err.absolute_path) or "header"
        msg = err.message if len(err.message) <= 200 else err.message[:200] + "..."
        raise HeaderInvalid(f"envelope: metadata {where}: {msg}")
