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
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from ..durable import TMP_SUFFIX, fsync_dir, is_disk_full, unlink_quiet, write_atomic
from . import envelope as env_mod
from .imaging import encode_jpeg
from .config_dict import from_dict

__all__ = [
    "OutboxConfig",
    "Outbox",
    "StoredItem",
    "Enqueued",
    "OutboxStats",
    "OutboxError",
    "OutboxCorrupt",
    "OutboxDiskFull",
]

log = logging.getLogger(__name__)

MiB = 1 << 20
_SCHEMA_VERSION = 1
_ITEM_SUFFIX = ".mnkf"
_RESERVE_NAME = "reserve.bin"
_RESERVE_BYTES = 256 << 10
_COUNTERS = ("enqueued", "acked", "evicted", "expired", "rejected", "purged", "lost_missing_file")


class OutboxError(RuntimeError):
    """An outbox operation failed; the message is one line meant for a person."""


class OutboxCorrupt(OutboxError):
    """The SQLite index is unreadable; the item files are left untouched for ``Outbox.rebuild``."""


class OutboxDiskFull(OutboxError):
    """No space for the item even after evicting what the policy allows; nothing was changed."""


@dataclass
class OutboxConfig:
    root: str = "/var/lib/mininet-edge/outbox"  # directory holding the index and item files
    vehicle: str = "drone"  # vehicle id: written into every item, used in MQTT topics
    max_bytes: int = 512 * MiB  # cap on the sum of item sizes
    max_items: int = 10_000  # cap on the number of items
    ttl_s: float | None = None  # items older than this are dropped unsent; None = keep until sent or evicted
    jpeg_quality: int = 90  # used when enqueue() is given a BGR array
    min_free_bytes: int = 64 * MiB  # disk guard: evict rather than leave less than this free on the filesystem

    def validate(self) -> "OutboxConfig":
        if not str(self.root):
            raise ValueError("outbox.root: must be a directory path")
        if not env_mod._valid_name(self.vehicle):
            raise ValueError(f"outbox.vehicle: must be 1-64 of [A-Za-z0-9_.-], got {self.vehicle!r}")
        if not isinstance(self.max_bytes, int) or self.max_bytes <= 0:
            raise ValueError(f"outbox.max_bytes: must be a positive integer, got {self.max_bytes!r}")
        if not isinstance(self.max_items, int) or self.max_items <= 0:
            raise ValueError(f"outbox.max_items: must be a positive integer, got {self.max_items!r}")
        if self.ttl_s is not None and not (self.ttl_s > 0):
            raise ValueError(f"outbox.ttl_s: must be > 0 or None, got {self.ttl_s!r}")
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"outbox.jpeg_quality: must be an integer in 1..100, got {self.jpeg_quality!r}")
        if not isinstance(self.min_free_bytes, int) or self.min_free_bytes < 0:
            raise ValueError(f"outbox.min_free_bytes: must be an integer >= 0, got {self.min_free_bytes!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OutboxConfig":
        return from_dict(cls, "outbox", d)


@dataclass(frozen=True)
class StoredItem:
    id: str
    priority: float
    created: float
    nbytes: int
    attempts: int
    next_attempt: float
    expires: float | None
    last_error: str | None
    meta: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class Enqueued:
    id: str
    stored: bool  # False: the item itself was the lowest priority when full (see reason)
    evicted: tuple[str, ...] = ()
    reason: str = ""


@dataclass(frozen=True)
class OutboxStats:
    items: int
    bytes: int
    max_items: int
    max_bytes: int
    retrying: int  # items that failed at least once
    oldest_created: float | None
    top_priority: float | None
    counters: dict[str, int]

    def line(self) -> str:
        """One line for a daemon's status (sd_notify STATUS=, logs)."""
        return (
            f"outbox {self.items}/{self.max_items} items {self.bytes / MiB:.1f}/{self.max_bytes / MiB:.0f} MiB"
            f" retrying {self.retrying} acked {self.counters.get('acked', 0)}"
            f" evicted {self.counters.get('evicted', 0)} expired {self.counters.get('expired', 0)}"
        )


class Outbox:
    """Durable keyframe store. Thread-safe; one process owns it (flock) and runs the recovery pass."""

    def __init__(self, config: OutboxConfig | None = None, *, root: str | os.PathLike | None = None, **overrides: Any):
        if config is None:
            config = OutboxConfig(root=str(root) if root is not None else OutboxConfig.root, **overrides)
        elif root is not None or overrides:
            raise TypeError("Outbox: pass either a config or root/overrides, not both")
        self.config = config.validate()
        self.root = Path(config.root)
        self.items_dir = self.root / "items"
        self.db_path = self.root / "outbox.db"
        self._lock = threading.RLock()
        self._pinned: set[str] = set()
        self._lock_fd: int | None = None
        self.owner = False
        self.recovered: dict[str, int] = {}
        try:
            self.items_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutboxError(f"outbox: cannot create {self.items_dir}: {e.strerror}") from None
        self._take_ownership()
        self._db = None  # type: ignore[assignment]
        try:
            fresh_index = not self.db_path.exists()
            self._db = self._connect()
            if self.owner:
                if fresh_index and any(self._item_files()):
                    # A missing index with item files present is a lost index, not a pile of orphans.
                    log.warning("outbox: index %s missing; rebuilding it from %s", self.db_path, self.items_dir)
                    self.recovered["rebuilt"] = self._reindex_files()
                self.recovered.update(self._recover())
                self._ensure_reserve()
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------- opening and recovery
    def _take_ownership(self) -> None:
        try:
            fd = os.open(self.root / "outbox.lock", os.O_RDWR | os.O_CREAT, 0o640)
        except OSError as e:
            raise OutboxError(f"outbox: cannot open {self.root / 'outbox.lock'}: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return  # another process owns it: we may read, enqueue and ack, but not run recovery
        self._lock_fd = fd
        self.owner = True

    def _connect(self) -> sqlite3.Connection:
        db = None
        try:
            db = sqlite3.connect(self.db_path, timeout=10.0, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA busy_timeout=10000")
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise sqlite3.DatabaseError(f"cannot switch to WAL (journal_mode={mode})")
            # FULL: a commit that returned survives power loss (NORMAL may roll back the last commits).
            db.execute("PRAGMA synchronous=FULL")
            check = db.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise sqlite3.DatabaseError(f"quick_check: {check}")
            db.executescript(
                """
                CREATE TABLE IF NOT EXISTS items(
                    seq INTEGER PRIMARY KEY AUTOINCREMENT,
                    id TEXT NOT NULL UNIQUE,
                    priority REAL NOT NULL,
                    created REAL NOT NULL,
                    expires REAL,
                    nbytes INTEGER NOT NULL,
                    meta TEXT NOT NULL,
                    attempts INTEGER NOT NULL DEFAULT 0,
                    next_attempt REAL NOT NULL DEFAULT 0,
                    last_error TEXT);
                CREATE INDEX IF NOT EXISTS items_order ON items(priority DESC, seq ASC);
                CREATE TABLE IF NOT EXISTS counters(name TEXT PRIMARY KEY, value INTEGER NOT NULL);
                CREATE TABLE IF NOT EXISTS info(key TEXT PRIMARY KEY, value TEXT NOT NULL);
                """
            )
            db.execute("INSERT OR IGNORE INTO info VALUES('schema_version', ?)", (str(_SCHEMA_VERSION),))
            (version,) = db.execute("SELECT value FROM info WHERE key='schema_version'").fetchone()
            if int(version) != _SCHEMA_VERSION:
                raise sqlite3.DatabaseError(f"schema version {version}, this code reads {_SCHEMA_VERSION}")
            return db
        except sqlite3.Error as e:
            if db is not None:
                db.close()
            if is_disk_full(e):
                raise OutboxDiskFull(f"outbox: disk full opening {self.db_path}: {e}") from None
            if any(w in str(e).lower() for w in ("unable to open", "readonly", "read-only", "locked")):
                # Not corruption: permissions, a read-only mount or a stuck lock. Do not suggest a rebuild.
                raise OutboxError(f"outbox: cannot open index {self.db_path}: {e}"
                                  f" (check that {self.root} is writable)") from None
            raise OutboxCorrupt(
                f"outbox: index {self.db_path} is unreadable ({e}); the item files in {self.items_dir} are untouched;"
                f" rebuild the index with: edge-queue recover --root {self.root}"
            ) from None

    def _item_files(self) -> Iterable[os.DirEntry]:
        with os.scandir(self.items_dir) as it:
            for e in it:
                if e.is_file():
                    yield e

    def _recover(self) -> dict[str, int]:
        """Startup pass (owner only): drop temp files, orphan files, rows whose file is gone; expire TTL."""
        out = {"tmp_removed": 0, "orphans_removed": 0, "rows_without_file": 0}
        with self._lock:
            rows = dict(self._db.execute("SELECT id, nbytes FROM items").fetchall())
            seen: set[str] = set()
            for e in list(self._item_files()):
                name = e.name
                if name.endswith(TMP_SUFFIX):
                    unlink_quiet(Path(e.path))
                    out["tmp_removed"] += 1
                    continue
                item_id = name[: -len(_ITEM_SUFFIX)] if name.endswith(_ITEM_SUFFIX) else None
                if item_id not in rows:
                    # Written but never committed (crash before commit) or evicted/acked before its unlink.
                    unlink_quiet(Path(e.path))
                    out["orphans_removed"] += 1
                    continue
                seen.add(item_id)
                if e.stat().st_size != rows[item_id]:
                    log.error("outbox: item %s has %d bytes, index says %d; moving it to quarantine/",
                              item_id, e.stat().st_size, rows[item_id])
                    self._quarantine(Path(e.path))
                    seen.discard(item_id)
            missing = [i for i in rows if i not in seen]
            if missing:
                log.error("outbox: %d indexed item(s) have no file (deleted by hand?); dropping their rows: %s",
                          len(missing), ", ".join(missing[:5]))
                self._delete_rows(missing, "lost_missing_file")
                out["rows_without_file"] = len(missing)
            if out["tmp_removed"] or out["orphans_removed"]:
                fsync_dir(self.items_dir)
        out["expired"] = len(self.expire())
        return out

    def _quarantine(self, path: Path) -> None:
        qdir = self.root / "quarantine"
        qdir.mkdir(exist_ok=True)
        os.replace(path, qdir / f"{path.name}.{int(time.time())}")

    def _reindex_files(self) -> int:
        """Insert a row for every valid item file (used on a fresh/lost index); bad files go to quarantine."""
        n = 0
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for e in list(self._item_files()):
                    if e.name.endswith(TMP_SUFFIX) or not e.name.endswith(_ITEM_SUFFIX):
                        continue
                    path = Path(e.path)
                    try:
                        blob = path.read_bytes()
                        env = env_mod.decode(blob)
                        if env.id != e.name[: -len(_ITEM_SUFFIX)]:
                            raise env_mod.EnvelopeError(f"file name does not match id {env.id}")
                    except (OSError, env_mod.EnvelopeError) as err:
                        log.error("outbox: %s is not a valid item (%s); moving it to quarantine/", path, err)
                        self._quarantine(path)
                        continue
                    expires = env.created + self.config.ttl_s if self.config.ttl_s else None
                    self._db.execute(
                        "INSERT OR IGNORE INTO items(id, priority, created, expires, nbytes, meta) VALUES(?,?,?,?,?,?)",
                        (env.id, env.priority, env.created, expires, len(blob), json.dumps(env.meta)),
                    )
                    n += 1
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return n

    @classmethod
    def rebuild(cls, config: OutboxConfig) -> tuple["Outbox", str]:
        """Recovery path for a corrupt index: set it aside (never deleted) and rebuild from the item files.

        Returns the opened outbox and the path the old index was moved to.
        """
        root = Path(config.root)
        db = root / "outbox.db"
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        kept = root / f"outbox.db.corrupt-{stamp}"
        for suffix in ("", "-wal", "-shm"):
            src = Path(f"{db}{suffix}")
            if src.exists():
                os.replace(src, Path(f"{kept}{suffix}"))
        return cls(config), str(kept)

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
        if not env_mod._valid_name(item_id):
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
        path = self.items_dir / f"{item_id}{_ITEM_SUFFIX}"

        with self._lock:
            self._check_open()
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
                if not is_disk_full(e):
                    raise OutboxError(f"outbox: cannot write {path}: {e.strerror}") from None
                raise OutboxDiskFull(
                    f"outbox: disk full writing item {item_id} ({size} bytes) in {self.items_dir};"
                    f" item not stored, stored items intact{self._evicted_note(evicted)}"
                    f" (raise min_free_bytes or lower max_bytes)"
                ) from None
            try:
                victims = self._insert(item_id, priority, created, expires, size, meta)
            except BaseException as e:
                unlink_quiet(path)
                if isinstance(e, sqlite3.Error):
                    if is_disk_full(e):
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

    def _cap_victims(self, priority: float, size: int) -> list[str] | None:
        count, total = self._db.execute("SELECT COUNT(*), COALESCE(SUM(nbytes),0) FROM items").fetchone()
        return self._pick_victims(priority, count + 1 - self.config.max_items, total + size - self.config.max_bytes)

    def _pick_victims(self, priority: float, extra_items: int, extra_bytes: int) -> list[str] | None:
        """Eviction policy: lowest priority first, oldest first among equals; never a pinned (in-flight)
        item, never one with a higher priority than the newcomer. None: the newcomer is the one to drop."""
        if extra_items <= 0 and extra_bytes <= 0:
            return []
        victims: list[str] = []
        cur = self._db.execute(
            "SELECT id, nbytes FROM items WHERE priority <= ? ORDER BY priority ASC, seq ASC", (priority,)
        )
        for item_id, nbytes in cur:
            if item_id in self._pinned:
                continue
            victims.append(item_id)
            extra_items -= 1
            extra_bytes -= nbytes
            if extra_items <= 0 and extra_bytes <= 0:
                return victims
        return None

    def _evict_for(self, priority: float, extra_bytes: int, extra_items: int, reason: str) -> list[str] | None:
        db = self._db
        for attempt in (1, 2):
            db.execute("BEGIN IMMEDIATE")
            try:
                victims = self._pick_victims(priority, extra_items, extra_bytes)
                if not victims:
                    db.execute("ROLLBACK")
                    return None if victims is None else []
                self._delete_rows_in_txn(victims, "evicted")
                db.execute("COMMIT")
                break
            except BaseException as e:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                if isinstance(e, sqlite3.Error):
                    # On a full disk even a DELETE needs journal space: spend the reserve and retry once.
                    if attempt == 1 and is_disk_full(e) and self._release_reserve():
                        continue
                    if is_disk_full(e):
                        raise OutboxDiskFull(f"outbox: disk full: cannot even evict from {self.db_path};"
                                             f" free space on {self.root}'s filesystem") from None
                    raise OutboxError(f"outbox: index error evicting for {reason}: {e}") from None
                raise
        self._unlink_items(victims)
        log.info("outbox: evicted %d item(s) to free %s space", len(victims), reason)
        return victims

    def _ensure_reserve(self) -> None:
        """Keep a small file of reserved space, released when the disk is so full SQLite cannot delete."""
        path = self.root / _RESERVE_NAME
        if path.exists():
            return
        try:
            write_atomic(path, bytes(_RESERVE_BYTES), mode=0o640)
        except OSError:
            pass  # no room for it now; retried after the next eviction

    def _release_reserve(self) -> bool:
        try:
            os.unlink(self.root / _RESERVE_NAME)
            return True
        except FileNotFoundError:
            return False

    def _free_bytes(self) -> int:
        st = os.statvfs(self.items_dir)
        return st.f_bavail * st.f_frsize

    # ---------------------------------------------------------------- reading and the uplink's calls
    def _check_open(self) -> None:
        if self._db is None:
            raise OutboxError("outbox: closed")

    def _row(self, r: Sequence[Any]) -> StoredItem:
        return StoredItem(id=r[0], priority=r[1], created=r[2], nbytes=r[3], attempts=r[4], next_attempt=r[5],
                          expires=r[6], last_error=r[7], meta=json.loads(r[8]))

    _COLS = "id, priority, created, nbytes, attempts, next_attempt, expires, last_error, meta"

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

    def next_due_time(self, exclude: Iterable[str] = ()) -> float | None:
        """Earliest next_attempt among items not excluded (for the uplink to sleep until)."""
        excl = list(exclude)
        sql = "SELECT MIN(next_attempt) FROM items" + (f" WHERE id NOT IN ({','.join('?' * len(excl))})" if excl else "")
        with self._lock:
            self._check_open()
            (t,) = self._db.execute(sql, excl).fetchone()
        return t

    def get(self, item_id: str) -> StoredItem | None:
        with self._lock:
            self._check_open()
            r = self._db.execute(f"SELECT {self._COLS} FROM items WHERE id=?", (item_id,)).fetchone()
        return self._row(r) if r else None

    def read(self, item_id: str) -> bytes:
        """The item's envelope bytes, exactly as sent."""
        try:
            return (self.items_dir / f"{item_id}{_ITEM_SUFFIX}").read_bytes()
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
            self._check_open()
            gone = self._delete_rows(ids, "acked")
            for i in ids:
                self._pinned.discard(i)
        self._unlink_items(gone)
        return len(gone)

    def mark_failed(self, item_id: str, error: str, retry_at: float) -> int:
        """Record a failed attempt; the item is not offered again before ``retry_at`` (wall clock)."""
        with self._lock:
            self._check_open()
            self._db.execute(
                "UPDATE items SET attempts=attempts+1, next_attempt=?, last_error=? WHERE id=?",
                (retry_at, error[:500], item_id),
            )
            r = self._db.execute("SELECT attempts FROM items WHERE id=?", (item_id,)).fetchone()
        return r[0] if r else 0

    def expire(self, now: float | None = None) -> list[str]:
        now = time.time() if now is None else now
        with self._lock:
            self._check_open()
            ids = [r[0] for r in self._db.execute(
                "SELECT id FROM items WHERE expires IS NOT NULL AND expires <= ?", (now,))]
            ids = [i for i in ids if i not in self._pinned]
            gone = self._delete_rows(ids, "expired") if ids else []
        self._unlink_items(gone)
        return gone

    def purge(self, ids: Iterable[str] | None = None, below_priority: float | None = None) -> int:
        """Delete items by id, or those below a priority, or (no argument) all of them."""
        with self._lock:
            self._check_open()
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
            counters = {n: 0 for n in _COUNTERS}
            counters.update(dict(self._db.execute("SELECT name, value FROM counters")))
        return OutboxStats(count, total, self.config.max_items, self.config.max_bytes, retrying, oldest, top, counters)

    def integrity_check(self) -> str:
        with self._lock:
            self._check_open()
            return self._db.execute("PRAGMA integrity_check").fetchone()[0]

    # ---------------------------------------------------------------- helpers
    def _delete_rows(self, ids: list[str], counter: str) -> list[str]:
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            gone = self._delete_rows_in_txn(ids, counter)
            db.execute("COMMIT")
            return gone
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise

    def _delete_rows_in_txn(self, ids: list[str], counter: str) -> list[str]:
        gone = []
        for i in ids:
            if self._db.execute("DELETE FROM items WHERE id=?", (i,)).rowcount:
                gone.append(i)
        if gone:
            self._bump_in_txn(counter, len(gone))
        return gone

    def _bump_in_txn(self, name: str, n: int = 1) -> None:
        self._db.execute(
            "INSERT INTO counters VALUES(?, ?) ON CONFLICT(name) DO UPDATE SET value=value+excluded.value", (name, n)
        )

    def _bump(self, name: str, n: int = 1) -> None:
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._bump_in_txn(name, n)
            self._db.execute("COMMIT")
        except sqlite3.Error:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")

    def _unlink_items(self, ids: Iterable[str]) -> None:
        for i in ids:
            unlink_quiet(self.items_dir / f"{i}{_ITEM_SUFFIX}")
