"""Delivery: at-least-once through real transports, outages on loopback, de-duplication at the ground."""

from __future__ import annotations

import hashlib
import json
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport
from edge.outbox import envelope as env_mod
from ground.http import GroundHTTPServer
from ground.store import GroundStore
from edge.outbox.transports import ItemRejected, Transport

from helpers import MOSQUITTO, Ground, Mosquitto, free_port, ground_db, jpeg, wait_for

needs_mosquitto = pytest.mark.skipif(MOSQUITTO is None, reason="Debian's mosquitto broker is not installed "
                                     "(apt-get install mosquitto; listed in scripts/system-packages.txt)")

KF_HEADERS = {"Content-Type": "application/x-mininet-keyframe"}  # the receiver refuses other types (415)
FAST = dict(rate_bytes_s=2_000_000, burst_bytes=200_000, ack_timeout_s=1.5, retry_base_s=0.2, retry_max_s=1.0,
            link_retry_max_s=0.5)


def fill(box: Outbox, rng, n: int, start: int = 0) -> dict[str, str]:
    """Enqueue n keyframes; returns id -> payload sha256."""
    out = {}
    for i in range(start, start + n):
        payload = jpeg(rng, 96, 72)
        r = box.enqueue(payload, {"i": i, "score": float(rng.random())})
        assert r.stored
        out[r.id] = hashlib.sha256(payload).hexdigest()
    return out


def check_exactly_once(ground_root, expected: dict[str, str], vehicle: str = "uav1") -> int:
    """Every expected id is stored exactly once and intact; returns how many duplicates were dropped."""
    db = ground_db(ground_root)
    rows = db.execute("SELECT id, duplicates FROM keyframes").fetchall()
    ids = [r[0] for r in rows]
    assert len(ids) == len(set(ids))
    assert set(ids) == set(expected), f"missing {len(set(expected) - set(ids))}, extra {len(set(ids) - set(expected))}"
    for item_id, sha in expected.items():
        data = (ground_root / vehicle / f"{item_id}.jpg").read_bytes()
        assert hashlib.sha256(data).hexdigest() == sha
        meta = json.loads((ground_root / vehicle / f"{item_id}.json").read_text())
        assert meta["id"] == item_id and meta["vehicle"] == vehicle
    arrivals = db.execute("SELECT COUNT(*) FROM arrivals").fetchone()[0]
    return arrivals - len(ids)


def run_uplink(up: Uplink):
    stop = threading.Event()
    t = threading.Thread(target=up.run, args=(stop,), daemon=True)
    t.start()
    return stop, t


def new_box(tmp_path) -> Outbox:
    return Outbox(OutboxConfig(root=str(tmp_path / "box"), vehicle="uav1", min_free_bytes=0))


@needs_mosquitto
@pytest.mark.slow
def test_mqtt_broker_down_then_up_delivers_everything_once(tmp_path):
    broker = Mosquitto(tmp_path).start()
    ground = Ground(tmp_path / "ground", mqtt_port=broker.port).start()
    box = new_box(tmp_path)
    rng = np.random.default_rng(0)
    expected = fill(box, rng, 20)
    up = Uplink(box, make_transport("mqtt", {"port": broker.port}), UplinkConfig(**FAST))
    stop, t = run_uplink(up)
    try:
        wait_for(lambda: up.stats.acked >= 5, 20, "first acks")
        broker.stop()  # outage: items pile up and keep their order
        expected.update(fill(box, rng, 15, start=20))
        time.sleep(1.0)
        assert box.stats().items > 0 and up.stats.link_up is False
        broker.start()
        wait_for(lambda: box.stats().items == 0, 60, "the outbox to drain after the broker came back")
    finally:
        stop.set()
        t.join(5)
        up.stop()
        ground.stop()
        broker.stop()
    dups = check_exactly_once(tmp_path / "ground", expected)
    assert box.stats().counters["acked"] == 35
    print(f"\nbroker outage: 35 items delivered, {dups} duplicate(s) dropped by the ground")


