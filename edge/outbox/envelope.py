"""The keyframe envelope: the exact bytes an outbox item is stored as and sent as.

One self-describing blob (magic, header length, JSON header, JPEG payload) so that:
the item file alone can rebuild a lost or corrupt index, every transport sends the same
bytes (the bandwidth budget counts what really goes on the wire), and the ground checks
the payload's SHA-256 before it acks.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

__all__ = ["MAGIC", "Envelope", "EnvelopeError", "encode", "decode", "decode_header", "valid_name", "NAME_PATTERN",
           "MAX_DEPTH"]

MAGIC = b"MNKF\x01"
_LEN = struct.Struct(">I")
_PREFIX = len(MAGIC) + _LEN.size
# A header is metadata (pose, scores, ids), never image data: anything bigger is garbage.
MAX_HEADER_BYTES = 1 << 20
# The header nests 3 deep (header, meta, a pose list); anything past this is an attack on the
# parser (5000 levels make json.loads raise RecursionError) or on whatever walks it later.
MAX_DEPTH = 32


class EnvelopeError(ValueError):
    """The bytes are not a valid keyframe envelope."""


@dataclass
class Envelope:
    id: str
    vehicle: str
    created: float  # wall-clock seconds (UTC epoch) at enqueue
    priority: float
    payload: bytes
    meta: dict[str, Any] = field(default_factory=dict)
    content_type: str = "image/jpeg"
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. re-encode provenance

    def header(self) -> dict[str, Any]:
        h = {
            "id": self.id,
            "vehicle": self.vehicle,
            "created": self.created,
            "priority": self.priority,
            "content_type": self.content_type,
            "payload_bytes": len(self.payload),
            "payload_sha256": hashlib.sha256(self.payload).hexdigest(),
            "meta": self.meta,
        }
        if self.extra:
            h["extra"] = self.extra
        return h


def encode(env: Envelope) -> bytes:
    try:
        header = json.dumps(env.header(), separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise EnvelopeError(f"envelope: metadata of item {env.id} is not JSON-serialisable: {e}") from None
    if len(header) > MAX_HEADER_BYTES:
        raise EnvelopeError(f"envelope: metadata of item {env.id} is {len(header)} bytes (max {MAX_HEADER_BYTES})")
    return b"".join((MAGIC, _LEN.pack(len(header)), header, env.payload))


def decode_header(blob: bytes) -> tuple[dict[str, Any], int]:
    """Parse and check the header; returns (header, payload offset). Does not hash the payload."""
    if len(blob) < _PREFIX or blob[: len(MAGIC)] != MAGIC:
        raise EnvelopeError("envelope: not a keyframe envelope (bad magic)")
    (hlen,) = _LEN.unpack_from(blob, len(MAGIC))
    if hlen > MAX_HEADER_BYTES or _PREFIX + hlen > len(blob):
        raise EnvelopeError(f"envelope: truncated or garbage header (length {hlen}, blob {len(blob)} bytes)")
    header = _parse_header(bytes(blob[_PREFIX : _PREFIX + hlen]))
    if not isinstance(header, dict):
        raise EnvelopeError("envelope: header is not a JSON object")
    for key, typ in (("id", str), ("vehicle", str), ("payload_bytes", int), ("payload_sha256", str)):
        if not isinstance(header.get(key), typ):
            raise EnvelopeError(f"envelope: header field {key!r} missing or not {typ.__name__}")
    if not valid_name(header["id"]) or not valid_name(header["vehicle"]):
        raise EnvelopeError(f"envelope: id/vehicle must be [A-Za-z0-9_.-]{{1,64}}, got {header['id']!r}/{header['vehicle']!r}")
    off = _PREFIX + hlen
    if len(blob) - off != header["payload_bytes"]:
        raise EnvelopeError(
            f"envelope: item {header['id']} payload is {len(blob) - off} bytes, header says {header['payload_bytes']}"
        )
    return header, off


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):  # 1e999 parses to inf
        raise ValueError(f"number {text[:20]} is out of range")
    return v


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _parse_header(raw: bytes) -> Any:
    """Strict JSON: no NaN/Infinity (they would end up in files that are not JSON), at most
    MAX_DEPTH levels; every failure is an EnvelopeError."""
    try:
        header = json.loads(raw, parse_float=_finite, parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EnvelopeError(f"envelope: header is not JSON: {e}") from None
    except RecursionError:
        raise EnvelopeError(f"envelope: header nests deeper than {MAX_DEPTH} levels") from None
    except ValueError as e:  # a non-finite number, or an integer too long to convert
        raise EnvelopeError(f"envelope: header is not strict JSON: {e}") from None
    stack = [(header, 1)]
    while stack:  # iterative, so the check itself cannot overflow
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise EnvelopeError(f"envelope: header nests deeper than {MAX_DEPTH} levels")
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))
    return header


def decode(blob: bytes) -> Envelope:
    """Parse a full envelope and verify its payload hash."""
    h, off = decode_header(blob)
    payload = bytes(blob[off:])
    if hashlib.sha256(payload).hexdigest() != h["payload_sha256"]:
        raise EnvelopeError(f"envelope: item {h['id']} payload SHA-256 mismatch (corrupted in transit or on disk)")
    return Envelope(
        id=h["id"],
        vehicle=h["vehicle"],
        created=float(h.get("created", 0.0)),
        priority=float(h.get("priority", 0.0)),
        payload=payload,
        meta=h.get("meta") or {},
        content_type=h.get("content_type", "image/jpeg"),
        extra=h.get("extra") or {},
    )


# Ids and vehicle names become file and directory names on the ground and MQTT topic levels: no
# separators, wildcards, not "." or "..". The regular-expression form, for schemas and tools
# (in Python, match it with re.fullmatch: "$" also matches before a trailing newline).
NAME_PATTERN = r"^(?!\.+$)[A-Za-z0-9_.-]{1,64}$"


def valid_name(s: object) -> bool:
    """An id or vehicle name that is safe as a file name and an MQTT topic level."""
    return (isinstance(s, str) and 0 < len(s) <= 64 and s.strip(".") != ""
            and all(c.isalnum() and c.isascii() or c in "_.-" for c in s))

