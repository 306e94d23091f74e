"""The camera's capture log: every capture the daemon announced, by ``image_index``, on disk.

Why on disk: the camera protocol's ``image_count`` (CAMERA_CAPTURE_STATUS) counts captures
"forever", and a ground station that was away recovers what it missed by index
(MAV_CMD_REQUEST_MESSAGE 263), also after a daemon restart. One SQLite file (WAL,
``synchronous=FULL``) in the daemon's state directory.

A capture's life, one row:

* :meth:`CaptureLog.reserve` takes the next index before the keyframe goes into the outbox, so
  the stored item carries its index (``reserved``);
* :meth:`CaptureLog.mark_stored` records whether the outbox kept it (``stored`` / ``failed``);
* :meth:`CaptureLog.finalise` records the time, position and URL that are announced (``final``);
* :meth:`CaptureLog.mark_announced` that it went out while a ground station was listening.

Indexes are 0, 1, 2, … without gaps, and rows become final in index order (the camera component
finalises first in, first out), so the final rows are always 0 … ``image_count`` − 1. A restart
finds rows that never became final and finalises them with time and position unknown (a
capture's monotonic time means nothing in a new process): as captured when the outbox had
stored the item, as failed otherwise.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..durable import is_disk_full

__all__ = ["Capture", "CaptureLog", "CaptureLogError", "UNKNOWN_POSITION"]

# What CAMERA_FOV_STATUS uses for an unknown latitude/longitude; no valid coordinate is this large,
# so a ground station plots nothing (0, 0 would be a real place in the Gulf of Guinea).
UNKNOWN_POSITION = 2**31 - 1


class CaptureLogError(RuntimeError):
    """The capture log cannot be opened or written, with a one-line reason."""


@dataclass
class Capture:
    """One CAMERA_IMAGE_CAPTURED, as announced (and re-sent on request)."""

    time_boot_ms: int
    time_utc_us: int            # 0: unknown (no GPS time from the autopilot)
    lat_e7: int                 # UNKNOWN_POSITION: unknown
    lon_e7: int
    alt_mm: int
    relative_alt_mm: int
    q: tuple[float, float, float, float]   # NaN: unknown
    image_index: int
    file_url: str
    ok: bool = True             # capture_result: the image was stored
    item_id: str = ""

    @property
    def position_known(self) -> bool:
        return self.lat_e7 != UNKNOWN_POSITION


_SCHEMA = """
CREATE TABLE IF NOT EXISTS captures(
    image_index INTEGER PRIMARY KEY,
    item_id TEXT NOT NULL,
    state TEXT NOT NULL,                 -- reserved | stored | failed | final
    created REAL NOT NULL,               -- UNIX time the index was taken
    time_boot_ms INTEGER, time_utc_us INTEGER, lat INTEGER, lon INTEGER, alt INTEGER, relative_alt INTEGER,
    q TEXT, result INTEGER, file_url TEXT,
    announced INTEGER NOT NULL DEFAULT 0);
