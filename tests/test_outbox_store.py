"""Outbox store: order, caps and eviction, TTL, recovery pass, corrupt index, bad input."""

from __future__ import annotations

import hashlib
import os
import sqlite3
import time

import numpy as np
import pytest

from edge.outbox import Outbox, OutboxConfig, OutboxCorrupt
from edge.outbox import envelope as env_mod
from edge.outbox.cli import main as queue_main

from helpers import jpeg


def cfg(tmp_path, **kw):
    kw.setdefault("min_free_bytes", 0)
    return OutboxConfig(root=str(tmp_path / "box"), vehicle="uav1", **kw)


def fake_jpeg(n: int, tag: int = 0) -> bytes:
    return b"\xff\xd8" + bytes([tag % 256]) * n


def test_send_order_is_priority_then_fifo(tmp_path):
    with Outbox(cfg(tmp_path)) as box:
        ids = {}
        for name, prio in [("a", 1), ("b", 5), ("c", 1), ("d", 5), ("e", 3)]:
            ids[name] = box.enqueue(fake_jpeg(100), {"name": name}, priority=prio).id
        order = [i.meta["name"] for i in box.list()]
        assert order == ["b", "d", "e", "a", "c"]
        assert box.next_ready().meta["name"] == "b"
        assert box.next_ready(exclude=[ids["b"]]).meta["name"] == "d"


def test_priority_defaults_to_selection_score(tmp_path):
    with Outbox(cfg(tmp_path)) as box:
        box.enqueue(fake_jpeg(10), {"score": 0.2})
        hi = box.enqueue(fake_jpeg(10), {"score": 0.9}).id
        box.enqueue(fake_jpeg(10), {})
        assert box.list()[0].id == hi
        assert [i.priority for i in box.list()] == [0.9, 0.2, 0.0]


def test_bgr_array_is_jpeg_encoded_at_configured_quality(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    sizes = []
    for q in (30, 95):
        with Outbox(cfg(tmp_path / f"q{q}", jpeg_quality=q)) as box:
            r = box.enqueue(img, {"score": 1.0})
            env = env_mod.decode(box.read(r.id))
            dec = cv2.imdecode(np.frombuffer(env.payload, np.uint8), cv2.IMREAD_COLOR)
            assert dec.shape == img.shape
            assert env.vehicle == "uav1" and env.meta == {"score": 1.0} and env.id == r.id
            sizes.append(len(env.payload))
    assert sizes[0] < sizes[1]


def test_item_file_roundtrips_payload_and_metadata(tmp_path):
    with Outbox(cfg(tmp_path)) as box:
        payload = jpeg(np.random.default_rng(1))
        meta = {"score": 0.7, "pose": [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0], "model": "sha256:abc", "t": 12.5}
        r = box.enqueue(payload, meta)
        env = env_mod.decode(box.read(r.id))
        assert env.payload == payload and env.meta == meta and env.priority == 0.7
        assert box.stats().bytes == len(box.read(r.id))


def test_item_cap_evicts_lowest_priority_oldest_first(tmp_path):
    with Outbox(cfg(tmp_path, max_items=3)) as box:
        a = box.enqueue(fake_jpeg(10), priority=1).id
        b = box.enqueue(fake_jpeg(10), priority=1).id
        c = box.enqueue(fake_jpeg(10), priority=2).id
        r = box.enqueue(fake_jpeg(10), priority=9)
        assert r.stored and r.evicted == (a,)
        r = box.enqueue(fake_jpeg(10), priority=9)
        assert r.stored and r.evicted == (b,)
        # A newcomer lower than everything stored is itself the one dropped.
        r = box.enqueue(fake_jpeg(10), priority=0)
        assert not r.stored and "higher priority" in r.reason
        assert {i.id for i in box.list()} >= {c}
        assert box.stats().items == 3
        assert box.stats().counters["evicted"] == 2 and box.stats().counters["rejected"] == 1
        assert len(os.listdir(box.items_dir)) == 3  # evicted files are gone too


def test_byte_cap_never_evicts_newest_high_scorer_or_pinned(tmp_path):
    item = len(env_mod.encode(env_mod.Envelope("x" * 32, "uav1", 0.0, 0.0, fake_jpeg(10_000), {})))
    with Outbox(cfg(tmp_path, max_bytes=3 * item + 100)) as box:
        low = box.enqueue(fake_jpeg(10_000), priority=0.1).id
        pinned = box.enqueue(fake_jpeg(10_000), priority=0.05).id
        best = box.enqueue(fake_jpeg(10_000), priority=0.99).id
        box.pin(pinned)  # in flight: must survive
        r = box.enqueue(fake_jpeg(10_000), priority=0.5)
        assert r.stored and r.evicted == (low,)
        r = box.enqueue(fake_jpeg(10_000), priority=0.6)
        # Only the 0.5 item is below 0.6 and not pinned.
        assert r.stored and len(r.evicted) == 1 and r.evicted[0] not in (pinned, best)
        ids = {i.id for i in box.list()}
        assert best in ids and pinned in ids and box.stats().bytes <= box.config.max_bytes


def test_oversized_item_and_bad_input_are_refused_cleanly(tmp_path):
    with Outbox(cfg(tmp_path, max_bytes=5000)) as box:
        with pytest.raises(ValueError, match="exceeds max_bytes"):
            box.enqueue(fake_jpeg(10_000))
        with pytest.raises(ValueError, match="not a JPEG"):
            box.enqueue(b"GIF89a garbage")
        with pytest.raises(ValueError, match="uint8"):
            box.enqueue(np.zeros((4, 4), np.float32))
        with pytest.raises(ValueError, match="priority"):
            box.enqueue(fake_jpeg(10), priority=float("nan"))
        with pytest.raises(ValueError, match="JSON"):
            box.enqueue(fake_jpeg(10), {"bad": object()})
        assert box.stats().items == 0 and os.listdir(box.items_dir) == []


def test_caller_chosen_id_must_be_new(tmp_path):
    with Outbox(cfg(tmp_path)) as box:
        box.enqueue(fake_jpeg(100, 1), item_id="kf-000001")
        with pytest.raises(ValueError, match="already stored"):
            box.enqueue(fake_jpeg(100, 2), item_id="kf-000001")
        assert env_mod.decode(box.read("kf-000001")).payload == fake_jpeg(100, 1)  # the first one is untouched
        with pytest.raises(ValueError, match="item id"):
            box.enqueue(fake_jpeg(10), item_id="../escape")


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="outbox.max_items"):
        OutboxConfig(max_items=0).validate()
    with pytest.raises(ValueError, match="outbox.vehicle"):
        OutboxConfig(vehicle="a/b").validate()
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['max_byte'\]"):
        OutboxConfig.from_dict({"max_byte": 1})


