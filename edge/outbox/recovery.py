"""The outbox's recovery: the owner's start-up pass, and rebuilding a lost or corrupt index from the files.

Mixed into :class:`edge.outbox.queue.Outbox`. The start-up pass removes temp files and orphan
item files (written, never committed), drops rows whose file is gone, quarantines files whose
size disagrees with the index, and expires TTL. Each item file carries its own header, so an
index can always be rebuilt from the files; the old one is set aside, never deleted.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..durable import TMP_SUFFIX, fsync_dir, unlink_quiet
from . import envelope as env_mod
from .index import ITEM_SUFFIX
from .records import OutboxConfig

if TYPE_CHECKING:
    from .queue import Outbox

__all__ = ["Recovery"]

log = logging.getLogger("edge.outbox.queue")


class Recovery:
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
                item_id = name[: -len(ITEM_SUFFIX)] if name.endswith(ITEM_SUFFIX) else None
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
                    if e.name.endswith(TMP_SUFFIX) or not e.name.endswith(ITEM_SUFFIX):
                        continue
                    path = Path(e.path)
                    try:
                        blob = path.read_bytes()
                        env = env_mod.decode(blob)
                        if env.id != e.name[: -len(ITEM_SUFFIX)]:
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
