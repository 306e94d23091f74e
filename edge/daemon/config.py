"""The daemon's one TOML config (``/etc/mininet-edge/daemon.toml``), validated with one-line errors.

Every key has a default, so an empty file (or none) runs: the built-in sample video as camera,
MAVLink listening on udpin:0.0.0.0:14550, the outbox under /var/lib/mininet-edge. The one thing
that must exist is the model file (``[model] path``). Unknown sections and keys, wrong types and
out-of-range values are errors naming the file, section and key. ``[outbox]`` and ``[uplink]``
are checked by the outbox's own config classes (edge.outbox), so the rules live in one place.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge.keyframes import BRIGHTNESS_SCORES, DEFAULT_BRIGHTNESS, MODES
from edge.tomlfile import read_toml

__all__ = ["ConfigError", "DaemonConfig", "load_config", "DEFAULT_CONFIG_PATH", "SAMPLES_DIR", "SCHEMA"]

DEFAULT_CONFIG_PATH = Path("/etc/mininet-edge/daemon.toml")
SAMPLES_DIR = Path(__file__).resolve().parents[1] / "samples"
SAMPLE_VIDEO = SAMPLES_DIR / "text_sign.mp4"
STATE_DIR = Path("/var/lib/mininet-edge")


class ConfigError(ValueError):
    """A config problem, one line naming the file, section and key."""


def _pos(v):
    return v > 0


def _nonneg(v):
    return v >= 0


# section -> key -> (accepted types, default, check or None, what the check means)
SCHEMA: dict[str, dict[str, tuple[tuple[type, ...], Any, Any, str]]] = {
    "camera": {
        "source": ((str, int), str(SAMPLE_VIDEO), None, ""),
        "rate": ((str,), "native", lambda v: v in ("native", "fast"), "'native' or 'fast'"),
        "loop": ((bool,), False, None, ""),
        "buffer": ((int,), 0, _nonneg, ">= 0 (0 = auto)"),
        "width": ((int,), 0, _nonneg, ">= 0"),
        "height": ((int,), 0, _nonneg, ">= 0"),
        "fps": ((int, float), 0.0, _nonneg, ">= 0"),
        "backoff_max_s": ((int, float), 10.0, _pos, "> 0"),
        "mount_rpy_deg": ((list,), [0.0, 0.0, 0.0],
                          lambda v: len(v) == 3 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                        for a in v), "[roll, pitch, yaw] in degrees"),
    },
    "model": {
        "path": ((str,), str(STATE_DIR / "model.onnx"), None, ""),
        "target_class": ((str,), "text", None, ""),
    },
    "selection": {
        "mode": ((str,), "full", lambda v: v in MODES, f"one of {', '.join(MODES)}"),
        "trigger": ((str,), "visual", lambda v: v in ("visual", "pose", "both"), "one of visual, pose, both"),
        "fps": ((int, float), 0.0, _nonneg, ">= 0 (0 = the camera's rate)"),
        "max_window": ((int,), 30, _pos, "> 0"),
        "track_width": ((int,), 320, lambda v: v >= 32, ">= 32"),
        # false = the paper's candidate window as written (docs/keyframes.md, "New content only")
        "new_content_only": ((bool,), True, None, ""),
        # the selector's scores and default (docs/keyframes.md, "Scores")
        "brightness": ((str,), DEFAULT_BRIGHTNESS, lambda v: v in BRIGHTNESS_SCORES,
                       f"one of {', '.join(BRIGHTNESS_SCORES)}"),
        "t_min": ((int, float), 0.3, _pos, "> 0"),
        "r_min": ((int, float), 0.2, _pos, "> 0"),
        "min_interval_s": ((int, float), 0.0, _nonneg, ">= 0"),
    },
    "mavlink": {
        "enabled": ((bool,), True, None, ""),
        "connection": ((str,), "udpin:0.0.0.0:14550", None, ""),
        "baud": ((int,), 57600, _pos, "> 0"),
        "system_id": ((int,), 1, lambda v: 1 <= v <= 255, "in 1..255"),
        "component_id": ((int,), 100, lambda v: 7 <= v <= 255, "in 7..255 (0-6 are reserved for cameras)"),
        "heartbeat_hz": ((int, float), 1.0, _nonneg, ">= 0"),
        "timesync_hz": ((int, float), 2.0, _nonneg, ">= 0"),
        "telemetry_timeout_s": ((int, float), 2.0, _pos, "> 0"),
        "timesync_max_rtt_ms": ((int, float), 10.0, _pos, "> 0"),
        "rates": ((dict,), None, None, ""),
        # MAVLink 2 signing (edge.security.mavlink_signing, docs/security.md); "" = off.
        "signing_key_file": ((str,), "", None, ""),
        "signing_require": ((bool,), True, None, ""),
        "signing_allow_unsigned": ((list,), ["RADIO_STATUS"], lambda v: all(isinstance(x, str) for x in v),
                                   "a list of message names"),
        "signing_link_id": ((int,), 0, lambda v: 0 <= v <= 255, "in 0..255"),
    },
    "outbox": {},   # checked by edge.outbox.OutboxConfig
    "uplink": {},   # checked by edge.outbox.UplinkConfig + the transport's config
    "service": {
        "profile": ((str,), "", None, ""),
        "threads": ((int,), 0, _nonneg, ">= 0 (0 = from the profile, else 2)"),
        "cpus": ((list,), [], lambda v: all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in v),
                 "a list of CPU numbers"),
        "keyframe_queue": ((int,), 64, _pos, "> 0"),
        "status_file": ((str,), "/run/mininet-edge/status.json", None, ""),
        "stop_timeout_s": ((int, float), 20.0, _pos, "> 0"),
        "stall_s": ((int, float), 5.0, _pos, "> 0"),
        "exit_when_camera_ends": ((bool,), True, None, ""),
        "log_level": ((str,), "info", lambda v: v in ("debug", "info", "warning", "error"),
                      "one of debug, info, warning, error"),
    },
}

_OUTBOX_DEFAULTS = {"root": str(STATE_DIR / "outbox")}


@dataclass
class DaemonConfig:
    camera: dict = field(default_factory=dict)
    model: dict = field(default_factory=dict)
    selection: dict = field(default_factory=dict)
    mavlink: dict = field(default_factory=dict)
    outbox: dict = field(default_factory=dict)
    uplink: dict = field(default_factory=dict)
    service: dict = field(default_factory=dict)
    source: str = "<defaults>"

    def section(self, name: str) -> dict:
        return getattr(self, name)


def _typename(types: tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "a list",
             dict: "a table"}
    return " or ".join(names[t] for t in types)


def _check_key(where: str, key: str, value, spec) -> Any:
    types, _, check, meaning = spec
    ok_type = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok_type:
        raise ConfigError(f"{where} {key} must be {_typename(types)}, got {type(value).__name__} {value!r}")
    if check is not None and not check(value):
        raise ConfigError(f"{where} {key} must be {meaning}, got {value!r}")
    if types == (int, float) and isinstance(value, int):
        value = float(value)
    return value


def parse_config(data: dict, source: str = "<dict>", check_files: bool = True) -> DaemonConfig:
    cfg = DaemonConfig(source=source)
    unknown = sorted(set(data) - set(SCHEMA))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) [{'], ['.join(unknown)}]; known: "
                          f"{', '.join(SCHEMA)}")
    for name, keys in SCHEMA.items():
        raw = data.get(name, {})
        where = f"{source}: [{name}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{where} must be a table")
        if name in ("outbox", "uplink"):
            setattr(cfg, name, dict(raw))
            continue
        bad = sorted(set(raw) - set(keys))
        if bad:
            raise ConfigError(f"{where} unknown key(s) {', '.join(bad)}; known: {', '.join(keys)}")
        sec = {}
        for key, spec in keys.items():
            sec[key] = _check_key(where, key, raw[key], spec) if key in raw else spec[1]
        setattr(cfg, name, sec)
    _check_cross(cfg, source, check_files)
    return cfg


def _check_cross(cfg: DaemonConfig, source: str, check_files: bool) -> None:
    from edge.camera import CameraError, classify_source
    from edge.mavlink.link import MavlinkError, mavlink, parse_connection
    from edge.outbox import OutboxConfig, UplinkConfig
    from edge.outbox.transports import make_transport, transport_config

    try:
        kind, _ = classify_source(cfg.camera["source"])
    except CameraError as e:
        raise ConfigError(f"{source}: [camera] source: {e}") from None
    if cfg.camera["rate"] == "fast" and kind != "file":
        raise ConfigError(f"{source}: [camera] rate = 'fast' is only for video files, the source is {kind}")
    if check_files:
        model = Path(cfg.model["path"])
        if not model.is_file():
            raise ConfigError(f"{source}: [model] path {model} does not exist (export one with "
                              "`edge-export CHECKPOINT -o DIR` and point path at the .onnx file)")
        if kind == "file" and not Path(str(cfg.camera["source"])).is_file():
            raise ConfigError(f"{source}: [camera] source {cfg.camera['source']} does not exist")
    m = cfg.mavlink
    try:
        parse_connection(m["connection"], m["baud"])
    except MavlinkError as e:
        raise ConfigError(f"{source}: [mavlink] connection: {e}") from None
    for name in m["signing_allow_unsigned"]:
        if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
            raise ConfigError(f"{source}: [mavlink] signing_allow_unsigned: unknown message {name!r}")
    if m["signing_key_file"] and check_files:
        from edge.security.mavlink_signing import MavlinkSigning

        try:  # the key must be readable now, by us only: refuse to start otherwise
            MavlinkSigning.from_config(m)
        except ValueError as e:
            raise ConfigError(f"{source}: [mavlink] signing_key_file: {e}") from None
    rates = m["rates"]
    if rates is None:
        from edge.mavlink.telemetry import DEFAULT_RATES_HZ
        m["rates"] = dict(DEFAULT_RATES_HZ)
    else:
        for name, hz in rates.items():
            if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
                raise ConfigError(f"{source}: [mavlink.rates] unknown message {name!r}")
            if isinstance(hz, bool) or not isinstance(hz, (int, float)):
                raise ConfigError(f"{source}: [mavlink.rates] {name} must be a number (Hz), got {hz!r}")
        m["rates"] = {k: float(v) for k, v in rates.items()}
    if cfg.selection["trigger"] in ("pose", "both") and not m["enabled"]:
        raise ConfigError(f"{source}: [selection] trigger = {cfg.selection['trigger']!r} needs [mavlink] enabled")
    ob = {**_OUTBOX_DEFAULTS, **cfg.outbox}
    try:
        OutboxConfig.from_dict(ob)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [outbox] {e}") from None
    cfg.outbox = ob
    up = dict(cfg.uplink)
    transport = up.pop("transport", "")
    settings = up.pop("settings", {})
    if not isinstance(transport, str):
        raise ConfigError(f"{source}: [uplink] transport must be a string")
    if not isinstance(settings, dict):
        raise ConfigError(f"{source}: [uplink.settings] must be a table")
    try:
        UplinkConfig.from_dict(up)
        if transport:
            # check_files: also read its secret files (password, token, key), as the daemon will.
            (make_transport if check_files else transport_config)(transport, settings)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [uplink] {e}") from None
    cfg.uplink = {"transport": transport, "settings": settings, "config": up}
    if cfg.service["profile"]:
        from edge.target import TargetError, load_target

        try:
            load_target(cfg.service["profile"])
        except TargetError as e:
            raise ConfigError(f"{source}: [service] profile: {e}") from None
    ncpu = os.cpu_count() or 1
    bad_cpus = [c for c in cfg.service["cpus"] if c >= ncpu]
    if bad_cpus:
        raise ConfigError(f"{source}: [service] cpus {bad_cpus} do not exist (this machine has {ncpu})")


def load_config(path: str | os.PathLike | None = None, check_files: bool = True) -> DaemonConfig:
    """Read and validate the config. ``path=None``: the default path if it exists, else defaults."""
    if path is None:
        if not DEFAULT_CONFIG_PATH.exists():
            return parse_config({}, "<defaults>", check_files)
        path = DEFAULT_CONFIG_PATH
    data = read_toml(path, ConfigError)
    return parse_config(data, str(path), check_files)
