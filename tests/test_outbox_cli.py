"""edge-queue ls | stats | drain | purge, as a person would run them."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

import pytest

from edge.outbox import Outbox, OutboxConfig
from edge.outbox.cli import main

from helpers import REPO, Ground, free_port, ground_db, jpeg


def make_box(root, n=4):
    with Outbox(OutboxConfig(root=str(root), vehicle="uav1", min_free_bytes=0)) as box:
        rng = np.random.default_rng(0)
        return [box.enqueue(jpeg(rng, 64, 48), {"score": s}).id for s in np.linspace(0.1, 0.9, n)]


def test_ls_and_stats(tmp_path, capsys):
    ids = make_box(tmp_path / "box")
    assert main(["--root", str(tmp_path / "box"), "ls"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:3] == ["#", "id", "priority"]
    assert [line.split()[1] for line in out[1:]] == ids[::-1]  # send order: highest score first
    assert main(["--root", str(tmp_path / "box"), "stats", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["items"] == 4 and s["counters"]["enqueued"] == 4 and s["top_priority"] == 0.9


def test_purge_needs_an_explicit_choice(tmp_path, capsys):
    ids = make_box(tmp_path / "box")
    root = str(tmp_path / "box")
    assert main(["--root", root, "purge"]) == 2
    assert "say what to delete" in capsys.readouterr().err
    assert main(["--root", root, "purge", "--below", "0.5"]) == 0
    assert "purged 2 item(s)" in capsys.readouterr().out
    assert main(["--root", root, "purge", "--id", ids[-1]]) == 0
    assert main(["--root", root, "purge", "--all"]) == 0
    assert "purged 1 item(s)" in capsys.readouterr().out.splitlines()[-1]
    with Outbox(OutboxConfig(root=root, min_free_bytes=0)) as box:
        assert box.stats().items == 0 and box.stats().counters["purged"] == 4


@pytest.mark.slow
def test_drain_over_http_as_a_subprocess(tmp_path):
    ids = make_box(tmp_path / "box")
    ground = Ground(tmp_path / "ground", http_port=free_port()).start()
    try:
        r = subprocess.run([sys.executable, "-m", "edge.outbox.cli", "--root", str(tmp_path / "box"), "drain",
                            "--http", ground.url, "--rate", "500000", "--timeout", "20"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    finally:
        ground.stop()
    assert r.returncode == 0, r.stderr
    assert "sent 4" in r.stdout and "acked 4, 0 left" in r.stdout
    got = {row[0] for row in ground_db(tmp_path / "ground").execute("SELECT id FROM keyframes")}
    assert got == set(ids)


def test_drain_to_a_dead_receiver_times_out_and_keeps_items(tmp_path, capsys):
    make_box(tmp_path / "box")
    root = str(tmp_path / "box")
    rc = main(["--root", root, "drain", "--http", f"http://127.0.0.1:{free_port()}/v1/keyframes", "--timeout", "1"])
    assert rc == 1
    out = capsys.readouterr().out
    assert "4 left" in out and "unreachable" in out


def test_config_file_and_bad_values(tmp_path, capsys):
    make_box(tmp_path / "box")
    conf = tmp_path / "edge.toml"
    conf.write_text(f'[outbox]\nroot = "{tmp_path / "box"}"\nvehicle = "uav1"\n'
                    f'[uplink]\ntransport = "spool"\nrate_bytes_s = 1000000\n'
                    f'[spool]\ndirectory = "{tmp_path / "spool"}"\n')
    assert main(["--config", str(conf), "drain", "--timeout", "10"]) == 0
    assert len(list((tmp_path / "spool").glob("*.json"))) == 4
    conf.write_text('[uplink]\nrate_bytes_s = -1\n')
    assert main(["--config", str(conf), "--root", str(tmp_path / "box"), "drain", "--spool", str(tmp_path)]) == 2
    assert "uplink.rate_bytes_s" in capsys.readouterr().err
    assert main(["--config", str(tmp_path / "missing.toml"), "stats"]) == 2
    assert "no such config file" in capsys.readouterr().err


@pytest.mark.parametrize("rate", ["nan", "inf", "-5", "0"])
def test_drain_refuses_a_rate_that_would_switch_the_budget_off(tmp_path, capsys, rate):
    make_box(tmp_path / "box")
    rc = main(["--root", str(tmp_path / "box"), "drain", "--spool", str(tmp_path / "spool"), "--rate", rate])
    err = capsys.readouterr().err
    assert rc == 2 and "uplink.rate_bytes_s: must be a finite number > 0" in err and err.count("\n") == 1, err
    assert not (tmp_path / "spool").exists() or not os.listdir(tmp_path / "spool")
