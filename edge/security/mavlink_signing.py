"""MAVLink 2 message signing for the daemon's autopilot link (pymavlink ``setup_signing``).

With a key, everything we send is signed, and what we receive must carry a valid signature from
the same 32-byte key: unsigned (and MAVLink 1) or badly signed messages are dropped by the parser
before any handler sees them (they count as ``BAD_DATA``), unless ``require`` is off or the message
is in ``allow_unsigned`` (default RADIO_STATUS: SiK radios inject it unsigned, as ArduPilot allows).

Key file (a secret file, chmod 600): 64 hex characters (what ``edge-keygen mavlink`` writes, and
what the autopilot's key is set to, e.g. MAVProxy ``signing setup`` or a SETUP_SIGNING message)
or exactly 32 raw bytes.

Replays after a restart: the signing timestamps (ours, and the last one verified per stream) are
kept in a state file (``state_file``, in the daemon's state directory), written atomically at most
every ``SAVE_EVERY_S`` while messages arrive and at shutdown (:meth:`save`), and read back at
start: a stream's replayed packets stay older than what was last accepted, and our own timestamp
starts from max(clock, stored), as the MAVLink 2 signing spec asks ("at least once a minute").

One fix over pymavlink 2.4's receive check: it records a stream's timestamp *before* checking the
signature, so one forged packet with a huge timestamp would make every genuine message after it
look like a replay (a denial of service by anyone on the radio). Here the signature is verified
first and only a verified message moves the stream's timestamp.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import struct
import time
import types
from pathlib import Path
from typing import Iterable

from ..durable import write_atomic
from .secrets import Secret, SecretFileError, read_secret

__all__ = ["MavlinkSigning", "load_signing_key", "KEY_BYTES", "DEFAULT_ALLOW_UNSIGNED", "SAVE_EVERY_S"]

log = logging.getLogger("edge.mavlink")

KEY_BYTES = 32
DEFAULT_ALLOW_UNSIGNED = ("RADIO_STATUS",)
_NEW_STREAM_WINDOW = 6000 * 1000  # 1 minute in the signing timestamp's 10 us units (MAVLink spec)
_TS = struct.Struct("<IH")
_LOG_EVERY_S = 60.0
SAVE_EVERY_S = 10.0  # signing state written at most this often while messages arrive (spec: >= once a minute)
_TS_PER_S = 100_000  # the signing timestamp counts 10 us units
_STATE_VERSION = 1


def load_signing_key(path: str) -> Secret:
    """Read a 32-byte key from a secret file (64 hex characters, or 32 raw bytes)."""
    raw = read_secret(path, "MAVLink signing key", strip=False)
    data = raw.reveal()
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return Secret(bytes.fromhex(text.decode("ascii")), raw.source)
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == KEY_BYTES:
        return Secret(data, raw.source)
    raise SecretFileError(f"MAVLink signing key file {raw.source}: expected 64 hex characters or 32 raw bytes "
                          f"(got {len(data)} bytes); make one with `edge-keygen mavlink FILE`")


def _check_signature(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's MAVLink.check_signature, verifying the signature before it trusts the timestamp."""
    signing = mav.signing
    link_id = msgbuf[-13]
    tlow, thigh = _TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    sig = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(sig, bytes(msgbuf[-6:])):
        return False
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False  # replayed (or reordered) message
    elif timestamp + _NEW_STREAM_WINDOW < signing.timestamp:
        return False  # a "new" stream more than a minute in the past: an old recording
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