@needs_mosquitto
@pytest.mark.slow
def test_mqtt_ground_receiver_killed_then_back(tmp_path):
    broker = Mosquitto(tmp_path).start()
    groot = tmp_path / "ground"
    ground = Ground(groot, mqtt_port=broker.port).start()
    box = new_box(tmp_path)
    rng = np.random.default_rng(1)
    expected = fill(box, rng, 15)
    up = Uplink(box, make_transport("mqtt", {"port": broker.port, "vehicle": "uav1"}),
                UplinkConfig(**{**FAST, "rate_bytes_s": 60_000, "burst_bytes": 5_000}))
    stop, t = run_uplink(up)
    try:
        wait_for(lambda: up.stats.acked >= 3, 20, "first acks")
        ground.kill()  # kill -9 the receiver mid-stream
        expected.update(fill(box, rng, 10, start=15))
        time.sleep(2.5)  # long enough for ack timeouts and retries
        assert box.stats().items > 0
        ground = Ground(groot, mqtt_port=broker.port).start()
        wait_for(lambda: box.stats().items == 0, 60, "the outbox to drain after the receiver came back")
    finally:
        stop.set()
        t.join(5)
        up.stop()
        ground.stop()
        broker.stop()
    check_exactly_once(groot, expected)
    assert up.stats.item_failures > 0  # the outage really cost acks, and was retried


@pytest.mark.slow
def test_http_receiver_down_then_up_drains_in_priority_order(tmp_path):
    """During the outage items pile up to the cap (the best 8 of 16 survive), then drain best first."""
    port = free_port()
    groot = tmp_path / "ground"
    box = Outbox(OutboxConfig(root=str(tmp_path / "box"), vehicle="uav1", min_free_bytes=0, max_items=8))
    rng = np.random.default_rng(2)
    up = Uplink(box, make_transport("http", {"url": f"http://127.0.0.1:{port}/v1/keyframes"}),
                UplinkConfig(**{**FAST, "max_inflight": 1}))
    stop, t = run_uplink(up)
    expected = {}
    for prio in rng.permutation(16):
        payload = jpeg(rng, 64, 48)
        r = box.enqueue(payload, {"p": int(prio)}, priority=float(prio))
        if r.stored:
            expected[r.id] = hashlib.sha256(payload).hexdigest()
        for victim in r.evicted:
            del expected[victim]
        time.sleep(0.05)
    ground = None
    try:
        wait_for(lambda: up.stats.link_failures >= 2, 10, "failed tries while the receiver is down")
        assert box.stats().items == 8 and box.stats().retrying == 0  # a dead link does not age the items
        assert sorted(i.priority for i in box.list()) == [float(p) for p in range(8, 16)]
        ground = Ground(groot, http_port=port).start()
        wait_for(lambda: box.stats().items == 0, 30, "the outbox to drain")
    finally:
        stop.set()
        t.join(5)
        up.stop()
        if ground:
            ground.stop()
    assert check_exactly_once(groot, expected) == 0
    prios = [r[0] for r in ground_db(groot).execute("SELECT priority FROM keyframes ORDER BY received")]
    assert prios == sorted(prios, reverse=True)


