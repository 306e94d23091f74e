"""The command-line conventions every MiniNet Edge command shares (docs/cli.md).

One parser class (one-line usage errors, defaults shown in ``--help``, ``--version``,
``--quiet``/``--verbose``, hidden aliases for old flag spellings), one runner that maps errors to
the exit codes below and never shows a traceback for user error (SIGPIPE included), one progress
display (a bar on a terminal, plain lines otherwise) and one logging set-up (journald priority
prefixes only when stderr *is* the journal). It lives in ``edge`` because every package may import
``edge`` and ``edge`` imports nothing of the project (docs/architecture.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from typing import Callable, Sequence

__all__ = [
    "EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_USAGE", "EXIT_RUNTIME", "EXIT_INTERRUPTED", "EXIT_BROKEN_PIPE",
    "UsageError", "CheckFailed", "RuntimeFailure", "MissingExtra", "require_extra",
    "Parser", "make_parser", "add_alias", "add_json", "add_out", "add_config", "version",
    "run_command", "Progress", "setup_logging", "stream_is_journal", "PRIORITY", "SyslogPrefixFormatter",
    "fail", "warn", "info",
]

EXIT_OK = 0
EXIT_CHECK_FAILED = 1   # a check or gate failed (accuracy gate, regression, missed latency budget, timeout)
EXIT_USAGE = 2          # bad usage or input: a flag, a missing/corrupt file, a bad config
EXIT_RUNTIME = 3        # a runtime failure: a dead camera or receiver, a full disk, a missing extra, a bug
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT, as a shell reports it)
EXIT_BROKEN_PIPE = 141  # the reader went away (`... | head`; 128 + SIGPIPE, as a shell reports it)


class UsageError(ValueError):
    """Bad usage or input: one line on stderr, exit 2."""


class CheckFailed(Exception):
    """A check or gate ran and failed (results are written): one line, exit 1."""


class RuntimeFailure(RuntimeError):
    """The input was fine but running failed (device, network, disk): one line, exit 3."""


class MissingExtra(RuntimeFailure):
    """A command whose pip extra is not installed (the drone install has no torch)."""

    def __init__(self, prog: str, extra: str, module: str | None = None):
        self.prog, self.extra, self.module = prog, extra, module
        super().__init__(f"{prog} needs the [{extra}] extra: pip install 'mininet-edge[{extra}]'")


def require_extra(prog: str, extra: str, modules: Sequence[str]) -> None:
    """Raise :class:`MissingExtra` unless every module of the extra can be imported."""
    import importlib.util

    for m in modules:
        try:
            found = importlib.util.find_spec(m) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            raise MissingExtra(prog, extra, m)


def version() -> str:
    try:
        from importlib import metadata

        return metadata.version("mininet-edge")
    except Exception:  # noqa: BLE001 - run from a source tree that is not installed
        from edge import __version__

        return __version__


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` where the help does not say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if text == argparse.SUPPRESS or "default" in text.lower() or "%(default)" in text:
            return text
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or d == [] or not action.option_strings:
            return text
        if isinstance(action, (argparse._StoreConstAction, argparse._VersionAction, argparse._HelpAction,
                               argparse._CountAction)):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """argparse with the house conventions; subcommand parsers get the same class."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # one line, not the usage block: it fits a journal entry and a CI log
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def make_parser(prog: str, description: str, *, epilog: str | None = None, verbosity: bool = True) -> Parser:
    p = Parser(prog=prog, description=description, epilog=epilog)
    p.add_argument("--version", action="version", version=f"{prog} (mininet-edge) {version()}")
    if verbosity:
        add_verbosity(p)
    return p


def add_verbosity(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_const", dest="verbosity", const=-1, default=0,
                   help="errors and the result only: no progress, no notes")
    g.add_argument("-v", "--verbose", action="store_const", dest="verbosity", const=1,
                   help="more detail (debug log lines)")


def add_out(p: argparse.ArgumentParser, help: str, **kw) -> argparse.Action:
    return p.add_argument("-o", "--out", metavar="DIR", help=help, **kw)


def add_config(p: argparse.ArgumentParser, help: str, **kw) -> argparse.Action:
    return p.add_argument("--config", metavar="FILE", help=help, **kw)


def add_json(p: argparse.ArgumentParser, what: str = "the result") -> argparse.Action:
    return p.add_argument("--json", action="store_true", help=f"print {what} as JSON on stdout")


def add_alias(p: argparse.ArgumentParser, *old: str, dest: str, **kw) -> argparse.Action:
    """An old spelling of a flag: still accepted for one release, hidden from ``--help``."""
    return p.add_argument(*old, dest=dest, help=argparse.SUPPRESS, **kw)


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    if isinstance(e, OSError) and e.strerror:
        text = e.strerror + (f": {e.filename}" if e.filename else "")
    return text.splitlines()[0] if text else type(e).__name__


