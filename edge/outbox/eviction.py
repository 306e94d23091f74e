"""The outbox's eviction policy and disk guard.

Mixed into :class:`edge.outbox.queue.Outbox`. When the caps (``max_items``, ``max_bytes``) or the
free-space guard (``min_free_bytes``) need room, the lowest-priority items go first, oldest first
among equals; never an item in flight (pinned), never one with a higher priority than the
newcomer, which is then the one dropped. A small reserve file is kept so that even on a full disk
SQLite has the journal space to delete.
"""

from __future__ import annotations

import logging
import os
import sqlite3

from ..durable import free_bytes, is_disk_full, write_atomic
from .records import OutboxDiskFull, OutboxError

__all__ = ["Eviction"]

log = logging.getLogger("edge.outbox.queue")

_RESERVE_NAME = "reserve.bin"
_RESERVE_BYTES = 256 << 10


class Eviction:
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
                    if attempt == 1 and is_disk_full(e, self.root) and self._release_reserve():
                        continue
                    if is_disk_full(e, self.root):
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
        return free_bytes(self.items_dir)
