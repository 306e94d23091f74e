"""The outbox's SQLite index: schema, opening (WAL, synchronous=FULL, integrity check), rows and counters.

Mixed into :class:`edge.outbox.queue.Outbox`, which holds ``_db``, ``_lock``, ``root``,
``db_path`` and ``items_dir``. One row per item; the item's bytes live in ``items/<id>.mnkf``.
A deleted row leaves a tombstone (table ``removed``) until its file is gone, so the recovery pass
can tell a file whose deletion a crash interrupted (finish it) from one the index never saw or
has lost (index it again).
"""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Any, Iterable, Sequence
from urllib.parse import quote

from ..durable import free_bytes, is_disk_full, unlink_quiet
from .records import OutboxCorrupt, OutboxDiskFull, OutboxError, StoredItem

__all__ = ["Index", "ITEM_SUFFIX", "COUNTERS", "ForeignIndex"]

SCHEMA_VERSION = 1
ITEM_SUFFIX = ".mnkf"
COUNTERS = ("enqueued", "acked", "evicted", "expired", "rejected", "purged", "lost_missing_file", "reindexed",
            "quarantined")
_SCHEMA = """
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
    CREATE TABLE IF NOT EXISTS removed(id TEXT PRIMARY KEY, reason TEXT NOT NULL);
"""


class ForeignIndex(OutboxCorrupt):
    """A readable SQLite file that is not an outbox index (other tables, no outbox schema)."""


def _tables(db: sqlite3.Connection) -> set[str]:
    return {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")
            if not r[0].startswith("sqlite_")}


class Index:
    _COLS = "id, priority, created, nbytes, attempts, next_attempt, expires, last_error, meta"

    def _connect(self, readonly: bool = False) -> sqlite3.Connection:
        """Open the index. ``readonly``: never write or create anything (an absent or empty index
        reads as an empty in-memory one); else switch to WAL and create the schema."""
        db = None
        try:
            if readonly:
                db = self._connect_readonly()
            else:
                db = sqlite3.connect(self.db_path, timeout=10.0, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA busy_timeout=10000")
            check = db.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise sqlite3.DatabaseError(f"quick_check: {check}")
            tables = _tables(db)
            if tables and ("info" not in tables or "items" not in tables
                           or db.execute("SELECT 1 FROM info WHERE key='schema_version'").fetchone() is None):
                raise ForeignIndex(f"outbox: {self.db_path} is an SQLite file but not an outbox index (tables:"
                                   f" {', '.join(sorted(tables)[:5])})")
            if readonly:
                if not tables:  # a 0-byte or fresh index: nothing is indexed
                    db.close()
                    db = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
                    db.executescript(_SCHEMA)
                    db.execute("INSERT INTO info VALUES('schema_version', ?)", (str(SCHEMA_VERSION),))
                elif "removed" not in tables:  # an index from before tombstones
                    db.execute("CREATE TEMP TABLE removed(id TEXT PRIMARY KEY, reason TEXT NOT NULL)")
            else:
                mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                if mode.lower() != "wal":
                    raise sqlite3.DatabaseError(f"cannot switch to WAL (journal_mode={mode})")
                # FULL: a commit that returned survives power loss (NORMAL may roll back the last commits).
                db.execute("PRAGMA synchronous=FULL")
                db.executescript(_SCHEMA)
                db.execute("INSERT OR IGNORE INTO info VALUES('schema_version', ?)", (str(SCHEMA_VERSION),))
            (version,) = db.execute("SELECT value FROM info WHERE key='schema_version'").fetchone()
            if int(version) != SCHEMA_VERSION:
                raise OutboxError(f"outbox: index {self.db_path} has schema version {version}; this version of"
                                  f" edge reads {SCHEMA_VERSION} (upgrade edge, or set the index aside with"
                                  f" edge-queue --out {self.root} recover)")
            return db
        except (sqlite3.Error, OutboxError) as e:
            if db is not None:
                db.close()
            if isinstance(e, OutboxError):
                raise
            raise self._index_error(e, "opening") from None

    def _connect_readonly(self) -> sqlite3.Connection:
        if not self.db_path.exists():
            return sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
        # Without a -wal file no writer has the index open: read it as immutable, so that SQLite
        # does not create (and, read-only, leave behind) the -wal and -shm files.
        wal = Path(f"{self.db_path}-wal").exists()
        uri = f"file:{quote(str(self.db_path))}?mode=ro" + ("" if wal else "&immutable=1")
        return sqlite3.connect(uri, uri=True, timeout=10.0, isolation_level=None, check_same_thread=False)

    def _index_error(self, e: sqlite3.Error, doing: str) -> OutboxError:
        """The one-line error for a failed index operation, with advice that is safe to follow."""
        if is_disk_full(e, self.root):
            return OutboxDiskFull(
                f"outbox: disk full {doing} {self.db_path} ({self._free_bytes_quiet()} bytes free; SQLite: {e});"
                f" the index and item files are intact: free space on {self.root}'s filesystem and retry"
                f" (do not run edge-queue recover for this)")
        text = str(e).lower()
        if any(w in text for w in ("unable to open", "readonly", "read-only", "locked")):
            # Not corruption: permissions, a read-only mount or a stuck lock. Do not suggest a rebuild.
            return OutboxError(f"outbox: cannot open index {self.db_path}: {e}"
                               f" (check that {self.root} is writable)")
        return OutboxCorrupt(
            f"outbox: index {self.db_path} is unreadable ({e}); the item files in {self.items_dir} are untouched;"
            f" rebuild the index with: edge-queue --out {self.root} recover"
        )

    def _free_bytes_quiet(self) -> int | str:
        try:
            return free_bytes(self.root)
        except OSError:
            return "?"

    def _check_open(self, write: bool = False) -> None:
        if self._db is None:
            raise OutboxError("outbox: closed")
        if write and self.readonly:
            raise OutboxError(f"outbox: {self.root} is opened read-only")

    def _row(self, r: Sequence[Any]) -> StoredItem:
        return StoredItem(id=r[0], priority=r[1], created=r[2], nbytes=r[3], attempts=r[4], next_attempt=r[5],
                          expires=r[6], last_error=r[7], meta=json.loads(r[8]))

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
        """Delete rows, each leaving a tombstone until its file is unlinked (see the module doc)."""
        gone = []
        for i in ids:
            if self._db.execute("DELETE FROM items WHERE id=?", (i,)).rowcount:
                gone.append(i)
                self._db.execute("INSERT OR REPLACE INTO removed VALUES(?, ?)", (i, counter))
        if gone:
            self._bump_in_txn(counter, len(gone))
        self._prune_tombstones_in_txn()
        return gone

    def _prune_tombstones_in_txn(self) -> None:
        # Tombstones whose file is known to be gone go with the next write transaction (no extra commit).
        done, self._unlinked = self._unlinked, []
        for i in done:
            self._db.execute("DELETE FROM removed WHERE id=?", (i,))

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
            unlink_quiet(self.items_dir / f"{i}{ITEM_SUFFIX}")
            self._unlinked.append(i)