def test_ttl_expires_items(tmp_path):
    with Outbox(cfg(tmp_path, ttl_s=0.2)) as box:
        old = box.enqueue(fake_jpeg(10), priority=5).id
        keep = box.enqueue(fake_jpeg(10), priority=1, ttl_s=60).id
        time.sleep(0.3)
        assert box.next_ready().id == keep  # an expired item is never offered
        assert box.expire() == [old]
        assert [i.id for i in box.list()] == [keep]
        assert box.stats().counters["expired"] == 1


def test_ack_and_failure_bookkeeping(tmp_path):
    with Outbox(cfg(tmp_path)) as box:
        a = box.enqueue(fake_jpeg(10), priority=2).id
        b = box.enqueue(fake_jpeg(10), priority=1).id
        assert box.mark_failed(a, "no ack", time.time() + 60) == 1
        assert box.next_ready().id == b  # a is backing off
        assert box.get(a).last_error == "no ack"
        assert box.ack([a, "unknown-id"]) == 1
        assert not (box.items_dir / f"{a}.mnkf").exists()
        assert box.stats().counters["acked"] == 1


def test_recovery_reindexes_valid_orphans_quarantines_garbage_drops_rows_without_files(tmp_path):
    c = cfg(tmp_path)
    with Outbox(c) as box:
        keep = box.enqueue(fake_jpeg(100), priority=1).id
        gone = box.enqueue(fake_jpeg(100), priority=1).id
        items = box.items_dir
    # A finished write whose commit never happened: a valid envelope, so it is indexed, not deleted.
    orphan = env_mod.encode(env_mod.Envelope(id="0123orphan", vehicle="uav1", created=time.time(), priority=2.0,
                                             payload=fake_jpeg(50)))
    (items / "0123orphan.mnkf").write_bytes(orphan)
    (items / ".half.mnkf.999999999.tmp").write_bytes(b"\xff\xd8partial")
    (items / "0456garbage.mnkf").write_bytes(b"written by something else")
    os.unlink(items / f"{gone}.mnkf")  # deleted by hand
    with Outbox(c) as box:
        assert box.recovered["tmp_removed"] == 1
        assert box.recovered["reindexed"] == 1 and box.recovered["quarantined"] == 1
        assert box.recovered["rows_without_file"] == 1
        assert [i.id for i in box.list()] == ["0123orphan", keep]
        assert sorted(os.listdir(items)) == sorted([f"{keep}.mnkf", "0123orphan.mnkf"])
        assert [n.split(".")[0] for n in os.listdir(tmp_path / "box" / "quarantine")] == ["0456garbage"]
        counters = box.stats().counters
        assert counters["lost_missing_file"] == 1 and counters["reindexed"] == 1 and counters["quarantined"] == 1
        assert box.integrity_check() == "ok"


