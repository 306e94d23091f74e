"""Bandwidth budget: deficit bucket, RADIO_STATUS adaptation, re-encode to a byte cap, and the
>= 30 s run measured at the receiver (the only long outbox test)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge.outbox import Outbox, OutboxConfig, RadioConfig, RadioStatusAdapter, Uplink, UplinkConfig
from edge.outbox import envelope as env_mod
from edge.token_bucket import TokenBucket
from edge.outbox.imaging import ReencodeError, fit_to_cap
from edge.outbox.transports import Transport
from edge.outbox.transports.http import HTTPConfig, HTTPTransport

from helpers import Ground, free_port, ground_db, jpeg, need_file


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def max_window(events: list[tuple[float, int]], window: float) -> int:
    """Largest byte sum over any window [t, t+window) starting at an event."""
    events = sorted(events)
    best, j, acc = 0, 0, 0
    for i in range(len(events)):
        while j < len(events) and events[j][0] < events[i][0] + window:
            acc += events[j][1]
            j += 1
        best = max(best, acc)
        acc -= events[i][1]
    return best


def test_item_larger_than_burst_is_paced_not_starved():
    clock = FakeClock()
    b = TokenBucket(rate=1000, burst=500, clock=clock)
    assert b.wait_time() == 0
    b.consume(3000)  # six times the burst: allowed once, then paid back
    assert b.wait_time() == pytest.approx(2.5)
    clock.t += 2.0
    assert b.wait_time() == pytest.approx(0.5)
    clock.t += 0.5
    assert b.wait_time() == 0


def test_deficit_bucket_bounds_every_window():
    clock = FakeClock()
    rate, burst = 10_000, 2_000
    b = TokenBucket(rate, burst, clock)
    rng = np.random.default_rng(0)
    sent = []
    for _ in range(2000):
        w = b.wait_time()
        clock.t += w + float(rng.exponential(0.05))  # the sender is sometimes late
        size = int(rng.integers(500, 12_000))
        b.consume(size)
        sent.append((clock.t, size))
    duration = sent[-1][0] - sent[0][0]
    total = sum(s for _, s in sent)
    assert total <= burst + rate * duration + 12_000
    assert total >= 0.6 * rate * duration  # the budget is used, not wasted
    for window in (0.5, 1.0, 5.0):
        assert max_window(sent, window) <= burst + rate * window + 12_000


def test_radio_status_adaptation_follows_ardupilot_rules():
    clock = FakeClock()
    r = RadioStatusAdapter(RadioConfig(stale_s=5.0), clock=clock)
    assert r.factor() == 1.0  # no report yet
    for _ in range(10):
        r.update(txbuf=10)
    assert r.slowdown_ms == 600 and r.factor() == pytest.approx(1000 / 1600)
    r.update(txbuf=40)
    assert r.slowdown_ms == 620
    for _ in range(100):
        r.update(txbuf=10)
    assert r.slowdown_ms == 2000  # capped like stream_slowdown_ms
    for _ in range(45):
        r.update(txbuf=99)
    assert r.slowdown_ms == 200  # -40 steps stop at 200 ...
    r.update(txbuf=99)
    assert r.slowdown_ms == 180  # ... below it the buffer counts as > 90 %: -20 steps ...
    for _ in range(20):
        r.update(txbuf=92)
    assert r.slowdown_ms == 0  # ... down to 0
    r.update(txbuf=10)
    clock.t += 6.0
    assert r.factor() == 1.0  # a stale report is ignored


def test_radio_status_from_pymavlink_message_and_weak_rssi():
    from pymavlink.dialects.v20 import common

    r = RadioStatusAdapter(RadioConfig(rssi_min=80))
    msg = common.MAVLink_radio_status_message(rssi=60, remrssi=70, txbuf=75, noise=20, remnoise=20,
                                              rxerrors=0, fixed=0)
    r.update_from_mavlink(msg)
    assert (r.txbuf, r.rssi, r.slowdown_ms) == (75, 60, 20)  # buffer fine, signal weak: slow down


class Sink(Transport):
    """Accepts everything at once (for budget bookkeeping without a network)."""

    def __init__(self):
        self.sent, self._acks = [], []

    def send(self, item_id, blob):
        self.sent.append((time.monotonic(), len(blob)))
        self._acks.append(item_id)

    def poll_acks(self, timeout):
        if not self._acks and timeout > 0:
            time.sleep(timeout)
        out, self._acks = self._acks, []
        return out


def test_uplink_rate_follows_radio_status(tmp_path):
    box = Outbox(OutboxConfig(root=str(tmp_path / "box"), min_free_bytes=0))
    radio = RadioStatusAdapter()
    up = Uplink(box, Sink(), UplinkConfig(rate_bytes_s=100_000, burst_bytes=1000), radio=radio)
    up.step()
    assert up.stats.rate_bytes_s == pytest.approx(100_000)
    for _ in range(30):
        radio.update(txbuf=5)  # the radio's buffer is filling: back off
    up.step()
    assert up.stats.rate_bytes_s == pytest.approx(100_000 * 1000 / 2800)
    box.close()


def test_fit_to_cap_reencodes_then_downscales():
    import cv2

    payload = jpeg(np.random.default_rng(0), 640, 480, quality=95)
    blob = env_mod.encode(env_mod.Envelope("k1", "uav1", 1.0, 0.5, payload, {"score": 0.5}))
    assert fit_to_cap(blob, len(blob)) is blob
    for cap in (len(blob) // 2, 40_000):
        out = fit_to_cap(blob, cap)
        assert len(out) <= cap
        env = env_mod.decode(out)
        assert env.id == "k1" and env.meta == {"score": 0.5}
        assert env.extra["reencoded"]["original_bytes"] == len(payload)
        img = cv2.imdecode(np.frombuffer(env.payload, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[1] == round(640 * env.extra["reencoded"]["scale"])
    assert fit_to_cap(blob, 40_000) == fit_to_cap(blob, 40_000)  # a retry sends identical bytes
    with pytest.raises(ReencodeError, match="cannot fit"):
        fit_to_cap(blob, 300)


def test_uplink_reencodes_items_over_the_cap(tmp_path):
    box = Outbox(OutboxConfig(root=str(tmp_path / "box"), min_free_bytes=0))
    rng = np.random.default_rng(1)
    big = box.enqueue(jpeg(rng, 640, 480), {"score": 1}).id
    small = box.enqueue(jpeg(rng, 64, 48), {"score": 0}).id
    sink = Sink()
    up = Uplink(box, sink, UplinkConfig(rate_bytes_s=1e7, burst_bytes=10**6, item_byte_cap=30_000))
    assert up.drain(10)
    assert all(n <= 30_000 for _, n in sink.sent) and len(sink.sent) == 2
    assert up.stats.reencoded == 1 and box.stats().items == 0 and big != small
    box.close()


def test_reencode_only_while_the_budget_is_tight(tmp_path):
    box = Outbox(OutboxConfig(root=str(tmp_path / "box"), min_free_bytes=0))
    rng = np.random.default_rng(2)
    for _ in range(3):
        box.enqueue(jpeg(rng, 640, 480), {"score": 1})  # ~3 x 300 kB backlog
    radio = RadioStatusAdapter()
    sink = Sink()
    # 1 MB/s drains the 0.8 MB backlog in < 1 s: not tight, items go as stored.
    up = Uplink(box, sink, UplinkConfig(rate_bytes_s=1e6, burst_bytes=10**7, item_byte_cap=30_000,
                                        reencode_backlog_s=1.0), radio=radio)
    up.step()
    assert sink.sent[-1][1] > 30_000 and up.stats.reencoded == 0
    for _ in range(40):
        radio.update(txbuf=5)  # the radio chokes: the budget drops to a third, the backlog now takes > 1 s
    up.step()
    assert sink.sent[-1][1] <= 30_000 and up.stats.reencoded == 1
    up.step()  # one item left: 0.3 MB at 0.33 MB/s is under 1 s, so it goes as stored again
    assert sink.sent[-1][1] > 30_000 and up.stats.reencoded == 1
    box.close()


@pytest.mark.slow
def test_budget_holds_at_the_receiver_over_30_s(tmp_path):
    rate, burst = 40_000, 8_000
    duration = 31.0
    ground = Ground(tmp_path / "ground", http_port=free_port()).start()
    box = Outbox(OutboxConfig(root=str(tmp_path / "box"), min_free_bytes=0))
    rng = np.random.default_rng(7)
    sizes = []
    try:
        for i in range(100):
            # 10-45 kB items: most are larger than the 8 kB burst, so the deficit path is exercised.
            w = int(rng.integers(110, 260))
            r = box.enqueue(jpeg(rng, w, w * 3 // 4), {"score": float(rng.random())})
            sizes.append(box.get(r.id).nbytes)
        assert rate * duration < sum(sizes)  # the backlog outlasts the run
        up = Uplink(box, HTTPTransport(HTTPConfig(url=ground.url)),
                    UplinkConfig(rate_bytes_s=rate, burst_bytes=burst))
        stop = threading.Event()
        t = threading.Thread(target=up.run, args=(stop,))
        t.start()
        time.sleep(duration)
        stop.set()
        t.join(10)
        up.stop()
    finally:
        ground.stop()
        box.close()
    db = ground_db(tmp_path / "ground")
    events = db.execute("SELECT t, nbytes FROM arrivals ORDER BY t").fetchall()
    span = events[-1][0] - events[0][0]
    total = sum(n for _, n in events)
    biggest = max(sizes)
    worst = max_window(events, 1.0)
    print(f"\nbudget {rate} B/s burst {burst}: {len(events)} items, {total} B in {span:.1f} s "
          f"({total / span:.0f} B/s), worst 1 s window {worst} B, bound rate+burst+item {rate + burst + biggest} B")
    assert span >= 29.0
    assert worst <= rate + burst + biggest
    assert total / span >= 0.85 * rate  # paced, not starved
    assert total / span <= 1.05 * rate + (burst + biggest) / span


def test_real_flight_radio_status_replay(shared_data):
    """RADIO_STATUS from a real ArduCopter flight (SiK radio): a healthy buffer is never throttled,
    and an RSSI floor above the link's weak moments slows the budget during them."""
    from pymavlink import mavutil

    tlog = need_file(shared_data / "mavlink_logs" / "dronekit_flight_replay_flight.tlog")
    conn = mavutil.mavlink_connection(str(tlog))
    msgs = []
    while (m := conn.recv_match(type="RADIO_STATUS")) is not None:
        msgs.append(m)
    assert len(msgs) > 100
    healthy = RadioStatusAdapter(clock=lambda: 0.0)
    fussy = RadioStatusAdapter(RadioConfig(rssi_min=100), clock=lambda: 0.0)
    worst_healthy, worst_fussy = 1.0, 1.0
    for m in msgs:
        healthy.update_from_mavlink(m, now=m._timestamp)
        fussy.update_from_mavlink(m, now=m._timestamp)
        worst_healthy = min(worst_healthy, healthy.factor(now=m._timestamp))
        worst_fussy = min(worst_fussy, fussy.factor(now=m._timestamp))
    assert min(m.txbuf for m in msgs) >= 50  # this flight's radio buffer never ran low ...
    assert worst_healthy == 1.0  # ... so the budget was never cut
    assert min(m.rssi for m in msgs) < 100 and worst_fussy < 1.0