class MavlinkSigning:
    """Signing set-up for one link; pass ``setup`` to ``MavlinkLink(on_open=[...])``."""

    def __init__(self, key: Secret | bytes, require: bool = True,
                 allow_unsigned: Iterable[str] = DEFAULT_ALLOW_UNSIGNED, link_id: int = 0,
                 state_file: str | None = None):
        key = key if isinstance(key, Secret) else Secret(bytes(key))
        if len(key.reveal()) != KEY_BYTES:
            raise ValueError(f"MAVLink signing key must be {KEY_BYTES} bytes")
        if not 0 <= link_id <= 255:
            raise ValueError(f"mavlink signing link_id must be 0..255, got {link_id!r}")
        from edge.mavlink.link import mavlink

        self.key, self.require, self.link_id = key, require, link_id
        self.allow_unsigned = tuple(allow_unsigned)
        self._allow_ids = set()
        for name in self.allow_unsigned:
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise ValueError(f"mavlink signing: unknown message {name!r} in signing_allow_unsigned")
            self._allow_ids.add(msg_id)
        self._names = {getattr(mavlink, n): n[len("MAVLINK_MSG_ID_"):] for n in dir(mavlink)
                       if n.startswith("MAVLINK_MSG_ID_")}
        self.ignored = 0
        self._ignored_logged = 0
        self._last_log = -1e9
        self._conn = None
        self.state_file = Path(state_file) if state_file else None
        self._saved: dict | None = None  # what the state file holds now
        self._next_save = 0.0
        self._save_warned = False
        self.restored_streams = 0

    @classmethod
    def from_config(cls, m) -> "MavlinkSigning | None":
        """From the daemon's [mavlink] section (edge.daemon.config.MavlinkSection); None when no
        signing_key_file is set."""
        if not m.signing_key_file:
            return None
        return cls(load_signing_key(m.signing_key_file), require=m.signing_require,
                   allow_unsigned=m.signing_allow_unsigned, link_id=m.signing_link_id,
                   state_file=m.signing_state_file or None)

    def describe(self) -> str:
        if not self.require:
            mode = "unsigned messages still accepted"
        elif self.allow_unsigned:
            mode = f"unsigned messages ignored except {', '.join(self.allow_unsigned)}"
        else:
            mode = "unsigned messages ignored"
        state = f", state in {self.state_file}" if self.state_file else ""
        return f"signing on (key from {self.key.source or 'memory'}, link id {self.link_id}{state}; {mode})"

    def setup(self, conn) -> None:
        """The on_open hook: sign outgoing, verify incoming, before the first byte is sent."""
        conn.setup_signing(self.key.reveal(), sign_outgoing=True, allow_unsigned_callback=self._allow,
                           link_id=self.link_id)
        conn.mav.check_signature = types.MethodType(_check_signature, conn.mav)
        self._conn = conn
        if self.state_file is not None:
            self._restore(conn.mav.signing)
        log.info("mavlink: %s", self.describe())

    # -- the state that survives a restart ----------------------------------------------------

    def _restore(self, signing) -> None:
        try:
            state = json.loads(self.state_file.read_text())
            if state.get("version") != _STATE_VERSION:
                raise ValueError(f"version {state.get('version')!r}, this code reads {_STATE_VERSION}")
            ours = int(state["timestamp"])
            streams = {(int(a), int(b), int(c)): int(t) for a, b, c, t in state["streams"]}
            if ours < 0 or any(t < 0 for t in streams.values()):
                raise ValueError("negative timestamp")
        except FileNotFoundError:
            log.info("mavlink: no signing state in %s yet (first start)", self.state_file)
            return
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("mavlink: signing state %s is unusable (%s); starting from the clock, so packets from"
                        " the minute before this start could be replayed once", self.state_file, e)
            return
        # Our own messages may have run up to SAVE_EVERY_S past the save before a kill -9.
        signing.timestamp = max(signing.timestamp, ours + int(SAVE_EVERY_S * _TS_PER_S))
        for stream, t in streams.items():
            signing.stream_timestamps[stream] = max(t, signing.stream_timestamps.get(stream, 0))
        self.restored_streams = len(streams)
        self._saved = self._snapshot(signing)
        log.info("mavlink: signing state restored from %s (%d stream(s))", self.state_file, len(streams))

    @staticmethod
    def _snapshot(signing) -> dict:
        streams = dict(signing.stream_timestamps)  # one C-level copy: safe while the reader adds to it
        return {"version": _STATE_VERSION, "timestamp": int(signing.timestamp),
                "streams": sorted([a, b, c, int(t)] for (a, b, c), t in streams.items())}

    def save(self) -> bool:
        """Write the signing state now if it changed (atomic: the old file or the new one, whole).
        At shutdown, and from :meth:`save_if_due`. False when it could not be written (logged once)."""
        if self.state_file is None or self._conn is None:
            return True
        snap = self._snapshot(self._conn.mav.signing)
        if snap == self._saved:
            return True
        try:
            self.state_file.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.state_file, json.dumps(snap, separators=(",", ":")) + "\n", mode=0o600)
        except OSError as e:
            if not self._save_warned:
                log.warning("mavlink: cannot write the signing state %s (%s); replays of the last minute"
                            " before a restart would be accepted", self.state_file, e.strerror or e)
                self._save_warned = True
            return False
        self._saved, self._save_warned = snap, False
        return True

    def save_if_due(self, msg=None, t_rx: float | None = None) -> None:
        """A MavlinkLink "*" handler: save at most every SAVE_EVERY_S while messages arrive."""
        now = time.monotonic() if t_rx is None else t_rx
        if now >= self._next_save:
            self._next_save = now + SAVE_EVERY_S
            self.save()

    def _allow(self, mav, msg_id: int) -> bool:
        # Called by pymavlink only for a message without a valid signature.
        if not self.require or msg_id in self._allow_ids:
            return True
        self.ignored += 1
        now = time.monotonic()
        if now - self._last_log >= _LOG_EVERY_S:
            log.warning("mavlink: ignored %d unsigned or badly signed message(s) since the last report "
                        "(last: %s); a component without our signing key is on the link",
                        self.ignored - self._ignored_logged, self._names.get(msg_id, f"id {msg_id}"))
            self._last_log, self._ignored_logged = now, self.ignored
        return False

    def stats(self) -> dict:
        s = self._conn.mav.signing if self._conn is not None else None
        return {"good": s.goodsig_count if s else 0, "bad_signature": s.badsig_count if s else 0,
                "unsigned_accepted": s.unsigned_count if s else 0, "ignored": self.ignored}
