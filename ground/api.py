"""The ground's read side: what each vehicle sent, as the viewer and scripts see it (docs/ground.md).

Read-only queries over :class:`~ground.store.GroundStore`'s index (``ground.db``) and its files:
the vehicles, a vehicle's keyframes newest first, one keyframe's whole record, its image and text
mask, the track of its poses, and link health (arrivals and bytes per interval, duplicates,
refusals). It has its own query-only SQLite connection, so a viewer never holds up a receiver
(WAL). Every value in a keyframe's metadata came from a drone: numbers and strings are checked
for type here, and the page renders them as text.
"""

from __future__ import annotations

import base64
import binascii
import json
import logging
import math
import sqlite3
import threading
import time
from collections import OrderedDict
from typing import Any

from edge.file_url import parse as parse_file_url

from .store import GroundStore

__all__ = ["GroundAPI", "ORDERS", "REFUSAL_MEANINGS"]

log = logging.getLogger(__name__)

ORDERS = {"captured": "created", "received": "received"}  # ?order= -> the index column
MAX_LIMIT = 1000
MAX_TRACK = 20000
_PNG = b"\x89PNG\r\n\x1a\n"
_SUMMARY_CACHE = 20000  # stored keyframes never change, so their parsed summaries are kept (LRU)

# What each refusal status means for a drone's link (ground.http, ground.store).
REFUSAL_MEANINGS = {
    400: "bad envelope (garbage, bad hash or schema)",
    401: "no or unknown token",
    403: "credentials name another vehicle",
    404: "wrong path",
    409: "id already stored for another vehicle",
    411: "no Content-Length",
    413: "too large",
    415: "wrong Content-Type",
    429: "rate limited",
    507: "ground disk full",
}


def _num(v: Any) -> float | int | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    if isinstance(v, int):
        return v if abs(v) < 2**63 else None
    return v if math.isfinite(v) else None


def _text(v: Any, n: int = 200) -> str | None:
    return v[:n] if isinstance(v, str) else None


def _vector(v: Any, n: int) -> list[float] | None:
    if not isinstance(v, list) or len(v) != n:
        return None
    out = [_num(x) for x in v]
    return None if None in out else out


def _pose(p: Any) -> dict | None:
    """The pose record of edge.pose.Pose.to_dict, type-checked; None when it holds no position."""
    if not isinstance(p, dict):
        return None
    out: dict[str, Any] = {}
    lat, lon = _num(p.get("lat")), _num(p.get("lon"))
    if lat is not None and lon is not None and -90 <= lat <= 90 and -180 <= lon <= 180:
        out.update(lat=lat, lon=lon)
    for k in ("alt", "relative_alt", "t", "max_age_s"):
        if _num(p.get(k)) is not None:
            out[k] = _num(p.get(k))
    for k, n in (("ned", 3), ("rpy_deg", 3), ("q", 4)):
        if _vector(p.get(k), n) is not None:
            out[k] = _vector(p.get(k), n)
    if isinstance(p.get("extrapolated"), bool):
        out["extrapolated"] = p["extrapolated"]
    if _text(p.get("ned_source"), 40):
        out["ned_source"] = _text(p.get("ned_source"), 40)
    return out if ("lat" in out or "ned" in out) else (out or None)


def _words(v: Any) -> list[dict] | None:
    """``meta.words``: strings, or objects with ``text`` and optional ``conf`` and ``box`` [x, y, w, h]."""
    if not isinstance(v, list):
        return None
    out = []
    for w in v[:500]:
        if isinstance(w, str):
            out.append({"text": w[:100]})
        elif isinstance(w, dict) and isinstance(w.get("text"), str):
            d: dict[str, Any] = {"text": w["text"][:100]}
            if _num(w.get("conf")) is not None:
                d["conf"] = _num(w.get("conf"))
            if _vector(w.get("box"), 4) is not None:
                d["box"] = _vector(w.get("box"), 4)
            out.append(d)
    return out


def _mask_bytes(v: Any) -> bytes | None:
    """``meta.text_mask``: a PNG, base64 (a ``data:image/png;base64,`` prefix is allowed)."""
    if not isinstance(v, str) or not v:
        return None
    _, sep, b64 = v.partition("base64,")
    try:
        png = base64.b64decode(b64 if sep else v, validate=True)
    except (binascii.Error, ValueError):
        return None
    return png if png.startswith(_PNG) else None


