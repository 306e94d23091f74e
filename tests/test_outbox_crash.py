"""Crash consistency: kill -9 the writer at random points, 50 times, on one outbox.

No enqueue that returned is lost, no acked item comes back, no partial file is ever visible, and
no complete item file is thrown away by the recovery pass (docs/reliability.md).
"""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time

import pytest

from edge.outbox import Outbox, OutboxConfig
from edge.outbox import envelope as env_mod

from helpers import REPO

CYCLES = int(os.environ.get("OUTBOX_KILL_CYCLES", "50"))  # raise it for a soak run


@pytest.mark.slow
def test_kill9_never_loses_an_acknowledged_item_or_shows_a_partial_file(tmp_path):
    root = tmp_path / "box"
    expected: dict[str, str] = {}  # id -> payload sha256, for every enqueue that returned
    rnd = random.Random(1234)
    tmp_seen = 0
    removed_seen = 0  # the outbox's evicted + acked counters at the last check
    done: set[str] = set()  # ids whose ack() returned: they must never come back
    for cycle in range(CYCLES):
        errlog = tmp_path / "writer.err"
        with open(errlog, "wb") as err:
            proc = subprocess.Popen(
                [sys.executable, str(REPO / "tests" / "helpers.py"), "writer", str(root), str(cycle)],
                stdout=subprocess.PIPE, stderr=err, cwd=REPO,
            )
        first = proc.stdout.readline()
        assert first == b"READY\n", (first, errlog.read_bytes()[-2000:])
        time.sleep(rnd.uniform(0.0, 0.15))
        os.kill(proc.pid, signal.SIGKILL)
        # Read through the same buffered file as readline() did: lines it buffered must not be lost.
        out = proc.stdout.read()
        proc.wait()
        reported = 0
        for line in out.split(b"\n"):
            parts = line.decode().split()
            if len(parts) >= 3 and parts[0] == "ACK" and len(parts[2]) == 64:  # complete lines only
                expected[parts[1]] = parts[2]
                for evicted in parts[3:]:
                    expected.pop(evicted, None)
                    reported += 1
            elif len(parts) == 2 and parts[0] == "DONE" and len(parts[1]) == 32:
                expected.pop(parts[1], None)
                done.add(parts[1])
                reported += 1

        items_dir = root / "items"
        names = os.listdir(items_dir)
        tmp_seen += any(n.endswith(".tmp") for n in names)
        # Before any recovery: every visible item file is complete (the rename is atomic).
        visible = set()
        for n in names:
            if n.endswith(".mnkf"):
                visible.add(env_mod.decode((items_dir / n).read_bytes()).id)

        with Outbox(OutboxConfig(root=str(root), max_items=40, max_bytes=64 << 20, min_free_bytes=0)) as box:
            assert box.owner
            assert box.integrity_check() == "ok"
            stored = {i.id: i for i in box.list()}
            # A kill after a commit but before the call returned may have removed an item (an enqueue
            # evicts at most one at 40 items; an ack removes one) without the writer reporting it; the
            # counters, committed in the same transaction, say exactly how many such there are.
            # Files of writes the kill cut short are indexed again, and the caps may then evict one.
            c = box.stats().counters
            at_start = box.recovered.get("evicted", 0)
            removed_now = c["evicted"] + c["acked"]
            unreported = removed_now - removed_seen - reported - at_start
            removed_seen = removed_now
            assert not done & set(stored), f"cycle {cycle}: an acked item came back"
            missing = set(expected) - set(stored)
            assert 0 <= unreported <= 1 and len(missing) <= unreported + at_start, (
                f"cycle {cycle}: acknowledged items lost: {sorted(missing)[:5]} ({unreported} unreported evictions)")
            # No finished write is thrown away (even one whose enqueue the kill cut short): every
            # complete item file is still there unless an ack or the eviction policy removed it.
            thrown_away = visible - set(stored) - done
            assert len(thrown_away) <= unreported + at_start, (
                f"cycle {cycle}: complete item files deleted by recovery: {sorted(thrown_away)[:5]}")
            for m in missing:
                del expected[m]
            for item_id, sha in expected.items():
                env = env_mod.decode(box.read(item_id))
                assert hashlib.sha256(env.payload).hexdigest() == sha
            files = {n[:-5] for n in os.listdir(items_dir)}
            assert files == set(stored), f"cycle {cycle}: files and index disagree after recovery"
            assert box.stats().items <= 40
    assert len(expected) > 0
    print(f"kill -9 cycles: {CYCLES}, items checked at the end: {len(expected)}, acks checked: {len(done)},"
          f" cycles killed mid-write: {tmp_seen}")
