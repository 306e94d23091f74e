"""The edge daemon: camera + MAVLink telemetry → keyframes → outbox, as a systemd service.

``edge-daemon`` (:mod:`edge.daemon.cli`) is the entry point; :class:`~edge.daemon.service.Daemon`
the pipeline; :mod:`edge.daemon.config` the TOML config.
"""

from edge.daemon.config import ConfigError, DaemonConfig, load_config

__all__ = ["ConfigError", "DaemonConfig", "load_config"]