class GroundAPI:
    """Queries over one ground store. ``allowed`` arguments: the vehicles a caller may see (None: all)."""

    def __init__(self, store: GroundStore, clock=time.time):
        self.store, self.root, self._clock = store, store.root, clock
        self._db = sqlite3.connect(self.root / "ground.db", check_same_thread=False, timeout=10.0)
        self._db.execute("PRAGMA query_only=ON")
        self._lock = threading.Lock()
        self._summaries: OrderedDict[str, dict] = OrderedDict()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # -- vehicles ---------------------------------------------------------------------------

    def vehicles(self, allowed: frozenset[str] | None = None) -> dict:
        """Every vehicle that sent something (a keyframe or a refused request), with its counts.
        ``unidentified``: refusals whose sender was not identified (bad tokens), for callers who
        may see every vehicle."""
        self.store.flush_refusals()
        seen: dict[str, dict] = {}
        for v, n, last, dups, nbytes in self._query(
                "SELECT vehicle, COUNT(*), MAX(received), SUM(duplicates), SUM(nbytes) FROM keyframes GROUP BY vehicle"):
            seen[v] = {"vehicle": v, "keyframes": n, "last_received": last, "duplicates": dups or 0,
                       "stored_bytes": nbytes or 0, "refusals": 0, "last_refusal": None}
        unidentified = {"refusals": 0, "last_refusal": None}
        for v, n, last in self._query("SELECT vehicle, SUM(count), MAX(last) FROM refusals GROUP BY vehicle"):
            entry = unidentified if v == "" else seen.setdefault(
                v, {"vehicle": v, "keyframes": 0, "last_received": None, "duplicates": 0, "stored_bytes": 0})
            entry.update(refusals=n, last_refusal=last)
        out = {"now": self._clock(),
               "vehicles": [seen[v] for v in sorted(seen) if allowed is None or v in allowed]}
        if allowed is None:
            out["unidentified"] = unidentified
        return out

    def has_vehicle(self, vehicle: str) -> bool:
        return bool(self._query("SELECT 1 FROM keyframes WHERE vehicle=? LIMIT 1", (vehicle,))
                    or self._query("SELECT 1 FROM refusals WHERE vehicle=? LIMIT 1", (vehicle,)))

    # -- keyframes --------------------------------------------------------------------------

    def keyframes(self, vehicle: str, limit: int = 100, before: str | None = None, order: str = "captured") -> dict:
        """A page of ``vehicle``'s keyframes, newest first by capture time (``order="captured"``,
        the drone's clock at enqueue) or by arrival (``"received"``). ``before``: the ``next``
        cursor of the previous page. Raises ValueError on a bad limit, order or cursor."""
        col = ORDERS.get(order)
        if col is None:
            raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
        if not 1 <= limit <= MAX_LIMIT:
            raise ValueError(f"limit must be 1..{MAX_LIMIT}, got {limit}")
        sql, args = f"SELECT id, {col}, duplicates FROM keyframes WHERE vehicle=?", [vehicle]
        if before:
            key, sep, after_id = before.rpartition(":")
            try:
                key_f = float(key)
            except ValueError:
                raise ValueError(f"before must be a cursor from an earlier page, got {before!r}") from None
            if not sep:
                raise ValueError(f"before must be a cursor from an earlier page, got {before!r}")
            sql += f" AND ({col} < ? OR ({col} = ? AND id < ?))"
            args += [key_f, key_f, after_id]
        rows = self._query(sql + f" ORDER BY {col} DESC, id DESC LIMIT ?", (*args, limit + 1))
        more = len(rows) > limit
        rows = rows[:limit]
        items = [s for s in (self._summary(vehicle, i, dups) for i, _, dups in rows) if s is not None]
        return {"vehicle": vehicle, "order": order, "keyframes": items,
                "next": f"{rows[-1][1]!r}:{rows[-1][0]}" if more and rows else None}

    def keyframe(self, vehicle: str, item_id: str) -> dict | None:
        """One keyframe's whole record: the envelope header as stored, the receipt, duplicates,
        the checked summary fields, the words read and whether a text mask came with it."""
        header = self._header(vehicle, item_id)
        if header is None:
            return None
        summary = self._summary(vehicle, item_id) or {}
        meta = header.get("meta") if isinstance(header.get("meta"), dict) else {}
        return {**summary, "meta": meta, "extra": header.get("extra") or {}, "received": header.get("received"),
                "payload_sha256": header.get("payload_sha256"), "payload_bytes": header.get("payload_bytes"),
                "words": _words(meta.get("words")), "words_by": _text(meta.get("words_by"), 80)}

    def image(self, vehicle: str, item_id: str) -> tuple[bytes, str] | None:
        """(JPEG bytes, content type) of a stored keyframe, None when there is none."""
        header = self._header(vehicle, item_id)
        if header is None:
            return None
        try:
            data = (self.root / vehicle / f"{item_id}.jpg").read_bytes()
        except OSError as e:
            log.warning("ground api: image of %s/%s unreadable: %s", vehicle, item_id, e)
            return None
        return data, str(header.get("content_type", "image/jpeg"))

    def mask(self, vehicle: str, item_id: str) -> bytes | None:
        """The PNG text mask the envelope carried (``meta.text_mask``), None when it carried none."""
        header = self._header(vehicle, item_id)
        meta = header.get("meta") if header is not None else None
        return _mask_bytes(meta.get("text_mask")) if isinstance(meta, dict) else None

    def track(self, vehicle: str, limit: int = MAX_TRACK) -> dict:
        """The poses of ``vehicle``'s latest ``limit`` keyframes, in capture order."""
        rows = self._query("SELECT id, duplicates FROM keyframes WHERE vehicle=? ORDER BY created DESC, id DESC "
                           "LIMIT ?", (vehicle, max(1, min(limit, MAX_TRACK))))
        points = []
        for item_id, dups in reversed(rows):
            s = self._summary(vehicle, item_id, dups)
            if s is not None and s["pose"] is not None and ("lat" in s["pose"] or "ned" in s["pose"]):
                p = s["pose"]
                points.append({"id": item_id, "created": s["created"], "lat": p.get("lat"), "lon": p.get("lon"),
                               "alt": p.get("relative_alt", p.get("alt")), "ned": p.get("ned"),
                               "score": s["sc_semantic"] if s["sc_semantic"] is not None else s["sc_quality"]})
        return {"vehicle": vehicle, "points": points, "keyframes": len(rows)}

    def resolve(self, file_url: str) -> tuple[str, str] | None:
        """(vehicle, id) of a stored keyframe that a CAMERA_IMAGE_CAPTURED ``file_url`` names:
        ``mininet-edge://<vehicle>/<id>``, the receiver's item URL ``.../<vehicle>/<id>.jpg``, or
        ``outbox:<id>``. None when it names nothing stored here."""
        named = parse_file_url(file_url)
        if named is None:
            return None
        vehicle, item_id = named
        rows = self._query("SELECT vehicle FROM keyframes WHERE id=?", (item_id,))
        if not rows or (vehicle is not None and rows[0][0] != vehicle):
            return None
        return rows[0][0], item_id

    def _header(self, vehicle: str, item_id: str) -> dict | None:
        # The path comes from the index's own row (checked on the way in), never from the request alone.
        if not self._query("SELECT 1 FROM keyframes WHERE id=? AND vehicle=?", (item_id, vehicle)):
            return None
        try:
            header = json.loads((self.root / vehicle / f"{item_id}.json").read_text())
        except (OSError, ValueError) as e:
            log.warning("ground api: record of %s/%s unreadable: %s", vehicle, item_id, e)
            return None
        return header if isinstance(header, dict) else None

    def _summary(self, vehicle: str, item_id: str, duplicates: int | None = None) -> dict | None:
        with self._lock:
            s = self._summaries.get(item_id)
            if s is not None:
                self._summaries.move_to_end(item_id)
        if s is None:
            header = self._header(vehicle, item_id)
            if header is None:
                return None
            s = self._summarise(vehicle, item_id, header)
            with self._lock:
                self._summaries[item_id] = s
                while len(self._summaries) > _SUMMARY_CACHE:
                    self._summaries.popitem(last=False)
        if duplicates is None:  # the one thing that changes after storing
            row = self._query("SELECT duplicates FROM keyframes WHERE id=?", (item_id,))
            duplicates = row[0][0] if row else 0
        return {**s, "duplicates": duplicates}

    @staticmethod
    def _summarise(vehicle: str, item_id: str, h: dict) -> dict:
        meta = h.get("meta") if isinstance(h.get("meta"), dict) else {}
        received = h.get("received") if isinstance(h.get("received"), dict) else {}
        window = _vector(meta.get("window"), 2)
        base = f"/v1/vehicles/{vehicle}/keyframes/{item_id}"
        return {
            "id": item_id, "vehicle": vehicle, "created": _num(h.get("created")), "priority": _num(h.get("priority")),
            "received_at": _num(received.get("time")), "via": _text(received.get("via"), 16),
            "bytes": received.get("bytes") if isinstance(received.get("bytes"), int) else None,
            "content_type": _text(h.get("content_type"), 40),
            "t": _num(meta.get("t")), "time_utc_us": _num(meta.get("time_utc_us")),
            "frame": _num(meta.get("frame")), "source_frame": _num(meta.get("source_frame")),
            "image_index": _num(meta.get("image_index")), "mode": _text(meta.get("mode"), 20),
            "base_frame": _num(meta.get("base_frame")), "base_reason": _text(meta.get("base_reason"), 40),
            "window": window, "emitted_at": _num(meta.get("emitted_at")), "evaluated": _num(meta.get("evaluated")),
            "sc_quality": _num(meta.get("sc_quality")), "sc_semantic": _num(meta.get("sc_semantic")),
            "text_fraction": _num(meta.get("text_fraction")), "blur": _num(meta.get("blur")),
            "brightness": _num(meta.get("brightness")), "model": _text(meta.get("model"), 80),
            "pose": _pose(meta.get("pose")), "reencoded": isinstance(h.get("extra"), dict) and "reencoded" in h["extra"],
            "has_words": bool(_words(meta.get("words"))), "has_mask": _mask_bytes(meta.get("text_mask")) is not None,
            "url": base, "image_url": f"{base}/image",
        }

    # -- link health ------------------------------------------------------------------------

    def stats(self, vehicle: str, window_s: float = 600.0, bin_s: float = 10.0) -> dict:
        """Link health of ``vehicle`` over the last ``window_s``: arrivals (new and duplicate) and
        bytes per ``bin_s`` interval and their rates, the last arrival, totals, refusals by status.
        Raises ValueError on a bad window."""
        if not (10 <= window_s <= 86400 and 1 <= bin_s <= window_s and window_s / bin_s <= 1440):
            raise ValueError(f"window_s must be 10..86400 and bin_s 1..window_s with at most 1440 bins, "
                             f"got {window_s:g}/{bin_s:g}")
        self.store.flush_refusals()
        now = self._clock()
        start = now - window_s
        nbins = math.ceil(window_s / bin_s)
        items, dups, nbytes = [0] * nbins, [0] * nbins, [0] * nbins
        last_arrival = None
        for t, n, dup in self._query("SELECT a.t, a.nbytes, a.duplicate FROM arrivals a JOIN keyframes k ON k.id = a.id "
                                     "WHERE k.vehicle = ? AND a.t >= ?", (vehicle, start)):
            i = min(nbins - 1, max(0, int((t - start) // bin_s)))
            (dups if dup else items)[i] += 1
            nbytes[i] += n
            last_arrival = t if last_arrival is None else max(last_arrival, t)
        count, stored, dup_total, first, last = self._query(
            "SELECT COUNT(*), SUM(nbytes), SUM(duplicates), MIN(received), MAX(received) FROM keyframes "
            "WHERE vehicle=?", (vehicle,))[0]
        if last is not None:
            last_arrival = last if last_arrival is None else max(last_arrival, last)
        refusals = [{"code": c, "count": n, "last": t, "error": e, "meaning": REFUSAL_MEANINGS.get(c, "")}
                    for c, n, t, e in self._query("SELECT code, count, last, error FROM refusals WHERE vehicle=? "
                                                  "ORDER BY code", (vehicle,))]
        recent = max(0, nbins - math.ceil(60 / bin_s))  # the bins of the last minute

        def rate(seq: list[int], first_bin: int) -> float:
            return sum(seq[first_bin:]) / ((nbins - first_bin) * bin_s)

        return {
            "vehicle": vehicle, "now": now, "window_s": window_s, "bin_s": bin_s, "start": start,
            "bins": {"items": items, "duplicates": dups, "bytes": nbytes},
            "rates": {"window": {"items_per_s": rate(items, 0), "duplicates_per_s": rate(dups, 0),
                                 "bytes_per_s": rate(nbytes, 0)},
                      "last_minute": {"items_per_s": rate(items, recent), "duplicates_per_s": rate(dups, recent),
                                      "bytes_per_s": rate(nbytes, recent)}},
            "keyframes": count, "stored_bytes": stored or 0, "duplicates": dup_total or 0,
            "first_received": first, "last_received": last, "last_arrival": last_arrival,
            "refusals": {"total": sum(r["count"] for r in refusals), "by_code": refusals},
        }