def test_second_process_does_not_run_recovery(tmp_path):
    c = cfg(tmp_path)
    with Outbox(c) as owner:
        assert owner.owner
        (owner.items_dir / ".in-progress.mnkf.tmp").write_bytes(b"being written by the owner")
        with Outbox(c) as other:  # flock is per open file description, so this acts like another process
            assert not other.owner and other.recovered == {}
        assert (owner.items_dir / ".in-progress.mnkf.tmp").exists()


def test_corrupt_index_is_a_clear_error_and_recover_rebuilds_it(tmp_path, capsys):
    c = cfg(tmp_path)
    sums = {}
    with Outbox(c) as box:
        for i in range(5):
            p = fake_jpeg(1000, i)
            sums[box.enqueue(p, {"i": i}, priority=i).id] = hashlib.sha256(p).hexdigest()
    db = tmp_path / "box" / "outbox.db"
    for suffix in ("-wal", "-shm"):
        if os.path.exists(f"{db}{suffix}"):
            os.unlink(f"{db}{suffix}")
    db.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(OutboxCorrupt, match=r"edge-queue --out \S+ recover") as e:
        Outbox(c)
    assert "\n" not in str(e.value)
    hint = str(e.value).split("rebuild the index with: edge-queue ")[1].split()  # the command it names
    # The CLI says the same in one line and exits non-zero...
    assert queue_main(["--root", c.root, "stats"]) == 3
    err = capsys.readouterr().err
    assert "unreadable" in err and err.count("\n") == 1
    # ...and its recovery path rebuilds the index from the item files, keeping the old one aside.
    assert queue_main(hint) == 0  # the command the message names works as printed
    out = capsys.readouterr().out
    assert "rebuilt index holds 5 item(s)" in out
    assert any(n.startswith("outbox.db.corrupt-") for n in os.listdir(tmp_path / "box"))
    with Outbox(c) as box:
        items = box.list()
        assert [i.meta["i"] for i in items] == [4, 3, 2, 1, 0]
        for i in items:
            assert hashlib.sha256(env_mod.decode(box.read(i.id)).payload).hexdigest() == sums[i.id]


def test_lost_index_is_rebuilt_not_treated_as_orphans(tmp_path):
    c = cfg(tmp_path)
    with Outbox(c) as box:
        ids = {box.enqueue(fake_jpeg(100), priority=1).id for _ in range(3)}
    for n in os.listdir(tmp_path / "box"):
        if n.startswith("outbox.db"):
            os.unlink(tmp_path / "box" / n)
    with Outbox(c) as box:
        assert box.recovered["reindexed"] == 3 and {i.id for i in box.list()} == ids


def test_garbage_item_file_goes_to_quarantine_on_rebuild(tmp_path):
    c = cfg(tmp_path)
    with Outbox(c) as box:
        good = box.enqueue(fake_jpeg(100), priority=1).id
        bad = box.enqueue(fake_jpeg(100), priority=1).id
    p = tmp_path / "box" / "items" / f"{bad}.mnkf"
    blob = bytearray(p.read_bytes())
    blob[-1] ^= 0xFF  # flip a payload byte: the SHA-256 no longer matches
    p.write_bytes(bytes(blob))
    (tmp_path / "box" / "outbox.db").write_bytes(b"garbage")
    box, _ = Outbox.rebuild(c)
    with box:
        assert [i.id for i in box.list()] == [good]
        assert len(os.listdir(tmp_path / "box" / "quarantine")) == 1


def test_integrity_after_many_operations(tmp_path):
    with Outbox(cfg(tmp_path, max_items=20)) as box:
        rng = np.random.default_rng(3)
        for _ in range(100):
            box.enqueue(fake_jpeg(int(rng.integers(10, 2000))), priority=float(rng.integers(0, 4)))
            if rng.random() < 0.3 and box.list(1):
                box.ack([box.list(1)[0].id])
        assert box.integrity_check() == "ok"
        db = sqlite3.connect(box.db_path)
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert {f[:-5] for f in os.listdir(box.items_dir)} == {i.id for i in box.list()}