"""
_COLUMNS = "time_boot_ms, time_utc_us, lat, lon, alt, relative_alt, q, image_index, file_url, result, item_id"


def _q_text(q) -> str:
    return json.dumps([None if math.isnan(v) else float(v) for v in q])


def _row_capture(row) -> Capture:
    q = tuple(float("nan") if v is None else float(v) for v in json.loads(row[6]))
    return Capture(row[0], row[1], row[2], row[3], row[4], row[5], q, row[7], row[8] or "", bool(row[9]),
                   row[10])


class CaptureLog:
    """Thread-safe; one process writes it (the daemon)."""

    def __init__(self, path: str | Path, file_url=lambda item_id, index: ""):
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=10.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")  # an index once announced is never handed out again
            self._db.executescript(_SCHEMA)
            n, top = self._db.execute("SELECT COUNT(*), MAX(image_index) FROM captures").fetchone()
        except (OSError, sqlite3.Error) as e:
            raise self._error("cannot open", e) from None
        if n and top != n - 1:
            raise CaptureLogError(f"capture log {self.path}: indexes are not 0..{n - 1} (max {top}); "
                                  "it was edited or mixed with another file — move it aside to start again")
        self.next_index = n
        self._final = self._db.execute("SELECT COUNT(*) FROM captures WHERE state='final'").fetchone()[0]
        self.recovered = self._recover(file_url)

    def _error(self, what: str, e: BaseException) -> CaptureLogError:
        full = " (disk full)" if is_disk_full(e, self.path.parent) else ""
        reason = getattr(e, "strerror", None) or str(e)
        return CaptureLogError(f"capture log {self.path}: {what}: {reason}{full}")

    def _write(self, what: str, sql: str, args=()) -> None:
        try:
            self._db.execute(sql, args)
        except sqlite3.Error as e:
            raise self._error(what, e) from None

    def _recover(self, file_url) -> int:
        """Rows a previous run left unfinished: final now, with time and position unknown."""
        rows = self._db.execute("SELECT image_index, item_id, state FROM captures WHERE state != 'final' "
                                "ORDER BY image_index").fetchall()
        for index, item_id, state in rows:
            stored = state == "stored"
            cap = Capture(0, 0, UNKNOWN_POSITION, UNKNOWN_POSITION, 0, 0, (float("nan"),) * 4, index,
                          file_url(item_id, index) if stored else "", stored, item_id)
            self.finalise(cap)
        return len(rows)

    # -- the writer's side -----------------------------------------------------------------

    def reserve(self, item_id: str) -> int:
        """The next image index, durable before the caller uses it."""
        with self._lock:
            index = self.next_index
            self._write("cannot record a capture",
                        "INSERT INTO captures(image_index, item_id, state, created) VALUES(?,?,?,?)",
                        (index, item_id, "reserved", time.time()))
            self.next_index += 1
            return index

    def mark_stored(self, index: int, stored: bool) -> None:
        with self._lock:
            self._write("cannot record a capture", "UPDATE captures SET state=? WHERE image_index=?",
                        ("stored" if stored else "failed", index))

    def finalise(self, c: Capture) -> None:
        with self._lock:
            try:
                cur = self._db.execute(
                    "UPDATE captures SET state='final', time_boot_ms=?, time_utc_us=?, lat=?, lon=?, alt=?, "
                    "relative_alt=?, q=?, result=?, file_url=? WHERE image_index=? AND state != 'final'",
                    (c.time_boot_ms, c.time_utc_us, c.lat_e7, c.lon_e7, c.alt_mm, c.relative_alt_mm,
                     _q_text(c.q), int(c.ok), c.file_url, c.image_index))
            except sqlite3.Error as e:
                raise self._error("cannot record a capture", e) from None
            self._final += cur.rowcount

    def mark_announced(self, indexes) -> None:
        indexes = list(indexes)
        if not indexes:
            return
        with self._lock:
            try:
                self._db.executemany("UPDATE captures SET announced=1 WHERE image_index=?", [(i,) for i in indexes])
            except sqlite3.Error as e:
                raise self._error("cannot record an announcement", e) from None

    # -- reading ---------------------------------------------------------------------------

    @property
    def image_count(self) -> int:
        """Final captures: indexes 0 … image_count − 1 can be served."""
        return self._final

    def get(self, index: int) -> Capture | None:
        got = self.range(index, index)
        return got[0] if got else None

    def range(self, first: int, last: int, limit: int | None = None) -> list[Capture]:
        """Final captures with first <= index <= last, in index order."""
        with self._lock:
            rows = self._db.execute(f"SELECT {_COLUMNS} FROM captures WHERE state='final' AND image_index "
                                    "BETWEEN ? AND ? ORDER BY image_index LIMIT ?",
                                    (first, last, -1 if limit is None else limit)).fetchall()
        return [_row_capture(r) for r in rows]

    def unannounced(self, after: int = -1, limit: int = 100) -> list[Capture]:
        """Final captures not yet announced to a ground station, index > ``after``, oldest first."""
        with self._lock:
            rows = self._db.execute(f"SELECT {_COLUMNS} FROM captures WHERE state='final' AND announced=0 "
                                    "AND image_index > ? ORDER BY image_index LIMIT ?", (after, limit)).fetchall()
        return [_row_capture(r) for r in rows]

    def close(self) -> None:
        with self._lock:
            self._db.close()
