"""The outbox's SQLite index: schema, opening (WAL, synchronous=FULL, integrity check), rows and counters.

Mixed into :class:`edge.outbox.queue.Outbox`, which holds ``_db``, ``_lock``, ``root``,
``db_path`` and ``items_dir``. One row per item; the item's bytes live in ``items/<id>.mnkf``.
"""

from __future__ import annotations

import json
import os
import sqlite3
from typing import Any, Iterable, Sequence

from ..durable import is_disk_full, unlink_quiet
from .records import OutboxCorrupt, OutboxDiskFull, OutboxError, StoredItem

__all__ = ["Index", "ITEM_SUFFIX", "COUNTERS"]

SCHEMA_VERSION = 1
ITEM_SUFFIX = ".mnkf"
COUNTERS = ("enqueued", "acked", "evicted", "expired", "rejected", "purged", "lost_missing_file")


class Index:
    _COLS = "id, priority, created, nbytes, attempts, next_attempt, expires, last_error, meta"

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
            db.execute("INSERT OR IGNORE INTO info VALUES('schema_version', ?)", (str(SCHEMA_VERSION),))
            (version,) = db.execute("SELECT value FROM info WHERE key='schema_version'").fetchone()
            if int(version) != SCHEMA_VERSION:
                raise sqlite3.DatabaseError(f"schema version {version}, this code reads {SCHEMA_VERSION}")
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

    def _check_open(self) -> None:
        if self._db is None:
            raise OutboxError("outbox: closed")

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
            unlink_quiet(self.items_dir / f"{i}{ITEM_SUFFIX}")
