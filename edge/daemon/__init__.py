"""The edge daemon: camera + MAVLink telemetry → keyframes → outbox, as a systemd service.

``edge-daemon`` (:mod:`edge.daemon.cli`) is the entry point. The parts: :mod:`~edge.daemon.config`
(the TOML config, one dataclass per section, and the pre-flight), :mod:`~edge.daemon.build` (set-up),
:mod:`~edge.daemon.selector_loop` (camera → selector), :mod:`~edge.daemon.writer` (keyframes into
the outbox: metadata and priority), :mod:`~edge.daemon.status` (the status record ``edge-daemon
status`` reads) and :class:`~edge.daemon.service.Daemon` (supervision, reload, stop).
"""

from edge.daemon.config import ConfigError, DaemonConfig, load_config

__all__ = ["ConfigError", "DaemonConfig", "load_config"]
