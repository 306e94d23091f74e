"""The outbox never deletes a stored item except by ack, TTL, eviction or purge (issue 19).

Each test is one row of docs/reliability.md: an index that is empty, stale (an older copy
restored), foreign or lost to a crash, a deletion cut short by a crash, `edge-queue recover`
killed half-way, a full disk, and the read-only commands.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from edge.outbox import Outbox, OutboxConfig
from edge.outbox import envelope as env_mod

from helpers import REPO, fill_disk, small_tmpfs


def cfg(root, **kw) -> OutboxConfig:
    kw.setdefault("min_free_bytes", 0)
    return OutboxConfig(root=str(root), vehicle="uav1", **kw)


def jpeg_bytes(n: int, tag: int) -> bytes:
    return b"\xff\xd8" + hashlib.sha256(bytes([tag % 256, tag // 256])).digest() * (n // 32)


def fill(root, n: int, size: int = 2000) -> dict[str, str]:
    """n items; -> id: payload sha256."""
    out = {}
    with Outbox(cfg(root)) as box:
        for i in range(n):
            p = jpeg_bytes(size, i)
            out[box.enqueue(p, {"i": i}, priority=float(i % 3)).id] = hashlib.sha256(p).hexdigest()
    return out


def queue(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge.outbox.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def drop_index(root) -> None:
    """Delete outbox.db and its -wal/-shm, as a lost index (or a person) would leave it."""
    for n in os.listdir(root):
        if n.startswith("outbox.db"):
            os.unlink(root / n)


def item_files(root) -> set[str]:
    return {n[:-5] for n in os.listdir(root / "items") if n.endswith(".mnkf")}


def assert_all_there(root, sums: dict[str, str]) -> None:
    with Outbox(cfg(root)) as box:
        assert {i.id for i in box.list()} == set(sums)
        for item_id, sha in sums.items():
            assert hashlib.sha256(env_mod.decode(box.read(item_id)).payload).hexdigest() == sha
        assert box.integrity_check() == "ok"


@pytest.mark.slow
def test_empty_index_then_stats_deletes_nothing_and_the_owner_reindexes(tmp_path):
    root = tmp_path / "box"
    sums = fill(root, 5)
    drop_index(root)
    (root / "outbox.db").write_bytes(b"")  # `: > outbox.db`
    r = queue("--root", str(root), "stats")
    assert r.returncode == 0, r.stderr
    assert "5 item file(s) not in the index" in r.stderr and r.stderr.count("\n") == 1
    assert item_files(root) == set(sums)  # a read-only command touched nothing
    assert_all_there(root, sums)  # the owner (the daemon, at start) indexes the files again


def test_an_older_index_restored_over_a_newer_one_loses_no_newer_item(tmp_path):
    root = tmp_path / "box"
    old_sums = fill(root, 3)
    shutil.copy(root / "outbox.db", tmp_path / "outbox.db.backup")  # closed: the WAL is checkpointed
    with Outbox(cfg(root)) as box:
        acked = next(iter(old_sums))
        assert box.ack([acked]) == 1
        new = {}
        for i in range(4):
            p = jpeg_bytes(3000, 100 + i)
            new[box.enqueue(p, priority=9.0).id] = hashlib.sha256(p).hexdigest()
    for suffix in ("-wal", "-shm"):
        if os.path.exists(f"{root / 'outbox.db'}{suffix}"):
            os.unlink(f"{root / 'outbox.db'}{suffix}")
    shutil.copy(tmp_path / "outbox.db.backup", root / "outbox.db")
    expect = {k: v for k, v in old_sums.items() if k != acked} | new
    assert_all_there(root, expect)  # the acked item stays gone; every newer item is back in the index
    with Outbox(cfg(root)) as box:
        assert box.stats().counters["reindexed"] == 4 and box.stats().counters["lost_missing_file"] == 1


def test_a_foreign_index_is_set_aside_untouched_and_the_files_indexed(tmp_path):
    root = tmp_path / "box"
    sums = fill(root, 4)
    drop_index(root)
    other = sqlite3.connect(root / "outbox.db")  # e.g. the ground's ground.db copied here by mistake
    other.execute("CREATE TABLE keyframes(id TEXT PRIMARY KEY)")
    other.execute("INSERT INTO keyframes VALUES('x')")
    other.commit()
    other.close()
    before = (root / "outbox.db").read_bytes()
    assert_all_there(root, sums)
    kept = [n for n in os.listdir(root) if n.startswith("outbox.db.foreign-")]
    assert len(kept) == 1 and (root / kept[0]).read_bytes() == before


def test_a_deletion_cut_short_by_a_crash_is_finished_not_undone(tmp_path, monkeypatch):
    root = tmp_path / "box"
    sums = fill(root, 3)
    acked = sorted(sums)[0]
    box = Outbox(cfg(root))
    # The process dies right after the ack's commit, before it unlinks the file.
    monkeypatch.setattr(Outbox, "_unlink_items", lambda self, ids: None)
    assert box.ack([acked]) == 1
    box.close()
    monkeypatch.undo()
    assert acked in item_files(root)
    with Outbox(cfg(root)) as box:
        assert acked not in {i.id for i in box.list()} and acked not in item_files(root)
        assert {i.id for i in box.list()} == set(sums) - {acked}
        assert box.stats().counters["acked"] == 1 and box.recovered["deletions_finished"] == 1


@pytest.mark.slow
def test_recover_killed_half_way_loses_nothing(tmp_path):
    root = tmp_path / "box"
    sums = fill(root, 1500, size=20_000)
    (root / "outbox.db").write_bytes(b"this is not sqlite" * 100)
    for suffix in ("-wal", "-shm"):
        if os.path.exists(f"{root / 'outbox.db'}{suffix}"):
            os.unlink(f"{root / 'outbox.db'}{suffix}")
    killed_mid_build = 0
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-m", "edge.outbox.cli", "--root", str(root), "recover"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 60
        while time.monotonic() < end and proc.poll() is None:
            names = os.listdir(root)
            if any(n.startswith(("outbox.db.rebuild", "outbox.db.corrupt-")) for n in names):
                break  # the rebuild has begun
            time.sleep(0.002)
        time.sleep(0.05)
        if proc.poll() is None:
            killed_mid_build += 1
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert item_files(root) == set(sums)
    assert killed_mid_build > 0
    from edge.outbox import OutboxCorrupt

    try:  # the daemon starting now finds the old (corrupt) index, or a complete one, never a half-built one
        with Outbox(cfg(root)) as box:
            listed = {i.id for i in box.list()}
    except OutboxCorrupt:
        listed = None
    assert listed in (None, set(sums)) and item_files(root) == set(sums)
    r = queue("--root", str(root), "recover")
    assert r.returncode == 0, r.stderr
    assert_all_there(root, sums)


def test_read_only_commands_create_nothing(tmp_path, capsys):
    from edge.outbox.cli import main

    typo = tmp_path / "typo"
    for cmd in ("stats", "ls", "purge", "drain", "recover"):
        assert main(["--root", str(typo), cmd]) == 2
        err = capsys.readouterr().err
        assert "no outbox at" in err and err.count("\n") == 1
    assert not typo.exists()
    root = tmp_path / "box"
    fill(root, 2)
    before = sorted(os.listdir(root)), sorted(os.listdir(root / "items"))
    stat_before = (root / "outbox.db").stat()
    for cmd in (["stats"], ["stats", "--json"], ["ls"]):
        assert main(["--root", str(root), *cmd]) == 0
    assert (sorted(os.listdir(root)), sorted(os.listdir(root / "items"))) == before
    after = (root / "outbox.db").stat()
    assert (after.st_mtime_ns, after.st_size) == (stat_before.st_mtime_ns, stat_before.st_size)


@pytest.mark.slow
def test_full_disk_is_reported_as_full_and_recover_changes_nothing(tmp_path):
    with small_tmpfs(tmp_path, "4m") as mnt:
        root = mnt / "box"
        sums = fill(root, 15, size=30_000)
        filler = mnt / "filler"
        fill_disk(filler)
        index_before = (root / "outbox.db").read_bytes()
        r = queue("--root", str(root), "stats")  # read-only: works on a full disk
        assert r.returncode == 0 and "outbox 15/" in r.stdout, r.stderr
        r = queue("--root", str(root), "recover")
        assert r.returncode == 3, r.stderr  # a runtime failure (docs/cli.md), not bad input
        assert "disk full" in r.stderr and "nothing was changed" in r.stderr and r.stderr.count("\n") == 1
        assert (root / "outbox.db").read_bytes() == index_before
        assert not [n for n in os.listdir(root) if n.startswith("outbox.db.")]
        # The daemon's open says "disk full" with advice that is safe to follow, not "run recover".
        from edge.outbox import OutboxDiskFull

        with pytest.raises(OutboxDiskFull) as e:
            with Outbox(cfg(root)) as box:
                # Opening can succeed when SQLite needs no new page; writing cannot.
                box.enqueue(jpeg_bytes(30_000, 999), priority=9.0)
        assert "recover" not in str(e.value).replace("do not run edge-queue recover", "")
        assert item_files(root) == set(sums)
        os.unlink(filler)
        r = queue("--root", str(root), "stats")
        assert r.returncode == 0 and "outbox 15/" in r.stdout and not r.stderr, r.stderr
        assert_all_there(root, sums)


@pytest.mark.slow
def test_kill9_of_the_uplink_mid_drain_loses_nothing_and_stores_each_item_once(tmp_path):
    from helpers import Ground, free_port, ground_db, wait_for

    root = tmp_path / "box"
    sums = fill(root, 10, size=20_000)
    ground = Ground(tmp_path / "ground", http_port=free_port()).start()

    def on_ground() -> list[str]:
        with ground_db(tmp_path / "ground") as db:
            return [r[0] for r in db.execute("SELECT id FROM keyframes")]

    try:
        proc = subprocess.Popen([sys.executable, "-m", "edge.outbox.cli", "--root", str(root), "drain", "--http",
                                 ground.url, "--rate", "20000", "--burst", "20000"], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for(lambda: len(on_ground()) >= 2, 30, "the first items on the ground")
        proc.send_signal(signal.SIGKILL)  # mid-drain: an item on the wire, acks not yet recorded
        proc.wait()
        got = set(on_ground())
        assert 0 < len(got) < 10
        # A kill between an ack's commit and its file's unlink leaves that file behind with an
        # "acked" tombstone (edge/outbox/index.py); the next writable open finishes the unlink.
        with Outbox(cfg(root), readonly=True) as box, \
                contextlib.closing(sqlite3.connect(f"file:{box.db_path}?mode=ro", uri=True)) as db:
            left = {i.id for i in box.list()}
            acked_tombstones = {r[0] for r in db.execute("SELECT id FROM removed WHERE reason='acked'")}
        files = item_files(root)
        assert left | got == set(sums)  # an acked item may be left: never lost
        assert left <= files and files - left <= got & acked_tombstones
        r = queue("--root", str(root), "drain", "--http", ground.url, "--rate", "500000", "--timeout", "30")
        assert r.returncode == 0, r.stdout + r.stderr
        assert sorted(on_ground()) == sorted(sums) and not item_files(root)
    finally:
        ground.stop()
