"""The ground store: keyframes and metadata on disk, de-duplicated by item id, acked once durable.

Layout under ``root``: ``<vehicle>/<id>.jpg`` and ``<vehicle>/<id>.json`` (header + receipt),
and ``ground.db`` (index of keyframes, a log of every arrival, duplicates included, and counts
of refused requests per sender and status). A repeated id is acked again (the drone may have
missed the first ack) but stored once. Every envelope header is checked against the schema
(ground.receiver) before anything is written.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from edge.durable import is_disk_full, write_atomic
from edge.outbox import envelope as env_mod

from .receiver import HeaderInvalid, check_header

__all__ = ["GroundStore", "GroundDiskFull", "GroundRefused", "GroundFailed", "Received", "QUARANTINE_DIR"]

log = logging.getLogger(__name__)

QUARANTINE_DIR = "ground.quarantine"  # messages that failed max_attempts times, kept for a person
# Names in the store root that are not vehicle folders; a vehicle may not be called these.
_RESERVED = {"ground.db", "ground.db-wal", "ground.db-shm", QUARANTINE_DIR}
_MAX_TRACKED = 1000  # failing messages remembered for their attempt count (oldest forgotten first)


class GroundDiskFull(OSError):
    pass


class GroundFailed(RuntimeError):
    """Storing failed for a reason that is neither the envelope's nor the disk's (a locked database,
    a bug): the message is not acked, so the sender tries again."""


@dataclass(frozen=True)
class Received:
    id: str
    duplicate: bool
    quarantined: bool = False  # failed max_attempts times: kept under ground.quarantine/, acked


class GroundRefused(ValueError):
    """An envelope this sender may not store (HTTP status in ``code``: 403 or 409)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class GroundStore:
    """``max_attempts``: how often one message (the same bytes) may fail in :meth:`receive` before
    it is quarantined."""

    def __init__(self, root: str | Path, max_attempts: int = 3):
        self.root = Path(root)
        self.max_attempts = max_attempts
        self.failures = 0  # messages whose handling raised something unexpected
        self.quarantined = 0
        self._attempts: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._attempts_lock = threading.Lock()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.root / "ground.db", isolation_level=None, check_same_thread=False,
                                   timeout=10.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # we ack only what is durable
        self._db.executescript(
            """
            CREATE TABLE IF NOT EXISTS keyframes(
                id TEXT PRIMARY KEY, vehicle TEXT NOT NULL, created REAL, priority REAL,
                received REAL NOT NULL, nbytes INTEGER NOT NULL, via TEXT NOT NULL,
                duplicates INTEGER NOT NULL DEFAULT 0);
            CREATE TABLE IF NOT EXISTS arrivals(
                seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL, t REAL NOT NULL,
                nbytes INTEGER NOT NULL, duplicate INTEGER NOT NULL, via TEXT NOT NULL);
            CREATE INDEX IF NOT EXISTS arrivals_t ON arrivals(t);
            CREATE INDEX IF NOT EXISTS keyframes_received ON keyframes(vehicle, received);
            CREATE INDEX IF NOT EXISTS keyframes_created ON keyframes(vehicle, created);
            CREATE TABLE IF NOT EXISTS refusals(
                vehicle TEXT NOT NULL, code INTEGER NOT NULL, count INTEGER NOT NULL, last REAL NOT NULL,
                error TEXT NOT NULL, PRIMARY KEY (vehicle, code));
            """
        )
        self._refusals: dict[tuple[str, int], tuple[int, float, str]] = {}  # not yet written
        self._refusals_written = 0.0

    def store(self, blob: bytes, via: str, vehicle: str | None = None,
              item_id: str | None = None) -> tuple[env_mod.Envelope, bool]:
        """Verify and store one envelope; returns (envelope, was_duplicate).

        ``vehicle``/``item_id``: what the sender is authenticated as / the id it addressed; an
        envelope claiming anything else is refused (GroundRefused 403). An id already stored for
        another vehicle is refused (409) rather than acked as that vehicle's duplicate. Raises
        EnvelopeError on garbage or a header that breaks the schema. Each refusal is counted
        (:meth:`note_refusal`) under ``vehicle``."""
        try:
            return self._store(blob, via, vehicle, item_id)
        except GroundRefused as e:
            self.note_refusal(vehicle, e.code, str(e))
            raise
        except env_mod.EnvelopeError as e:
            self.note_refusal(vehicle, 400, str(e))
            raise
        except GroundDiskFull as e:
            self.note_refusal(vehicle, 507, str(e))
            raise

    def receive(self, blob: bytes, via: str, vehicle: str | None = None, item_id: str | None = None) -> Received:
        """:meth:`store` for a receiver: whatever happens, one message cannot stop reception.

        EnvelopeError, GroundRefused and GroundDiskFull pass through (the sender's fault, or the
        disk's). Anything else is counted and logged and raises GroundFailed (not acked: the sender
        retries), until the same bytes have failed ``max_attempts`` times: then they are written to
        ``ground.quarantine/`` and reported as quarantined, so the drone stops resending what the
        ground cannot take and nothing is lost."""
        try:
            env, dup = self.store(blob, via, vehicle=vehicle, item_id=item_id)
            return Received(env.id, dup)
        except (env_mod.EnvelopeError, GroundRefused, GroundDiskFull):
            raise
        except Exception as e:
            why = f"{type(e).__name__}: {str(e)[:200]}"
        key = hashlib.sha256(blob).hexdigest()
        with self._attempts_lock:
            self.failures += 1
            n = self._attempts.pop(key, 0) + 1
            if n < self.max_attempts:
                self._attempts[key] = n
                while len(self._attempts) > _MAX_TRACKED:
                    self._attempts.popitem(last=False)
        name = item_id or "unknown"
        if n < self.max_attempts:
            log.error("ground %s: storing %s failed (attempt %d of %d): %s; not acked, the sender will retry",
                      via, name, n, self.max_attempts, why)
            raise GroundFailed(f"ground: storing {name} failed: {why}")
        path = self._quarantine(blob, key, via, vehicle, item_id, why)
        log.error("ground %s: %s failed %d times (%s); kept as %s and acked", via, name, n, why, path)
        return Received(name, False, quarantined=True)

    def _quarantine(self, blob: bytes, key: str, via: str, vehicle: str | None, item_id: str | None,
                    why: str) -> Path:
        qdir = self.root / QUARANTINE_DIR
        path = qdir / f"{key[:32]}.mnkf"
        note = json.dumps({"time": time.time(), "via": via, "sender": vehicle, "id": item_id, "error": why,
                           "sha256": key, "bytes": len(blob)}, indent=1)
        try:
            qdir.mkdir(exist_ok=True)
            write_atomic(path, blob)
            write_atomic(path.with_suffix(".json"), note)
        except OSError as e:
            if is_disk_full(e, self.root):
                raise GroundDiskFull(e.errno, f"ground: disk full quarantining {item_id} in {qdir}") from None
            raise GroundFailed(f"ground: cannot quarantine {item_id} in {qdir}: {e.strerror}") from None
        with self._attempts_lock:
            self.quarantined += 1
        return path

    def _store(self, blob: bytes, via: str, vehicle: str | None, item_id: str | None) -> tuple[env_mod.Envelope, bool]:
        t = time.time()
        header, _ = env_mod.decode_header(blob)
        try:
            check_header(header)
        except HeaderInvalid as e:
            raise env_mod.EnvelopeError(str(e)) from None
        if vehicle is not None and header["vehicle"] != vehicle:
            raise GroundRefused(403, f"ground: sender is {vehicle} but the envelope says vehicle {header['vehicle']}")
        if item_id is not None and header["id"] != item_id:
            raise GroundRefused(403, f"ground: sent as {item_id} but the envelope's id is {header['id']}")
        env = env_mod.decode(blob)
        with self._lock:
            row = self._db.execute("SELECT vehicle FROM keyframes WHERE id=?", (env.id,)).fetchone()
            if row is not None and row[0] != env.vehicle:
                raise GroundRefused(409, f"ground: id {env.id} is already stored for another vehicle")
            dup = row is not None
            if not dup:
                vdir = self._vehicle_dir(env.vehicle, env.id)
                header = env.header()
                header["received"] = {"time": t, "via": via, "bytes": len(blob)}
                try:
                    vdir.mkdir(exist_ok=True)
                    write_atomic(vdir / f"{env.id}.jpg", env.payload)
                    write_atomic(vdir / f"{env.id}.json", json.dumps(header, indent=1, allow_nan=False).encode())
                except OSError as e:
                    if is_disk_full(e, self.root):
                        raise GroundDiskFull(e.errno, f"ground: disk full storing {env.id} in {vdir}") from None
                    raise
            try:
                self._db.execute("BEGIN IMMEDIATE")
                if dup:
                    self._db.execute("UPDATE keyframes SET duplicates=duplicates+1 WHERE id=?", (env.id,))
                else:
                    self._db.execute("INSERT INTO keyframes VALUES(?,?,?,?,?,?,?,0)",
                                     (env.id, env.vehicle, env.created, env.priority, t, len(blob), via))
                self._db.execute("INSERT INTO arrivals(id, t, nbytes, duplicate, via) VALUES(?,?,?,?,?)",
                                 (env.id, t, len(blob), int(dup), via))
                self._db.execute("COMMIT")
            except sqlite3.Error as e:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if is_disk_full(e, self.root):
                    raise GroundDiskFull(28, f"ground: disk full indexing {env.id}") from None
                raise
        return env, dup

    def _vehicle_dir(self, vehicle: str, item_id: str) -> Path:
        # The schema already refuses separators and dot-names; this is the second lock on the door.
        if not (env_mod.valid_name(vehicle) and env_mod.valid_name(item_id)):
            raise env_mod.EnvelopeError(f"envelope: unsafe vehicle/id {vehicle!r}/{item_id!r}")
        if vehicle in _RESERVED:
            raise env_mod.EnvelopeError(f"envelope: vehicle name {vehicle!r} is reserved by the ground store")
        root = self.root.resolve()
        vdir = (root / vehicle).resolve()
        if vdir.parent != root or (vdir / f"{item_id}.jpg").resolve().parent != vdir:
            raise env_mod.EnvelopeError(f"envelope: vehicle/id {vehicle!r}/{item_id!r} leaves the store")
        return vdir

    def note_refusal(self, vehicle: str | None, code: int, error: str) -> None:
        """Count one refused request under its sender (``vehicle``; None: not identified) and HTTP
        status. Counts are written at most once a second, and on :meth:`flush_refusals` and close,
        so a flood of refusals costs no fsync each (a kill -9 loses at most the last second's)."""
        key = (vehicle or "", int(code))
        with self._lock:
            n = self._refusals.get(key, (0, 0.0, ""))[0]
            self._refusals[key] = (n + 1, time.time(), error[:300])
            if time.monotonic() - self._refusals_written >= 1.0:
                self._write_refusals()

    def flush_refusals(self) -> None:
        with self._lock:
            self._write_refusals()

    def _write_refusals(self) -> None:
        # Holds self._lock. A failed write keeps the counts in memory for the next one.
        self._refusals_written = time.monotonic()
        if not self._refusals:
            return
        rows = [(v, c, n, t, e) for (v, c), (n, t, e) in self._refusals.items()]
        try:
            self._db.executemany(
                "INSERT INTO refusals VALUES(?,?,?,?,?) ON CONFLICT(vehicle, code) DO UPDATE SET "
                "count=count+excluded.count, last=excluded.last, error=excluded.error", rows)
        except sqlite3.Error as e:
            log.warning("ground: cannot record %d refusal count(s) yet: %s", len(rows), e)
            return
        self._refusals.clear()

    def ids(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM keyframes ORDER BY received")]

    def count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0]

    def close(self) -> None:
        with self._lock:
            self._write_refusals()
            self._db.close()
