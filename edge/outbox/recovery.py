"""The outbox's recovery: the owner's start-up pass, and rebuilding a corrupt or foreign index from the files.

Mixed into :class:`edge.outbox.queue.Outbox`. The rule: no stored item is ever deleted except by
ack, TTL, the eviction policy or an explicit purge. So the start-up pass reconciles the files
with the index instead of trusting either:

* a file with a row is kept (moved to ``quarantine/`` if its size disagrees with the row);
* a file with a tombstone (its row was deleted, a crash came before the unlink) is unlinked;
* any other file is indexed again when it decodes as a valid envelope: written but never
  committed, or the index is empty, stale (an older copy restored) or another outbox's; one that
  does not decode goes to ``quarantine/``, with a log line;
* a row whose file is gone is dropped (counted as ``lost_missing_file``, logged);
* temporary files of an interrupted write are removed (never a stored item: ``enqueue`` returns
  after the rename and the commit).

``rebuild`` (``edge-queue recover``) builds a new index from the files under a temporary name and
renames it over the old one only once it is complete; the old one is kept beside it.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..durable import TMP_SUFFIX, free_bytes, fsync_dir, is_disk_full, unlink_quiet
from . import envelope as env_mod
from .index import _SCHEMA, ITEM_SUFFIX, SCHEMA_VERSION
from .records import OutboxConfig, OutboxDiskFull, OutboxError

if TYPE_CHECKING:
    from .queue import Outbox

__all__ = ["Recovery", "Reconciliation", "rebuild_index", "lock_outbox", "read_item"]

log = logging.getLogger("edge.outbox.queue")


@dataclass
class Reconciliation:
    """What the files and the index disagree on (counted by a read-only scan, or acted on at start-up)."""

    unindexed: list[str] = field(default_factory=list)  # valid envelopes the index does not list
    invalid: list[str] = field(default_factory=list)  # file names that are not valid items
    tombstoned: list[str] = field(default_factory=list)  # deletions a crash interrupted
    size_mismatch: list[str] = field(default_factory=list)
    rows_without_file: list[str] = field(default_factory=list)
    tmp: list[str] = field(default_factory=list)
    evicted: list[str] = field(default_factory=list)  # over the caps once files were indexed again

    def line(self) -> str:
        """One line for a person, "" when files and index agree."""
        counts = ((self.unindexed, "item file(s) not in the index"), (self.invalid, "invalid file(s)"),
                  (self.tombstoned, "interrupted deletion(s)"), (self.size_mismatch, "size mismatch(es)"),
                  (self.rows_without_file, "indexed item(s) without a file"))
        return ", ".join(f"{len(v)} {what}" for v, what in counts if v)


def _tmp_in_use(name: str) -> bool:
    """A temporary file of a live writer (``.<name>.<pid>.tmp``, edge.durable) other than us."""
    try:
        pid = int(name[: -len(TMP_SUFFIX)].rsplit(".", 1)[1])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_item(path: Path) -> tuple[env_mod.Envelope, int]:
    """Decode an item file; raises EnvelopeError (or OSError) when it is not a valid item."""
    blob = path.read_bytes()
    env = env_mod.decode(blob)
    if f"{env.id}{ITEM_SUFFIX}" != path.name:
        raise env_mod.EnvelopeError(f"file name does not match the envelope's id {env.id}")
    return env, len(blob)


def insert_envelope(db: sqlite3.Connection, env: env_mod.Envelope, nbytes: int, ttl_s: float | None) -> None:
    expires = env.created + ttl_s if ttl_s else None
    db.execute("INSERT OR IGNORE INTO items(id, priority, created, expires, nbytes, meta) VALUES(?,?,?,?,?,?)",
               (env.id, env.priority, env.created, expires, nbytes, json.dumps(env.meta, separators=(",", ":"))))


def quarantine(root: Path, path: Path, why: str) -> None:
    log.error("outbox: %s %s; moving it to %s/", path, why, root / "quarantine")
    qdir = root / "quarantine"
    qdir.mkdir(exist_ok=True)
    os.replace(path, qdir / f"{path.name}.{int(time.time())}")


def _files(items_dir: Path) -> list[os.DirEntry]:
    with os.scandir(items_dir) as it:
        return [e for e in it if e.is_file()]


class Recovery:
    def _reconcile(self, act: bool) -> Reconciliation:
        """Compare the files with the index; with ``act`` (the owner, at start), fix what disagrees."""
        out = Reconciliation()
        rows = dict(self._db.execute("SELECT id, nbytes FROM items").fetchall())
        tombs = {r[0] for r in self._db.execute("SELECT id FROM removed")}
        seen: set[str] = set()
        fresh: list[tuple[env_mod.Envelope, int]] = []
        for e in _files(self.items_dir):
            name, path = e.name, Path(e.path)
            if name.endswith(TMP_SUFFIX):
                if not _tmp_in_use(name):
                    out.tmp.append(name)
                    if act:
                        unlink_quiet(path)
                continue
            item_id = name[: -len(ITEM_SUFFIX)] if name.endswith(ITEM_SUFFIX) else None
            if item_id in rows:
                size = e.stat().st_size
                if size == rows[item_id]:
                    seen.add(item_id)
                else:
                    out.size_mismatch.append(item_id)
                    if act:
                        quarantine(self.root, path, f"has {size} bytes, the index says {rows[item_id]}")
                continue
            if item_id in tombs:
                out.tombstoned.append(item_id)
                if act:
                    unlink_quiet(path)
                continue
            try:
                env, nbytes = read_item(path)
            except (OSError, env_mod.EnvelopeError) as err:
                out.invalid.append(name)
                if act:
                    quarantine(self.root, path, f"is not a valid item ({err})")
                continue
            out.unindexed.append(env.id)
            fresh.append((env, nbytes))
        out.rows_without_file = [i for i in rows if i not in seen]
        if act:
            self._apply(out, fresh)
        return out

    def _apply(self, out: Reconciliation, fresh: list[tuple[env_mod.Envelope, int]]) -> None:
        if fresh:
            log.warning("outbox: %d item file(s) in %s were not in the index (a crash before the commit, or an"
                        " empty, stale or foreign index); indexed them again", len(fresh), self.items_dir)
        if out.rows_without_file:
            log.error("outbox: %d indexed item(s) have no file (deleted by hand?); dropping their rows: %s",
                      len(out.rows_without_file), ", ".join(out.rows_without_file[:5]))
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            for env, nbytes in fresh:
                insert_envelope(db, env, nbytes, self.config.ttl_s)
            if fresh:
                self._bump_in_txn("reindexed", len(fresh))
            if out.invalid or out.size_mismatch:
                self._bump_in_txn("quarantined", len(out.invalid) + len(out.size_mismatch))
            if out.rows_without_file:
                self._delete_rows_in_txn(out.rows_without_file, "lost_missing_file")
            db.execute("DELETE FROM removed")  # every tombstoned file is gone now
            # Files indexed again may take the outbox over its caps: the eviction policy makes room.
            count, total = db.execute("SELECT COUNT(*), COALESCE(SUM(nbytes),0) FROM items").fetchone()
            victims = self._pick_victims(math.inf, count - self.config.max_items, total - self.config.max_bytes)
            if victims:
                self._delete_rows_in_txn(victims, "evicted")
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        out.evicted = victims or []
        self._unlink_items(out.evicted)
        if out.tmp or out.tombstoned:
            fsync_dir(self.items_dir)

    def _recover(self) -> dict[str, int]:
        """Start-up pass (owner only): reconcile files and index (module doc), then expire TTL."""
        with self._lock:
            r = self._reconcile(act=True)
        out = {"tmp_removed": len(r.tmp), "reindexed": len(r.unindexed),
               "quarantined": len(r.invalid) + len(r.size_mismatch), "deletions_finished": len(r.tombstoned),
               "rows_without_file": len(r.rows_without_file), "evicted": len(r.evicted)}
        out["expired"] = len(self.expire())
        return out

    def scan(self) -> Reconciliation:
        """What the start-up pass would change, changing nothing (``edge-queue stats``/``ls``)."""
        with self._lock:
            self._check_open()
            return self._reconcile(act=False)

    # ---------------------------------------------------------------- rebuild (edge-queue recover)

    @classmethod
    def rebuild(cls, config: OutboxConfig) -> tuple["Outbox", str]:
        """Recovery path for a corrupt index: build a new index from the item files under a temporary
        name, then put it in place; the old one is kept as ``outbox.db.corrupt-<time>``.

        Refuses while another process owns the outbox. Returns the opened outbox and the path the
        old index was kept as ("" when there was none)."""
        root = Path(config.root)
        if not (root / "items").is_dir():
            raise OutboxError(f"outbox: no outbox at {root} (no items/ directory); check edge-queue -o/--out")
        lock_fd = lock_outbox(root)
        if lock_fd is None:
            raise OutboxError(f"outbox: {root} is in use by another process (the daemon?); stop it first"
                              " (systemctl stop edge-daemon)")
        try:
            kept = rebuild_index(root, config.ttl_s, "corrupt")
        finally:
            os.close(lock_fd)
        return cls(config), kept


def lock_outbox(root: Path) -> int | None:
    """Take the outbox's flock; the fd, or None when another process holds it."""
    try:
        fd = os.open(root / "outbox.lock", os.O_RDWR | os.O_CREAT, 0o640)
    except OSError as e:
        raise OutboxError(f"outbox: cannot open {root / 'outbox.lock'}: {e.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def rebuild_index(root: Path, ttl_s: float | None, label: str) -> str:
    """Build an index of the valid item files as ``outbox.db.rebuild.tmp``, then rename it over
    ``outbox.db``, keeping the old one as ``outbox.db.<label>-<time>``. The caller holds the flock.
    On any failure the old index is untouched and the temporary one removed."""
    db, items = root / "outbox.db", root / "items"
    tmp = root / f"outbox.db.rebuild{TMP_SUFFIX}"
    for suffix in ("", "-journal"):
        unlink_quiet(f"{tmp}{suffix}")
    conn = None
    try:
        # A rollback journal while building: the finished file must stand alone, with no -wal beside it.
        conn = sqlite3.connect(tmp, isolation_level=None)
        conn.execute("PRAGMA synchronous=FULL")
        conn.executescript(_SCHEMA)
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("INSERT INTO info VALUES('schema_version', ?)", (str(SCHEMA_VERSION),))
        n = 0
        for e in _files(items):
            if not e.name.endswith(ITEM_SUFFIX):
                continue
            try:
                env, nbytes = read_item(Path(e.path))
            except (OSError, env_mod.EnvelopeError) as err:
                quarantine(root, Path(e.path), f"is not a valid item ({err})")
                continue
            insert_envelope(conn, env, nbytes, ttl_s)
            n += 1
        conn.execute("INSERT INTO counters VALUES('reindexed', ?)", (n,))
        conn.execute("COMMIT")
        conn.close()
        conn = None
        os.chmod(tmp, 0o640)
    except (sqlite3.Error, OSError) as e:
        if conn is not None:
            conn.close()
        for suffix in ("", "-journal"):
            unlink_quiet(f"{tmp}{suffix}")
        if is_disk_full(e, root):
            raise OutboxDiskFull(f"outbox: disk full building a new index in {root} ({free_bytes(root)} bytes"
                                 " free); nothing was changed: free space on its filesystem, then run"
                                 " edge-queue recover again") from None
        raise OutboxError(f"outbox: cannot rebuild the index of {root}: {e}; nothing was changed") from None
    kept = ""
    if db.exists():
        kept = str(root / f"outbox.db.{label}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}")
        for suffix in ("-wal", "-shm"):  # never let the new index meet the old one's WAL
            if os.path.exists(f"{db}{suffix}"):
                os.replace(f"{db}{suffix}", f"{kept}{suffix}")
        try:
            os.link(db, kept)  # the old index keeps its name until the swap below
        except OSError:  # no hard links (vfat): a crash before the swap leaves no index, which is rebuilt
            os.replace(db, kept)
    os.replace(tmp, db)
    fsync_dir(root)
    return kept
