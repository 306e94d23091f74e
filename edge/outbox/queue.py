"""The outbox: a durable, capped, priority-ordered store of keyframes waiting for the uplink.

Layout under ``root``::

    outbox.db        SQLite index (WAL, synchronous=FULL): one row per item
    outbox.lock      flock held by the process that owns the outbox (runs the recovery pass)
    items/<id>.mnkf  the item itself, an envelope (edge.outbox.envelope): header + JPEG

Write order for crash consistency: the item file is written to a temp name, fsynced, renamed
and the directory fsynced; only then is its row committed, and ``enqueue`` returns after the
commit. A crash before the commit leaves at most an orphan file (the recovery pass deletes it)
and never a row without a file. Deleting goes the other way: row first, then file.
Because each file carries its own header, a lost or corrupt index can be rebuilt from the files.

The parts: the SQLite index (``index``), the start-up pass and rebuild (``recovery``), the
eviction policy and disk guard (``eviction``), JPEG encoding (``imaging``); config, records and
errors (``records``). This module is the queue itself: enqueue, and the uplink's calls.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Iterable

from ..durable import is_disk_full, unlink_quiet, write_atomic
from . import envelope as env_mod
from .eviction import Eviction
from .imaging import encode_jpeg
from .index import COUNTERS, ITEM_SUFFIX, ForeignIndex, Index
from .records import Enqueued, OutboxConfig, OutboxDiskFull, OutboxError, OutboxStats, StoredItem
from .recovery import Recovery, lock_outbox, rebuild_index

__all__ = ["Outbox"]

log = logging.getLogger(__name__)


class Outbox(Index, Recovery, Eviction):
    """Durable keyframe store. Thread-safe; one process owns it (flock) and runs the recovery pass."""

    def __init__(self, config: OutboxConfig | None = None, *, root: str | os.PathLike | None = None,
                 readonly: bool = False, **overrides: Any):
        """Open (and, unless ``readonly``, create) the outbox at ``config.root``.

        ``readonly``: for looking only (``edge-queue stats``/``ls``): nothing is created, locked or
        changed, not even the recovery pass; an outbox that does not exist is an OutboxError."""
        if config is None:
            config = OutboxConfig(root=str(root) if root is not None else OutboxConfig.root, **overrides)
        elif root is not None or overrides:
            raise TypeError("Outbox: pass either a config or root/overrides, not both")
        self.config = config.validate()
        self.root = Path(config.root)
        self.items_dir = self.root / "items"
        self.db_path = self.root / "outbox.db"
        self.readonly = readonly
        self._lock = threading.RLock()
        self._pinned: set[str] = set()
        self._unlinked: list[str] = []  # files unlinked since the last write: their tombstones can go
        self._lock_fd: int | None = None
        self.owner = False
        self.recovered: dict[str, int] = {}
        self._db = None  # type: ignore[assignment]
        if readonly:
            if not self.items_dir.is_dir():
                raise OutboxError(f"outbox: no outbox at {self.root} (no {self.items_dir}); check edge-queue -o/--out")
            self._db = self._connect(readonly=True)
            return
        try:
            self.items_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutboxError(f"outbox: cannot create {self.items_dir}: {e.strerror}") from None
        self._take_ownership()
        try:
            try:
                self._db = self._connect()
            except ForeignIndex as e:
                if not self.owner:
                    raise
                # Not an index of ours: set it aside untouched and index the item files afresh.
                kept = rebuild_index(self.root, self.config.ttl_s, "foreign")
                log.warning("%s; kept it as %s and rebuilt the index from %s", e, kept, self.items_dir)
                self._db = self._connect()
            if self.owner:
                self.recovered.update(self._recover())
                self._ensure_reserve()
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------- opening

    def _take_ownership(self) -> None:
        # Another process owns it: we may read, enqueue and ack, but not run recovery.
        self._lock_fd = lock_outbox(self.root)
        self.owner = self._lock_fd is not None

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None  # type: ignore[assignment]
            if self._lock_fd is not None:
                os.close(self._lock_fd)
                self._lock_fd = None

    def __enter__(self) -> "Outbox":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------- enqueue

    def enqueue(
        self,
        image: Any,
        meta: dict[str, Any] | None = None,
        priority: float | None = None,
        *,
        ttl_s: float | None = None,
        item_id: str | None = None,
    ) -> Enqueued:
        """Store one keyframe; returns after it is durable (or after deciding it is the one to drop).

        ``image`` is JPEG bytes or a BGR uint8 array (encoded at ``jpeg_quality``). ``priority``
        defaults to ``meta["score"]`` (the selection score), else 0. Higher is sent first; FIFO among equals.
        """
        meta = dict(meta or {})
        if isinstance(image, (bytes, bytearray, memoryview)):
            payload = bytes(image)
            if payload[:2] != b"\xff\xd8":
                raise ValueError("outbox: image bytes are not a JPEG (no SOI marker 0xFFD8)")
        else:
            payload = encode_jpeg(image, self.config.jpeg_quality)
        if priority is None:
            priority = meta.get("score", 0.0)
        try:
            priority = float(priority)
        except (TypeError, ValueError):
            raise ValueError(f"outbox: priority must be a number, got {priority!r}") from None
        if not math.isfinite(priority):
            raise ValueError(f"outbox: priority must be finite, got {priority}")
        item_id = item_id or uuid.uuid4().hex
        if not env_mod.valid_name(item_id):
            raise ValueError(f"outbox: item id must be 1-64 of [A-Za-z0-9_.-], got {item_id!r}")
        created = time.time()
        blob = env_mod.encode(
            env_mod.Envelope(id=item_id, vehicle=self.config.vehicle, created=created, priority=priority,
                             payload=payload, meta=meta)
        )
        size = len(blob)
        if size > self.config.max_bytes:
            raise ValueError(f"outbox: item of {size} bytes exceeds max_bytes={self.config.max_bytes}")
        ttl = ttl_s if ttl_s is not None else self.config.ttl_s
        expires = created + ttl if ttl else None
        path = self.items_dir / f"{item_id}{ITEM_SUFFIX}"

        with self._lock:
            self._check_open(write=True)
            if path.exists() or self._db.execute("SELECT 1 FROM items WHERE id=?", (item_id,)).fetchone():
                # Writing would replace the stored item's file: a caller-chosen id must be new.
                raise ValueError(f"outbox: item id {item_id} is already stored")
            evicted: list[str] = []
            # Disk guard first: make room on the filesystem before writing, by the same eviction rule.
            need = self.config.min_free_bytes + size - self._free_bytes()
            if need > 0 and self._cap_victims(priority, size) is None:
                # The caps would refuse it anyway: do not evict anything for the disk on its behalf.
                return self._reject(item_id, evicted, "outbox full and every stored item has a higher priority")
            if need > 0:
                got = self._evict_for(priority, extra_bytes=need, extra_items=0, reason="disk")
                if got is None:
                    return self._reject(item_id, evicted, f"filesystem has {self._free_bytes()} bytes free, guard keeps"
                                        f" {self.config.min_free_bytes}, and no lower-priority item to evict")
                evicted += got
            try:
                write_atomic(path, blob, mode=0o640)
            except OSError as e:
                if not is_disk_full(e, self.root):
                    raise OutboxError(f"outbox: cannot write {path}: {e.strerror}") from None
                raise OutboxDiskFull(
                    f"outbox: disk full writing item {item_id} ({size} bytes) in {self.items_dir};"
                    f" item not stored, stored items intact{self._evicted_note(evicted)}"
                    f" (raise min_free_bytes or lower max_bytes)"
                ) from None
            try:
                victims = self._insert(item_id, priority, created, expires, size, meta)
            except BaseException as e:
                if isinstance(e, sqlite3.IntegrityError) and self._db.execute(
                        "SELECT 1 FROM items WHERE id=?", (item_id,)).fetchone():
                    # A new owner's start-up pass indexed our finished file first: it is stored.
                    return Enqueued(item_id, True, tuple(evicted))
                unlink_quiet(path)
                if isinstance(e, sqlite3.Error):
                    if is_disk_full(e, self.root):
                        raise OutboxDiskFull(
                            f"outbox: disk full committing item {item_id} to {self.db_path}; item not stored,"
                            f" stored items intact{self._evicted_note(evicted)}"
                        ) from None
                    raise OutboxError(f"outbox: index error storing item {item_id}: {e}") from None
                raise
            if victims is None:
                unlink_quiet(path)
                return self._reject(item_id, evicted, "outbox full and every stored item has a higher priority")
            self._unlink_items(victims)
            evicted += victims
            if evicted:
                self._ensure_reserve()  # re-arm it once the new item is safely stored
            return Enqueued(item_id, True, tuple(evicted))

    def _reject(self, item_id: str, evicted: list[str], reason: str) -> Enqueued:
        self._bump("rejected")
        log.warning("outbox: dropped new item %s: %s", item_id, reason)
        return Enqueued(item_id, False, tuple(evicted), reason)

    @staticmethod
    def _evicted_note(evicted: list[str]) -> str:
        return f" ({len(evicted)} evicted by the disk guard first)" if evicted else ""

    def _insert(self, item_id, priority, created, expires, size, meta) -> list[str] | None:
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            victims = self._cap_victims(priority, size)
            if victims is None:
                db.execute("ROLLBACK")
                return None
            self._delete_rows_in_txn(victims, "evicted")
            db.execute("DELETE FROM removed WHERE id=?", (item_id,))
            db.execute(
                "INSERT INTO items(id, priority, created, expires, nbytes, meta) VALUES(?,?,?,?,?,?)",
                (item_id, priority, created, expires, size, json.dumps(meta, separators=(",", ":"))),
            )
            self._bump_in_txn("enqueued")
            db.execute("COMMIT")
            return victims
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise

    # ---------------------------------------------------------------- reading and the uplink's calls

    def next_ready(self, now: float | None = None, exclude: Iterable[str] = ()) -> StoredItem | None:
        """Highest-priority item due for (re)sending, oldest first among equals, skipping ``exclude``."""
        now = time.time() if now is None else now
        excl = list(exclude)
        sql = (f"SELECT {self._COLS} FROM items WHERE next_attempt <= ? AND (expires IS NULL OR expires > ?)"
               + (f" AND id NOT IN ({','.join('?' * len(excl))})" if excl else "")
               + " ORDER BY priority DESC, seq ASC LIMIT 1")
        with self._lock:
            self._check_open()
            r = self._db.execute(sql, (now, now, *excl)).fetchone()
        return self._row(r) if r else None

    def get(self, item_id: str) -> StoredItem | None:
        with self._lock:
            self._check_open()
            r = self._db.execute(f"SELECT {self._COLS} FROM items WHERE id=?", (item_id,)).fetchone()
        return self._row(r) if r else None

    def read(self, item_id: str) -> bytes:
        """The item's envelope bytes, exactly as sent."""
        try:
            return (self.items_dir / f"{item_id}{ITEM_SUFFIX}").read_bytes()
        except FileNotFoundError:
            raise OutboxError(f"outbox: item {item_id} has no file (acked, evicted or purged meanwhile)") from None

    def list(self, limit: int | None = None) -> list[StoredItem]:
        """Items in send order."""
        sql = f"SELECT {self._COLS} FROM items ORDER BY priority DESC, seq ASC" + (" LIMIT ?" if limit else "")
        with self._lock:
            self._check_open()
            rows = self._db.execute(sql, (limit,) if limit else ()).fetchall()
        return [self._row(r) for r in rows]

    def pin(self, item_id: str) -> None:
        """Mark an item in flight: the eviction policy skips it until unpin()."""
        with self._lock:
            self._pinned.add(item_id)

    def unpin(self, item_id: str) -> None:
        with self._lock:
            self._pinned.discard(item_id)

    def ack(self, ids: Iterable[str]) -> int:
        """The receiver has the items: remove them (row, then file). Unknown ids are ignored."""
        ids = list(ids)
        if not ids:
            return 0
        with self._lock:
            self._check_open(write=True)
            gone = self._delete_rows(ids, "acked")
            for i in ids:
                self._pinned.discard(i)
        self._unlink_items(gone)
        return len(gone)

    def mark_failed(self, item_id: str, error: str, retry_at: float) -> int:
        """Record a failed attempt; the item is not offered again before ``retry_at`` (wall clock)."""
        with self._lock:
            self._check_open(write=True)
            self._db.execute(
                "UPDATE items SET attempts=attempts+1, next_attempt=?, last_error=? WHERE id=?",
                (retry_at, error[:500], item_id),
            )
            r = self._db.execute("SELECT attempts FROM items WHERE id=?", (item_id,)).fetchone()
        return r[0] if r else 0

    def expire(self, now: float | None = None) -> list[str]:
        now = time.time() if now is None else now
        with self._lock:
            self._check_open(write=True)
            ids = [r[0] for r in self._db.execute(
                "SELECT id FROM items WHERE expires IS NOT NULL AND expires <= ?", (now,))]
            ids = [i for i in ids if i not in self._pinned]
            gone = self._delete_rows(ids, "expired") if ids else []
        self._unlink_items(gone)
        return gone

    def purge(self, ids: Iterable[str] | None = None, below_priority: float | None = None) -> int:
        """Delete items by id, or those below a priority, or (no argument) all of them."""
        with self._lock:
            self._check_open(write=True)
            if ids is not None:
                ids = list(ids)
            elif below_priority is not None:
                ids = [r[0] for r in self._db.execute("SELECT id FROM items WHERE priority < ?", (below_priority,))]
            else:
                ids = [r[0] for r in self._db.execute("SELECT id FROM items")]
            gone = self._delete_rows(ids, "purged") if ids else []
        self._unlink_items(gone)
        return len(gone)

    def stats(self) -> OutboxStats:
        with self._lock:
            self._check_open()
            count, total, retrying, oldest, top = self._db.execute(
                "SELECT COUNT(*), COALESCE(SUM(nbytes),0), COALESCE(SUM(attempts>0),0), MIN(created), MAX(priority)"
                " FROM items").fetchone()
            counters = {n: 0 for n in COUNTERS}
            counters.update(dict(self._db.execute("SELECT name, value FROM counters")))
        return OutboxStats(count, total, self.config.max_items, self.config.max_bytes, retrying, oldest, top, counters)

    def integrity_check(self) -> str:
        with self._lock:
            self._check_open()
            return self._db.execute("PRAGMA integrity_check").fetchone()[0]