def test_retry_after_lost_ack_is_deduplicated(tmp_path):
    """The receiver stores an item but the ack never reaches the drone: the resend is acked, not re-stored."""
    store = GroundStore(tmp_path / "ground")
    box = new_box(tmp_path)
    expected = fill(box, np.random.default_rng(3), 3)
    item = box.list()[0]
    store.store(box.read(item.id), "http")  # first copy arrived, its ack was lost
    srv = GroundHTTPServer(store, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        up = Uplink(box, make_transport("http", {"url": srv.url}), UplinkConfig(**FAST))
        assert up.drain(20)
    finally:
        srv.shutdown()
    assert check_exactly_once(tmp_path / "ground", expected) == 1
    (dups,) = ground_db(tmp_path / "ground").execute("SELECT duplicates FROM keyframes WHERE id=?", (item.id,)).fetchone()
    assert dups == 1


def test_ground_refuses_garbage_with_a_clear_error(tmp_path):
    store = GroundStore(tmp_path / "ground")
    srv = GroundHTTPServer(store, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    good = env_mod.encode(env_mod.Envelope("abc", "uav1", 1.0, 0.0, b"\xff\xd8data", {}))
    corrupted = good[:-1] + bytes([good[-1] ^ 1])
    try:
        for body, msg in ((b"not an envelope", "bad magic"), (corrupted, "SHA-256 mismatch"),
                          (good[:-3], "payload is")):
            req = urllib.request.Request(srv.url, data=body, method="POST", headers=KF_HEADERS)
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(req, timeout=5)
            assert e.value.code == 400 and msg in json.loads(e.value.read())["error"]
        with urllib.request.urlopen(urllib.request.Request(srv.url, data=good, method="POST", headers=KF_HEADERS),
                                    timeout=5) as r:
            assert json.loads(r.read()) == {"id": "abc", "duplicate": False}
    finally:
        srv.shutdown()
    assert store.ids() == ["abc"]


def test_spool_transport_writes_complete_pairs(tmp_path):
    box = new_box(tmp_path)
    expected = fill(box, np.random.default_rng(4), 5)
    spool = tmp_path / "spool"
    up = Uplink(box, make_transport("spool", {"directory": str(spool)}), UplinkConfig(**FAST))
    assert up.drain(10)
    names = sorted(p.name for p in spool.iterdir())
    assert names == sorted([f"{i}.jpg" for i in expected] + [f"{i}.json" for i in expected])
    for item_id, sha in expected.items():
        assert hashlib.sha256((spool / f"{item_id}.jpg").read_bytes()).hexdigest() == sha
        assert json.loads((spool / f"{item_id}.json").read_text())["payload_sha256"] == sha


def test_transport_config_errors_name_the_field():
    with pytest.raises(ValueError, match="unknown transport 'ftp'"):
        make_transport("ftp", {})
    with pytest.raises(ValueError, match="mqtt.port"):
        make_transport("mqtt", {"port": 0})
    with pytest.raises(ValueError, match="http.url"):
        make_transport("http", {"url": "ftp://x"})
    with pytest.raises(ValueError, match=r"mqtt: unknown key\(s\) \['hots'\]"):
        make_transport("mqtt", {"hots": "x"})


def test_mqtt_vehicle_comes_from_the_outbox_and_a_mismatch_is_refused(tmp_path):
    box = new_box(tmp_path)
    t = make_transport("mqtt", {"port": 1})
    Uplink(box, t, UplinkConfig(**FAST))
    assert t.config.vehicle == "uav1"
    with pytest.raises(ValueError, match="differs from outbox.vehicle"):
        Uplink(box, make_transport("mqtt", {"port": 1, "vehicle": "uav2"}), UplinkConfig(**FAST))


class FlakyReceiver(Transport):
    """Refuses the first `fails` tries of one item; acks everything else at once."""

    name = "flaky"

    def __init__(self, bad_id: str, fails: int):
        self.bad_id, self.fails, self.order, self._acks = bad_id, fails, [], []

    def send(self, item_id, blob):
        if item_id == self.bad_id and self.fails > 0:
            self.fails -= 1
            raise ItemRejected(f"flaky: refused {item_id}")
        self.order.append(item_id)
        self._acks.append(item_id)

    def poll_acks(self, timeout):
        if not self._acks and timeout > 0:
            time.sleep(timeout)
        out, self._acks = self._acks, []
        return out


def test_refused_item_backs_off_alone_and_is_retried(tmp_path):
    box = new_box(tmp_path)
    best = box.enqueue(jpeg(np.random.default_rng(5), 32, 24), priority=9).id
    rest = [box.enqueue(jpeg(np.random.default_rng(i), 32, 24), priority=1).id for i in range(3)]
    rx = FlakyReceiver(best, fails=2)
    up = Uplink(box, rx, UplinkConfig(**FAST))
    assert up.drain(20)
    assert rx.order[:3] == rest  # the refused best item did not hold the others back ...
    assert rx.order[-1] == best  # ... and got through on its third try
    assert up.stats.item_failures == 2 and up.stats.link_failures == 0
    assert box.stats().counters["acked"] == 4
