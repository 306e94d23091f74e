"""``edge-daemon``: run the keyframe daemon, check its config, or show its status.

    edge-daemon [--config /etc/mininet-edge/daemon.toml]          run (what systemd starts)
    edge-daemon --check-config [--config FILE]                    validate, print a summary, exit 0/1
    edge-daemon status [--config FILE | --status-file FILE]       the running daemon's state, for people
    edge-daemon demo --model M.onnx [--out DIR] [--seconds N]     run on the built-in sample video and
                                                                  flight log (no hardware), show selections
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from edge.daemon.config import ConfigError, load_config, preflight
from edge.daemon.status import show_status

log = logging.getLogger("edge.daemon")


def _summary(cfg) -> str:
    c, m, s = cfg.camera, cfg.mavlink, cfg.service
    lines = [
        f"config {cfg.source}: OK",
        f"  camera    {c.source} (rate {c.rate}{', loop' if c.loop else ''}, buffer {c.buffer})",
        f"  model     {cfg.model.path} (class {cfg.model.target_class!r})",
        f"  selection mode {cfg.selection.mode}, trigger {cfg.selection.trigger}, "
        f"window {cfg.selection.max_window}",
        f"  mavlink   {m.connection if m.enabled else 'off'} as {m.system_id}/{m.component_id}, "
        f"rates {', '.join(f'{k} {v:g} Hz' for k, v in m.rates.items())}",
        f"  outbox    {cfg.outbox.root}; uplink {cfg.uplink.transport or 'none'}",
        f"  service   profile {s.profile or '-'}, threads {s.threads or 'auto'}, "
        f"cpus {s.cpus or 'auto'}, status {s.status_file}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edge-daemon", description="MiniNet Edge keyframe daemon")
    ap.add_argument("command", nargs="?", choices=("run", "status", "demo"), default="run")
    ap.add_argument("--config", "-c", help="TOML config (default /etc/mininet-edge/daemon.toml if present, "
                                           "else built-in defaults)")
    ap.add_argument("--check-config", action="store_true", help="validate the config and exit")
    ap.add_argument("--status-file", help="status: read this file instead of the config's status_file")
    ap.add_argument("--json", action="store_true", help="status: print JSON")
    ap.add_argument("--model", type=Path, help="demo: the ONNX model")
    ap.add_argument("--out", type=Path, default=Path("demo-out/daemon"), help="demo: output folder")
    ap.add_argument("--seconds", type=float, help="demo: stop (SIGTERM) after this long; default: whole video")
    ap.add_argument("--serve", action=argparse.BooleanOptionalAction, default=None,
                    help="demo: keep the ground's viewer up after the run until Ctrl-C (default: from a terminal)")
    a = ap.parse_args(argv)

    if a.command == "demo":
        if a.model is None:
            ap.error("demo needs --model M.onnx (export one with edge-export)")
        from edge.daemon.demo import run_demo

        return run_demo(a.model, a.out, a.seconds, serve=a.serve)

    if a.command == "status" and a.status_file:
        return show_status(Path(a.status_file), a.json)
    service = a.command == "run" and not a.check_config
    if service:
        # The service's own log from the first line: a bad config or a dead camera at start is one
        # journal entry at priority err (journalctl -p err), not an info-level stderr line.
        from edge.daemon.logs import setup_logging

        setup_logging("info")
    try:
        cfg = load_config(a.config)
        if a.command != "status":  # `status` reads the status file only: no model, device or secret
            preflight(cfg, open_model=a.check_config)
    except ConfigError as e:
        if service:
            log.error("edge-daemon: %s", e)
        else:
            print(f"edge-daemon: {e}", file=sys.stderr)
        return 1
    if a.command == "status":
        return show_status(Path(cfg.service.status_file), a.json)
    if a.check_config:
        print(_summary(cfg))
        return 0

    from edge.daemon.service import Daemon, DaemonError

    logging.getLogger().setLevel(cfg.service.log_level.upper())
    daemon = Daemon(cfg, config_path=a.config or (cfg.source if cfg.source != "<defaults>" else None))
    daemon.install_signal_handlers()
    try:
        daemon.setup()
    except DaemonError as e:
        log.error("edge-daemon: %s", e)
        daemon.notifier.notify(STATUS=f"failed: {e}", ERRNO=1)
        return 1
    return daemon.run()


if __name__ == "__main__":
    sys.exit(main())
