"""Outbox benchmark: enqueue rate (items/s) and the uplink's CPU cost per MB sent.

    python bench/outbox.py [--items 200] [--width 1280]

Keyframes are the real DJI survey photos in ../shared/data (resized to --width), or a synthetic
textured image when that folder is absent. Enqueue is measured with the shipped durability
settings (SQLite WAL, synchronous=FULL, fsync of file and directory) for JPEG bytes and for a BGR
array (which adds the JPEG encode). Uplink CPU is this process's CPU time (all threads) while it
drains the outbox with an unlimited budget; the receiver (edge-ground, mosquitto) runs in other
processes and is not counted.
"""

from __future__ import annotations

import argparse
import os
import platform
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport  # noqa: E402
from helpers import MOSQUITTO, Ground, Mosquitto, free_port  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "drone_aerial_brighton_beach" / "images_2000px"


def frames(width: int) -> tuple[list[np.ndarray], str]:
    paths = sorted(DATA.glob("*.JPG")) if DATA.is_dir() else []
    if paths:
        out = []
        for p in paths:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            h = round(img.shape[0] * width / img.shape[1])
            out.append(cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA))
        return out, f"{len(out)} DJI survey photos ({DATA.relative_to(REPO.parent)}) at {width} px"
    rng = np.random.default_rng(0)
    h = width * 9 // 16
    base = cv2.GaussianBlur(rng.integers(0, 256, (h, width, 3), dtype=np.uint8), (0, 0), 3)
    return [np.roll(base, 37 * i, axis=1) for i in range(8)], f"synthetic textured frames at {width}x{h}"