def run_command(prog: str, body: Callable[[], int | None], *,
                usage: tuple[type[BaseException], ...] = (),
                runtime: tuple[type[BaseException], ...] = ()) -> int:
    """Run a command's body; map what it raises to one stderr line and an exit code.

    ``usage`` and ``runtime`` add a command's own exception types to :class:`UsageError` (2) and
    :class:`RuntimeFailure` (3). Anything else is a bug: one line, exit 3, and the traceback with
    ``EDGE_DEBUG=1``. Stdout is flushed here, so that a closed pipe is caught here too.
    """
    try:
        try:
            rc = body()
            sys.stdout.flush()
            return EXIT_OK if rc is None else int(rc)
        except BrokenPipeError:
            raise
        except MissingExtra as e:
            print(str(e), file=sys.stderr)
            return EXIT_RUNTIME
        except CheckFailed as e:
            print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
            return EXIT_CHECK_FAILED
        except (UsageError, *usage) as e:
            print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
            return EXIT_USAGE
        except (RuntimeFailure, *runtime) as e:
            print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
            return EXIT_RUNTIME
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception as e:  # noqa: BLE001 - a bug, not bad input: one line, the traceback on request
            if os.environ.get("EDGE_DEBUG"):
                raise
            print(f"{prog}: internal error (please report; EDGE_DEBUG=1 shows the traceback): "
                  f"{type(e).__name__}: {_one_line(e)}", file=sys.stderr)
            return EXIT_RUNTIME
    except BrokenPipeError:
        # The reader (`| head`) is gone: nothing more to say to it. Point stdout at /dev/null so
        # that the interpreter's final flush does not complain either.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_BROKEN_PIPE


def fail(prog: str, message: str, code: int = EXIT_USAGE) -> int:
    """Print one error line and return ``code`` (for commands that return rather than raise)."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def warn(prog: str, message: str, verbosity: int = 0) -> None:
    if verbosity >= 0:
        print(f"{prog}: warning: {message}", file=sys.stderr, flush=True)


def info(prog: str, message: str, verbosity: int = 0) -> None:
    if verbosity >= 0:
        print(f"{prog}: {message}", file=sys.stderr, flush=True)


class Progress:
    """Progress of a step that takes more than a moment, on stderr.

    On a terminal one line redrawn in place (a bar, the count, the elapsed time); otherwise
    (a pipe, a log file, CI) a plain line per ``every_s`` seconds and at each new stage. Off with
    ``enabled=False`` (``--quiet``).
    """

    def __init__(self, prog: str, total: int | None = None, enabled: bool = True, stream=None,
                 every_s: float = 5.0, unit: str = ""):
        self.prog, self.total, self.enabled, self.unit = prog, total, enabled, unit
        self.stream = sys.stderr if stream is None else stream
        self.tty = enabled and bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.done, self.label, self.t0, self._last_line = 0.0, "", time.monotonic(), 0.0
        self._drawn = False

    def stage(self, label: str, total: int | None = None, unit: str | None = None) -> None:
        """A new step (resets the count when ``total`` is given; ``unit``: what it counts now)."""
        self.label = label
        if total is not None:
            self.total, self.done = total, 0.0
        if unit is not None:
            self.unit = unit
        if self.enabled and not self.tty:
            self._line(force=True)
        self._draw()

    def update(self, done: float, total: int | None = None) -> None:
        self.done = done
        if total is not None:
            self.total = total
        if self.tty:
            self._draw()
        elif self.enabled:
            self._line()

    def message(self, text: str) -> None:
        """A line of its own that the bar must not overwrite."""
        self._clear()
        print(text, file=self.stream, flush=True)
        self._draw()

    def close(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _count(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        if self.total:
            return f"{self.done:.0f}/{self.total}{u}"
        return f"{self.done:.0f}{u}" if self.done else ""

    def _line(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_line < self.every_s:
            return
        self._last_line = now
        parts = [p for p in (self.label, self._count(), f"{now - self.t0:.0f} s") if p]
        print(f"{self.prog}: " + ", ".join(parts), file=self.stream, flush=True)

    def _draw(self) -> None:
        if not self.tty:
            return
        width = 30
        frac = min(1.0, self.done / self.total) if self.total else 0.0
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        pct = f"{frac * 100:3.0f}%" if self.total else "    "
        line = f"\r[{bar}] {pct} {self._count()} {self.label} {time.monotonic() - self.t0:4.0f}s"
        self.stream.write(line[:160].ljust(100))
        self.stream.flush()
        self._drawn = True

    def _clear(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\r" + " " * 100 + "\r")


# -- logging ---------------------------------------------------------------------------------------

PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class SyslogPrefixFormatter(logging.Formatter):
    """``<N>message``: systemd's ``SyslogLevelPrefix=`` (on by default) makes N the journal priority."""

    def format(self, record: logging.LogRecord) -> str:
        prio = PRIORITY.get(record.levelno, 6 if record.levelno > logging.DEBUG else 7)
        text = super().format(record).replace("\n", " | ")  # one journal entry per record
        return f"<{prio}>{text}"


def stream_is_journal(stream) -> bool:
    """True when ``stream`` is the journal: systemd sets ``$JOURNAL_STREAM`` to the ``DEV:INODE`` of
    the stream it connected, and a child whose stderr was redirected elsewhere inherits the
    variable, so the variable alone is not enough (systemd.exec(5), "JOURNAL_STREAM")."""
    value = os.environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(v) for v in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError, TypeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


_LEVELS = {-1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}


def setup_logging(level: str | int = "info", stream=None, journald: bool | None = None) -> logging.Handler:
    """One root handler on stderr: ``<N>`` priority prefixes where stderr is the journal, else
    ``HH:MM:SS LEVEL name: message``. ``level`` is a name ("info") or a verbosity (-1, 0, 1)."""
    stream = sys.stderr if stream is None else stream
    if journald is None:
        journald = stream_is_journal(stream)
    handler = logging.StreamHandler(stream)
    if journald:
        handler.setFormatter(SyslogPrefixFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_edge_cli", False):
            root.removeHandler(h)
    handler._edge_cli = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(_LEVELS.get(level, logging.INFO) if isinstance(level, int) else level.upper())
    return handler
