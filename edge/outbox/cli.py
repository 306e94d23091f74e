"""edge-queue: look at and manage the outbox by hand (ls | stats | drain | purge | recover).

``ls`` and ``stats`` only read (no lock, no recovery pass, nothing created; a disagreement between
files and index is reported, not fixed). Exit codes (docs/cli.md): 0 ok, 1 drain timed out, 2 bad
input or no outbox there, 3 a runtime failure: a corrupt index (run ``recover``) or a full disk (free
space; the data is intact), the line says which.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from .. import cli
from ..tomlfile import read_toml
from .queue import Outbox
from .records import OutboxConfig, OutboxCorrupt, OutboxDiskFull, OutboxError
from .transports import TRANSPORTS, make_transport
from .uplink import Uplink, UplinkConfig

DEFAULT_ROOT = OutboxConfig.root


def _load_config(path: str | None) -> dict[str, Any]:
    if not path:
        return {}
    return read_toml(path)


def _outbox_config(a: argparse.Namespace, conf: dict[str, Any]) -> OutboxConfig:
    section = dict(conf.get("outbox", {}))
    if a.out:
        section["root"] = a.out
    section.setdefault("root", DEFAULT_ROOT)
    return OutboxConfig.from_dict(section)


def _age(t: float | None) -> str:
    if t is None:
        return "-"
    s = max(0.0, time.time() - t)
    return f"{s:.0f}s" if s < 120 else f"{s / 60:.0f}m" if s < 7200 else f"{s / 3600:.1f}h"


def cmd_ls(box: Outbox, a: argparse.Namespace, conf: dict[str, Any]) -> int:
    items = box.list(a.limit)
    if a.json:
        print(json.dumps([asdict(i) for i in items], indent=1))
        return 0
    print(f"{'#':>4} {'id':32} {'priority':>9} {'age':>6} {'bytes':>9} {'tries':>5}  last error")
    for n, i in enumerate(items, 1):
        print(f"{n:>4} {i.id:32} {i.priority:>9.4g} {_age(i.created):>6} {i.nbytes:>9} {i.attempts:>5}"
              f"  {i.last_error or ''}")
    return 0


def cmd_stats(box: Outbox, a: argparse.Namespace, conf: dict[str, Any]) -> int:
    s = box.stats()
    if a.json:
        print(json.dumps(asdict(s), indent=1))
        return 0
    print(s.line())
    print(f"oldest {_age(s.oldest_created)}  top priority {s.top_priority}")
    print("totals " + " ".join(f"{k}={v}" for k, v in s.counters.items()))
    return 0


def cmd_drain(box: Outbox, a: argparse.Namespace, conf: dict[str, Any]) -> int:
    kinds = [k for k in TRANSPORTS if getattr(a, k)]
    if len(kinds) > 1:
        raise ValueError("drain: give one of --mqtt, --http, --spool")
    if kinds:
        kind = kinds[0]
        settings = dict(conf.get(kind, {}))
        value = getattr(a, kind)
        if kind == "mqtt":
            host, _, port = value.rpartition(":")
            if not port.isdigit():
                raise ValueError(f"drain: --mqtt must be HOST:PORT, got {value!r}")
            settings.update(host=host or "127.0.0.1", port=int(port))
        elif kind == "http":
            settings["url"] = value
        else:
            settings["directory"] = value
    else:
        kind = conf.get("uplink", {}).get("transport")
        if kind is None:
            raise ValueError("drain: give --mqtt HOST:PORT, --http URL or --spool DIR (or uplink.transport in --config)")
        settings = dict(conf.get(kind, {}))
    up_section = {k: v for k, v in conf.get("uplink", {}).items() if k != "transport"}
    if a.rate is not None:
        up_section["rate_bytes_s"] = a.rate
    if a.burst is not None:
        up_section["burst_bytes"] = a.burst
    transport = make_transport(kind, settings)
    uplink = Uplink(box, transport, UplinkConfig.from_dict(up_section))
    before = box.stats().items
    if a.verbosity >= 0:
        print(f"edge-queue: draining {before} item(s) via {transport.describe()}"
              f" at {uplink.config.rate_bytes_s:g} B/s (timeout {a.timeout:g} s)", file=sys.stderr, flush=True)
    try:
        done = uplink.drain(a.timeout)
    finally:
        s = uplink.stats
        uplink.stop()
    left = box.stats().items
    if a.json:
        print(json.dumps({"sent": s.sent_items, "sent_bytes": s.sent_bytes, "acked": s.acked, "left": left,
                          "done": done, "last_error": s.last_error}))
    else:
        print(f"edge-queue: sent {s.sent_items} ({s.sent_bytes} bytes), acked {s.acked},"
              f" {left} left" + (f"; last error: {s.last_error}" if s.last_error and not done else ""))
    return 0 if done else 1


def cmd_purge(box: Outbox, a: argparse.Namespace, conf: dict[str, Any]) -> int:
    if not (a.all or a.id or a.below is not None):
        raise ValueError("purge: say what to delete: --all, --id ID [ID ...] or --below PRIORITY")
    if a.all:
        n = box.purge()
    elif a.id:
        n = box.purge(ids=a.id)
    else:
        n = box.purge(below_priority=a.below)
    print(json.dumps({"purged": n}) if a.json else f"edge-queue: purged {n} item(s)")
    return 0


def build_parser() -> cli.Parser:
    p = cli.make_parser("edge-queue", "Inspect and manage the keyframe outbox (the daemon's durable outbound queue).")
    cli.add_out(p, f"the outbox folder (default: outbox.root from --config, else {DEFAULT_ROOT})")
    cli.add_alias(p, "--root", dest="out")  # the spelling before -o/--out
    cli.add_config(p, "TOML file with [outbox], [uplink], [mqtt], [http], [spool] sections (the daemon's config)")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND", parser_class=cli.Parser)
    s = sub.add_parser("ls", help="list items in send order", description="List the queued items, best first.")
    s.add_argument("--limit", type=int, default=None, help="at most this many items (default: all)")
    cli.add_json(s, "the items")
    s = sub.add_parser("stats", help="counts, bytes, totals", description="Counts, bytes and lifetime totals.")
    cli.add_json(s, "the statistics")
    s = sub.add_parser("drain", help="send everything now through one transport, then exit",
                       description="Send every item now, then exit: 0 all acked, 1 the timeout came first.")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--mqtt", metavar="HOST:PORT", help="to this MQTT broker")
    g.add_argument("--http", metavar="URL", help="to this edge-ground HTTP receiver")
    g.add_argument("--spool", metavar="DIR", help="into this folder (a sneakernet or a mounted share)")
    s.add_argument("--rate", type=float, help="budget in bytes/s (default: uplink.rate_bytes_s)")
    s.add_argument("--burst", type=int, help="burst in bytes (default: uplink.burst_bytes)")
    s.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds (exit 1)")
    cli.add_json(s, "what was sent")
    s = sub.add_parser("purge", help="delete items unsent", description="Delete items without sending them.")
    s.add_argument("--all", action="store_true", help="every item")
    s.add_argument("--id", nargs="+", help="these item ids")
    s.add_argument("--below", type=float, metavar="PRIORITY", help="items whose priority is below PRIORITY")
    cli.add_json(s, "how many were deleted")
    s = sub.add_parser("recover", help="rebuild a corrupt index from the item files (the old index is kept aside;"
                                       " refused while the daemon runs)",
                       description="Rebuild a corrupt index from the item files; the old index is kept aside.")
    cli.add_json(s, "what was rebuilt")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbosity > 0 else logging.WARNING, format="edge-queue: %(message)s")
    return cli.run_command("edge-queue", lambda: _run(a))


def _run(a: argparse.Namespace) -> int:
    try:
        conf = _load_config(a.config)
        cfg = _outbox_config(a, conf)
        if not Path(cfg.root, "items").is_dir():
            # Every command works on an outbox that exists: a mistyped --root must not create one.
            raise OutboxError(f"outbox: no outbox at {cfg.root} (no items/ directory); check -o/--out or"
                              " outbox.root in --config")
        if a.cmd == "recover":
            box, kept = Outbox.rebuild(cfg)
            with box:
                s = box.stats()
                where = f"old index kept as {kept}" if kept else "there was no old index"
                if a.json:
                    print(json.dumps({"old_index": str(kept) if kept else None, "items": s.items, "bytes": s.bytes,
                                      "recovery": str(box.recovered)}))
                else:
                    print(f"edge-queue: {where}; rebuilt index holds {s.items} item(s)"
                          f" ({s.bytes} bytes); recovery: {box.recovered}")
            return 0
        if a.cmd in ("ls", "stats"):  # read-only: nothing is created, locked or changed
            with Outbox(cfg, readonly=True) as box:
                rc = {"ls": cmd_ls, "stats": cmd_stats}[a.cmd](box, a, conf)
                pending = box.scan()
                if pending.line():
                    print(f"edge-queue: note: files and index disagree: {pending.line()}; the daemon reconciles"
                          f" them when it starts (or run: edge-queue --out {cfg.root} recover)", file=sys.stderr)
                return rc
        with Outbox(cfg) as box:
            return {"drain": cmd_drain, "purge": cmd_purge}[a.cmd](box, a, conf)
    except (OutboxCorrupt, OutboxDiskFull) as e:
        return cli.fail("edge-queue", str(e), cli.EXIT_RUNTIME)
    except (OutboxError, ValueError) as e:
        return cli.fail("edge-queue", str(e))

if __name__ == "__main__":
    sys.exit(main())
