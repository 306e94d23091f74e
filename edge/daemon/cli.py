"""``edge-daemon``: run the keyframe daemon, check its config, or show its status.

    edge-daemon [run] [--config /etc/mininet-edge/daemon.toml]    run (what systemd starts)
    edge-daemon --check-config [--config FILE]                    validate, print a summary
    edge-daemon status [--config FILE | --status-file FILE]       the running daemon's state, for people
    edge-daemon demo --model M.onnx [-o DIR] [--seconds N]        run on the built-in sample video and
                                                                  flight log (no hardware), show selections

Exit status (docs/cli.md): 0 ok, 2 a bad config or input, 3 a start-up failure (camera, model,
outbox) or, for ``status``, a daemon that is not running.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from edge import cli
from edge.daemon.config import ConfigError, load_config, preflight
from edge.daemon.status import show_status

PROG = "edge-daemon"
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


CONFIG_HELP = "TOML config (default /etc/mininet-edge/daemon.toml if present, else built-in defaults)"


def _shared(p: argparse.ArgumentParser, top: bool) -> None:
    """--config and -q/-v, accepted before and after the subcommand (SUPPRESS after it, so that
    the subcommand's parser does not reset a value given before it)."""
    kw = {} if top else {"default": argparse.SUPPRESS}
    cli.add_config(p, CONFIG_HELP, **kw)
    cli.add_alias(p, "-c", dest="config", **kw)  # the short spelling before the convention
    if not top:
        g = p.add_mutually_exclusive_group()
        g.add_argument("-q", "--quiet", action="store_const", dest="verbosity", const=-1, default=argparse.SUPPRESS,
                       help="errors and the result only")
        g.add_argument("-v", "--verbose", action="store_const", dest="verbosity", const=1, default=argparse.SUPPRESS,
                       help="debug log lines")


def build_parser() -> cli.Parser:
    ap = cli.make_parser(PROG, "MiniNet Edge keyframe daemon: camera + MAVLink -> keyframes -> durable outbox -> "
                               "ground. Without a command it runs the service.")
    _shared(ap, top=True)
    ap.add_argument("--check-config", action="store_true",
                    help="validate the config (and open the model) and exit: 0 valid, 2 not")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=cli.Parser)
    r = sub.add_parser("run", help="run the service (what systemd starts; the default)",
                       description="Run the keyframe daemon in the foreground, logging to stderr (the journal "
                                   "under systemd).")
    _shared(r, top=False)
    s = sub.add_parser("status", help="the running daemon's state (fps, selections, queue, link, telemetry)",
                       description="Read the status file the daemon rewrites every second. Exit 0 while it runs, "
                                   "3 when it does not (the last state shown), 2 for an unreadable file.")
    _shared(s, top=False)
    s.add_argument("--status-file", help="read this file instead of the config's [service] status_file")
    cli.add_json(s, "the status record")
    d = sub.add_parser("demo", help="run on the built-in sample video and flight log (no hardware)",
                       description="The drone's main job with no hardware: the sample video as the camera, the "
                                   "sample flight log as the autopilot, an edge-ground beside it.")
    _shared(d, top=False)
    d.add_argument("--model", type=Path, required=True, help="the ONNX model (export one with edge-export)")
    cli.add_out(d, "output folder", type=Path, default=Path("demo-out/daemon"))
    d.add_argument("--seconds", type=float, help="stop (SIGTERM) after this long (default: the whole video)")
    d.add_argument("--serve", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the ground's viewer up after the run until Ctrl-C (default: when run from a terminal)")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    command = a.command or "run"
    return cli.run_command(PROG, lambda: _main(a, command))


def _main(a: argparse.Namespace, command: str) -> int:
    if command == "demo":
        from edge.daemon.demo import run_demo

        return run_demo(a.model, a.out, a.seconds, serve=a.serve)

    if command == "status" and a.status_file:
        return show_status(Path(a.status_file), a.json)
    service = command == "run" and not a.check_config
    if service:
        # The service's own log from the first line: a bad config or a dead camera at start is one
        # log entry at priority err (journalctl -p err) when stderr is the journal.
        cli.setup_logging(a.verbosity)
    try:
        cfg = load_config(a.config)
        if command != "status":  # `status` reads the status file only: no model, device or secret
            preflight(cfg, open_model=a.check_config)
    except ConfigError as e:
        if service:
            log.error("edge-daemon: %s", e)
            return cli.EXIT_USAGE
        return cli.fail(PROG, str(e))
    if command == "status":
        return show_status(Path(cfg.service.status_file), a.json)
    if a.check_config:
        print(_summary(cfg))
        return cli.EXIT_OK

    from edge.daemon.service import Daemon, DaemonError

    logging.getLogger().setLevel(cfg.service.log_level.upper() if a.verbosity == 0 else
                                 ("DEBUG" if a.verbosity > 0 else "WARNING"))
    daemon = Daemon(cfg, config_path=a.config or (cfg.source if cfg.source != "<defaults>" else None))
    daemon.install_signal_handlers()
    try:
        daemon.setup()
    except DaemonError as e:
        log.error("edge-daemon: %s", e)
        daemon.notifier.notify(STATUS=f"failed: {e}", ERRNO=1)
        return e.exit_code
    return daemon.run()


if __name__ == "__main__":
    sys.exit(main())
