"""Disk full, on a real size-capped filesystem (a 4 MiB tmpfs mount; needs root)."""

from __future__ import annotations

import os
import subprocess

import pytest

from edge.outbox import Outbox, OutboxConfig, OutboxDiskFull
from edge.outbox import envelope as env_mod

from helpers import fill_disk, small_tmpfs


@pytest.fixture
def small_fs(tmp_path):
    with small_tmpfs(tmp_path, "4m") as mnt:
        yield mnt


def payload(n: int, tag: int) -> bytes:
    return b"\xff\xd8" + os.urandom(n - 2 - 1) + bytes([tag % 256])


def intact(box: Outbox) -> None:
    assert box.integrity_check() == "ok"
    names = os.listdir(box.items_dir)
    assert not [n for n in names if n.endswith(".tmp")]
    assert {n[:-5] for n in names} == {i.id for i in box.list()}
    for i in box.list():
        env_mod.decode(box.read(i.id))


def test_disk_guard_evicts_lowest_priority_to_keep_free_space(small_fs):
    box = Outbox(OutboxConfig(root=str(small_fs / "box"), min_free_bytes=1 << 20, max_bytes=1 << 30))
    prio_of = {}
    for i in range(60):  # ~6 MB into a 4 MiB filesystem that must keep 1 MiB free
        p = float(i % 5)
        r = box.enqueue(payload(100_000, i), {"i": i}, priority=p)
        if r.stored:
            prio_of[r.id] = p
        for victim in r.evicted:
            assert prio_of.pop(victim) <= p  # never a higher scorer than the newcomer
        st = os.statvfs(small_fs)
        assert st.f_bavail * st.f_frsize >= (1 << 20) - 200_000  # guard holds (index pages aside)
    s = box.stats()
    assert s.counters["evicted"] > 0 and s.counters["rejected"] > 0
    assert {i.id for i in box.list()} == set(prio_of)
    # The best items survived: every priority-4 item enqueued recently is still there.
    assert sum(1 for p in prio_of.values() if p == 4.0) >= 5
    intact(box)
    box.close()


def test_full_disk_clear_error_no_corruption_then_recovers(small_fs, monkeypatch):
    box = Outbox(OutboxConfig(root=str(small_fs / "box"), min_free_bytes=0))
    kept = [box.enqueue(payload(50_000, i), {"i": i}, priority=5.0).id for i in range(10)]
    filler = small_fs / "filler"
    fill_disk(filler)

    # Eviction as specified: a lower-priority newcomer is refused with a reason, nothing evicted ...
    r = box.enqueue(payload(50_000, 99), priority=1.0)
    assert not r.stored and "bytes free" in r.reason
    # ... a higher-priority one evicts the lowest (oldest among equals) to make room.
    r = box.enqueue(payload(50_000, 98), priority=9.0)
    assert r.stored and r.evicted and r.evicted[0] == kept[0]
    intact(box)

    # The hard case: free space is misjudged (another writer raced us) and the write itself hits ENOSPC.
    monkeypatch.setattr(Outbox, "_free_bytes", lambda self: 1 << 40)
    before = {i.id for i in box.list()}
    with pytest.raises(OutboxDiskFull) as e:
        box.enqueue(payload(600_000, 97), priority=9.0)
    assert "disk full" in str(e.value) and "\n" not in str(e.value)
    assert {i.id for i in box.list()} == before
    intact(box)
    box.close()

    # Space comes back: a fresh open recovers cleanly and enqueue works again.
    os.unlink(filler)
    monkeypatch.undo()
    with Outbox(OutboxConfig(root=str(small_fs / "box"), min_free_bytes=0)) as box:
        assert {i.id for i in box.list()} == before
        assert box.enqueue(payload(200_000, 96), priority=1.0).stored
        intact(box)


def test_read_only_filesystem_is_a_clear_error_not_corruption(small_fs):
    from edge.outbox import OutboxCorrupt, OutboxError

    cfg = OutboxConfig(root=str(small_fs / "box"), min_free_bytes=0)
    with Outbox(cfg) as box:
        box.enqueue(payload(1000, 1), priority=1.0)
    subprocess.run(["mount", "-o", "remount,ro", str(small_fs)], check=True)
    try:
        with pytest.raises(OutboxError) as e:
            Outbox(cfg)
        assert not isinstance(e.value, OutboxCorrupt)
        assert "Read-only file system" in str(e.value) and "\n" not in str(e.value)
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(small_fs)], check=True)
    with Outbox(cfg) as box:
        assert box.stats().items == 1