def bench_enqueue(root: Path, imgs: list[np.ndarray], n: int) -> dict[str, float]:
    jpegs = [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for im in imgs]
    res = {"jpeg_kb": float(np.mean([len(j) for j in jpegs]) / 1000)}
    with Outbox(OutboxConfig(root=str(root / "enq-bytes"), min_free_bytes=0)) as box:
        t = time.perf_counter()
        for i in range(n):
            box.enqueue(jpegs[i % len(jpegs)], {"score": (i % 10) / 10, "i": i})
        res["bytes_items_s"] = n / (time.perf_counter() - t)
    # Side by side: the same files and rows with no fsync and synchronous=NORMAL (what a queue without
    # power-loss durability, e.g. persist-queue or litequeue defaults, pays), to show what durability costs.
    import sqlite3

    plain = root / "enq-plain"
    plain.mkdir()
    db = sqlite3.connect(plain / "q.db", isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=NORMAL")
    db.execute("CREATE TABLE q(id INTEGER PRIMARY KEY, prio REAL, path TEXT)")
    t = time.perf_counter()
    for i in range(n):
        path = plain / f"{i}.jpg"
        tmp = plain / f".{i}.tmp"
        tmp.write_bytes(jpegs[i % len(jpegs)])
        os.replace(tmp, path)
        db.execute("INSERT INTO q(prio, path) VALUES(?, ?)", ((i % 10) / 10, str(path)))
    res["plain_items_s"] = n / (time.perf_counter() - t)
    db.close()
    with Outbox(OutboxConfig(root=str(root / "enq-array"), min_free_bytes=0)) as box:
        m = max(20, n // 4)
        t = time.perf_counter()
        for i in range(m):
            box.enqueue(imgs[i % len(imgs)], {"score": (i % 10) / 10, "i": i})
        res["array_items_s"] = m / (time.perf_counter() - t)
    return res


def bench_uplink(root: Path, imgs: list[np.ndarray], n: int, kind: str,
                 rate: float = 1e12) -> dict[str, float] | str:
    box = Outbox(OutboxConfig(root=str(root / f"up-{kind}-{rate:g}"), vehicle="bench", min_free_bytes=0))
    jpegs = [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for im in imgs]
    for i in range(n):
        box.enqueue(jpegs[i % len(jpegs)], {"score": (i % 10) / 10})
    stop = []
    if kind == "http":
        # The receiver's per-vehicle request limit (10/s by default) would cap the rate measured here.
        g = Ground(root / f"ground-http-{rate:g}", http_port=free_port(), extra_args=("--rate", "0")).start()
        stop.append(g.stop)
        settings = {"url": g.url}
    elif kind == "mqtt":
        if MOSQUITTO is None:
            box.close()
            return "skipped: mosquitto not installed"
        m = Mosquitto(root).start()
        g = Ground(root / "ground-mqtt", mqtt_port=m.port).start()
        stop += [g.stop, m.stop]
        settings = {"port": m.port}
    else:
        settings = {"directory": str(root / "spool")}
    try:
        up = Uplink(box, make_transport(kind, settings),
                    UplinkConfig(rate_bytes_s=rate, burst_bytes=min(1 << 30, int(rate / 10)), max_inflight=8))
        cpu0, t0 = time.process_time(), time.perf_counter()
        ok = up.drain(300)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
        s = up.stats
        up.stop()
    finally:
        for f in stop:
            f()
        box.close()
    if not ok:
        return f"did not drain ({s.line()})"
    mb = s.sent_bytes / 1e6
    return {"mb": mb, "cpu_s_per_mb": cpu / mb, "mb_s": mb / wall, "items": s.sent_items, "cpu_frac": cpu / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--items", type=int, default=200)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--dir", help="where to put the outbox (default: a temp dir; pick the drone's disk to measure it)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    a = ap.parse_args()
    imgs, source = frames(a.width)
    from edge.host_cpu import host_cpu, host_line

    print(f"outbox benchmark: {source}; host {host_line()}, python {platform.python_version()}")
    figures: dict = {"host": host_cpu(), "source": source, "items": a.items, "uplink": {}}
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        root = Path(d)
        e = bench_enqueue(root, imgs, a.items)
        figures["enqueue"] = e
        print(f"enqueue ({e['jpeg_kb']:.0f} kB JPEGs, SQLite WAL synchronous=FULL + fsync):")
        print(f"  JPEG bytes : {e['bytes_items_s']:8.1f} items/s  ({1000 / e['bytes_items_s']:.2f} ms/item)")
        print(f"  BGR array  : {e['array_items_s']:8.1f} items/s  ({1000 / e['array_items_s']:.2f} ms/item,"
              f" JPEG q90 encode included)")
        print(f"  baseline without fsync, synchronous=NORMAL: {e['plain_items_s']:8.1f} items/s"
              f" -> durability costs {e['plain_items_s'] / e['bytes_items_s']:.1f}x")
        print("uplink CPU per MB sent (unlimited budget; receiver in another process):")
        for kind in ("spool", "http", "mqtt"):
            r = bench_uplink(root, imgs, a.items, kind)
            figures["uplink"][kind] = r
            if isinstance(r, str):
                print(f"  {kind:5}: {r}")
            else:
                print(f"  {kind:5}: {r['cpu_s_per_mb'] * 1000:6.1f} ms CPU/MB   ({r['mb']:.1f} MB, {r['items']} items,"
                      f" {r['mb_s']:.1f} MB/s wall)")
        # Paced at a radio-like budget the loop mostly waits: what does that cost per MB and per second?
        paced = 2_000_000.0
        r = bench_uplink(root, imgs, max(8, int(paced * 4 / (e["jpeg_kb"] * 1000))), "http", rate=paced)
        figures["uplink"]["http_paced_2MB_s"] = r
        if not isinstance(r, str):
            print(f"  http paced at {paced / 1e6:g} MB/s: {r['cpu_s_per_mb'] * 1000:.1f} ms CPU/MB,"
                  f" {100 * r['cpu_frac']:.1f} % of one CPU ({r['mb_s']:.2f} MB/s achieved)")
    if a.json:
        a.json.write_text(json.dumps(figures, indent=1, default=str))


if __name__ == "__main__":
    main()
