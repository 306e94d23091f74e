"""The daemon's one TOML config (``/etc/mininet-edge/daemon.toml``): one dataclass per section.

Every key has a default, so an empty file (or none) runs: the built-in sample video as camera,
MAVLink listening on udpin:0.0.0.0:14550, the outbox under /var/lib/mininet-edge.

Two steps, as mavlink-router does it:

* :func:`parse_config` (and :func:`load_config`, which reads the file) is pure: types, ranges,
  choices and the rules between keys, with no file, device or secret touched. Unknown sections
  and keys, wrong types and out-of-range values are :class:`ConfigError`, one line naming the
  file, section and key (and the valid choices). ``edge-daemon status`` needs only this.
* :func:`preflight` touches what the daemon will use: the model file, the camera device or file,
  secret files (signing key, transport passwords and tokens), the signing state directory, the
  target profile, the CPUs; with ``open_model`` (``--check-config``) it also opens the model with
  ONNX Runtime and checks its input contract, as the daemon's start will.

Each section's keys are declared once, as dataclass fields with their accepted TOML types and
check (:func:`key`). ``[selection]`` takes its defaults and its rules from the selector's own
``SelectorConfig``; ``[outbox]`` is ``OutboxConfig``; ``[uplink]`` holds ``UplinkConfig`` and the
transport's settings, checked by the outbox's own classes, so each rule lives in one place.
"""

from __future__ import annotations

import os
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

from edge.keyframes import PoseTriggerConfig, SelectorConfig, VisualTriggerConfig
from edge.outbox import OutboxConfig, RadioConfig, UplinkConfig
from edge.tomlfile import read_toml

__all__ = ["ConfigError", "DaemonConfig", "CameraSection", "ModelSection", "SelectionSection", "MavlinkSection",
           "UplinkSection", "ServiceSection", "SECTIONS", "parse_config", "load_config", "preflight",
           "DEFAULT_CONFIG_PATH", "SAMPLES_DIR", "SAMPLE_VIDEO"]

DEFAULT_CONFIG_PATH = Path("/etc/mininet-edge/daemon.toml")
SAMPLES_DIR = Path(__file__).resolve().parents[1] / "samples"
SAMPLE_VIDEO = SAMPLES_DIR / "text_sign.mp4"
STATE_DIR = Path("/var/lib/mininet-edge")


class ConfigError(ValueError):
    """A config problem, one line naming the file, section and key."""


def key(default: Any = MISSING, *, types: tuple[type, ...], check: Callable[[Any], bool] | None = None,
        means: str = "", factory: Callable[[], Any] | None = None) -> Any:
    """A section key: its default, the TOML types it accepts, and a check with what it means."""
    meta = {"types": types, "check": check, "means": means}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _pos(v) -> bool:
    return v > 0


def _nonneg(v) -> bool:
    return v >= 0


_NUMBER = (int, float)
_SELECTOR = SelectorConfig()  # the selector's defaults are the daemon's


@dataclass(frozen=True)
class CameraSection:
    source: str | int = key(str(SAMPLE_VIDEO), types=(str, int))
    rate: str = key("native", types=(str,), check=lambda v: v in ("native", "fast"), means="'native' or 'fast'")
    loop: bool = key(False, types=(bool,))
    buffer: int = key(0, types=(int,), check=_nonneg, means=">= 0 (0 = auto)")
    width: int = key(0, types=(int,), check=_nonneg, means=">= 0")
    height: int = key(0, types=(int,), check=_nonneg, means=">= 0")
    fps: float = key(0.0, types=_NUMBER, check=_nonneg, means=">= 0")
    backoff_max_s: float = key(10.0, types=_NUMBER, check=_pos, means="> 0")
    mount_rpy_deg: list = key(types=(list,), factory=lambda: [0.0, 0.0, 0.0],
                              check=lambda v: len(v) == 3 and all(isinstance(a, _NUMBER) and not isinstance(a, bool)
                                                                  for a in v),
                              means="[roll, pitch, yaw] in degrees")


@dataclass(frozen=True)
class ModelSection:
    path: str = key(str(STATE_DIR / "model.onnx"), types=(str,))
    target_class: str = key("text", types=(str,))


@dataclass(frozen=True)
class SelectionSection:
    """``[selection]``: the selector's keys with its defaults; ``validate`` is ``SelectorConfig``'s."""

    mode: str = key(_SELECTOR.mode, types=(str,))
    trigger: str = key(_SELECTOR.trigger, types=(str,))
    fps: float = key(0.0, types=_NUMBER, check=_nonneg, means=">= 0 (0 = the camera's rate)")
    max_window: int = key(_SELECTOR.max_window, types=(int,))
    track_width: int = key(_SELECTOR.track_width, types=(int,))
    # false = the paper's candidate window as written (docs/keyframes.md, "New content only")
    new_content_only: bool = key(_SELECTOR.new_content_only, types=(bool,))
    brightness: str = key(_SELECTOR.brightness, types=(str,))  # docs/keyframes.md, "Scores"
    sharpness: str = key(_SELECTOR.sharpness, types=(str,))  # docs/keyframes.md, "Scores"
    # the visual trigger: "orb-slam2" (NeedNewKeyFrame) or "timer" (also every fps frames); docs/keyframes.md
    visual_rule: str = key(_SELECTOR.visual.rule, types=(str,))
    t_min: float = key(_SELECTOR.pose.t_min, types=_NUMBER)
    r_min: float = key(_SELECTOR.pose.r_min, types=_NUMBER)
    min_interval_s: float = key(_SELECTOR.pose.min_interval_s, types=_NUMBER)

    def selector_config(self, camera_fps: float = 0.0) -> SelectorConfig:
        return SelectorConfig(
            mode=self.mode, trigger=self.trigger, fps=self.fps or camera_fps or 25.0,
            visual=VisualTriggerConfig(rule=self.visual_rule, max_frames=None),
            pose=PoseTriggerConfig(t_min=self.t_min, r_min=self.r_min, min_interval_s=self.min_interval_s),
            visual_fallback=True, max_window=self.max_window, track_width=self.track_width,
            new_content_only=self.new_content_only, brightness=self.brightness, sharpness=self.sharpness,
        )

    def validate(self) -> None:
        self.selector_config().validate()


def _message_names(v) -> bool:
    return all(isinstance(x, str) for x in v)


def _url_template_ok(v: str) -> bool:
    from edge.file_url import check_template

    return check_template(v) is None


@dataclass(frozen=True)
class MavlinkSection:
    enabled: bool = key(True, types=(bool,))
    connection: str = key("udpin:0.0.0.0:14550", types=(str,))
    baud: int = key(57600, types=(int,), check=_pos, means="> 0")
    system_id: int = key(1, types=(int,), check=lambda v: 1 <= v <= 255, means="in 1..255")
    component_id: int = key(100, types=(int,), check=lambda v: 7 <= v <= 255,
                            means="in 7..255 (0-6 are reserved for cameras)")
    heartbeat_hz: float = key(1.0, types=_NUMBER, check=_nonneg, means=">= 0")
    timesync_hz: float = key(2.0, types=_NUMBER, check=_nonneg, means=">= 0")
    telemetry_timeout_s: float = key(2.0, types=_NUMBER, check=_pos, means="> 0")
    timesync_max_rtt_ms: float = key(10.0, types=_NUMBER, check=_pos, means="> 0")
    rates: dict | None = key(None, types=(dict,))  # None: DEFAULT_RATES_HZ (filled in by parse_config)
    # MAVLink 2 signing (edge.security.mavlink_signing, docs/security.md); "" = off.
    signing_key_file: str = key("", types=(str,))
    signing_require: bool = key(True, types=(bool,))
    signing_allow_unsigned: list = key(types=(list,), factory=lambda: ["RADIO_STATUS"], check=_message_names,
                                       means="a list of message names")
    signing_link_id: int = key(0, types=(int,), check=lambda v: 0 <= v <= 255, means="in 0..255")
    # Where the signing timestamps survive a restart; "" = mavlink-signing.json in the state
    # directory ($STATE_DIRECTORY under systemd, else the directory holding [outbox] root).
    signing_state_file: str = key("", types=(str,))
    # The camera (edge.mavlink.camera_component, docs/daemon.md "Camera component"):
    # capture_log "" = captures.db in the state directory (as signing_state_file);
    # file_url "" = the item's URL on the HTTP ground receiver, else mininet-edge://{vehicle}/{id}.
    capture_log: str = key("", types=(str,))
    file_url: str = key("", types=(str,), check=_url_template_ok,
                        means="a URL template of at most 205 characters using only {vehicle}, {id} and {index}")
    pose_wait_s: float = key(3.0, types=_NUMBER, check=_nonneg, means=">= 0")
    resend_hz: float = key(20.0, types=_NUMBER, check=_pos, means="> 0")


@dataclass(frozen=True)
class UplinkSection:
    """``[uplink]``: ``transport`` (none: keyframes stay in the outbox), its ``[uplink.settings]``,
    the ``UplinkConfig`` keys beside them, and ``[uplink.radio]`` (``RadioConfig``: how the budget
    follows the RADIO_STATUS heard on the MAVLink link)."""

    transport: str = ""
    settings: dict = field(default_factory=dict)
    config: UplinkConfig = field(default_factory=UplinkConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)


def _cpu_list(v) -> bool:
    return all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in v)


@dataclass(frozen=True)
class ServiceSection:
    profile: str = key("", types=(str,))
    threads: int = key(0, types=(int,), check=_nonneg, means=">= 0 (0 = from the profile, else 2)")
    cpus: list = key(types=(list,), factory=list, check=_cpu_list, means="a list of CPU numbers")
    keyframe_queue: int = key(64, types=(int,), check=_pos, means="> 0")
    status_file: str = key("/run/mininet-edge/status.json", types=(str,))
    stop_timeout_s: float = key(20.0, types=_NUMBER, check=_pos, means="> 0")
    stall_s: float = key(5.0, types=_NUMBER, check=_pos, means="> 0")
    exit_when_camera_ends: bool = key(True, types=(bool,))
    log_level: str = key("info", types=(str,), check=lambda v: v in ("debug", "info", "warning", "error"),
                         means="one of debug, info, warning, error")


@dataclass(frozen=True)
class DaemonConfig:
    camera: CameraSection = field(default_factory=CameraSection)
    model: ModelSection = field(default_factory=ModelSection)
    selection: SelectionSection = field(default_factory=SelectionSection)
    mavlink: MavlinkSection = field(default_factory=MavlinkSection)
    outbox: OutboxConfig = field(default_factory=lambda: OutboxConfig(root=str(STATE_DIR / "outbox")))
    uplink: UplinkSection = field(default_factory=UplinkSection)
    service: ServiceSection = field(default_factory=ServiceSection)
    source: str = "<defaults>"


# The sections whose keys are declared with key(); [outbox] and [uplink] are the outbox's own classes.
SECTIONS: dict[str, type] = {"camera": CameraSection, "model": ModelSection, "selection": SelectionSection,
                             "mavlink": MavlinkSection, "outbox": OutboxConfig, "uplink": UplinkSection,
                             "service": ServiceSection}


def _typename(types: tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "a list",
             dict: "a table"}
    return " or ".join(names[t] for t in types)


def _parse_section(cls: type, raw: dict, where: str) -> Any:
    declared = [f for f in fields(cls) if "types" in f.metadata]
    names = [f.name for f in declared]
    bad = sorted(set(raw) - set(names))
    if bad:
        raise ConfigError(f"{where} unknown key(s) {', '.join(bad)}; known: {', '.join(names)}")
    values = {}
    for f in declared:
        if f.name not in raw:
            continue
        value, types, check = raw[f.name], f.metadata["types"], f.metadata["check"]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise ConfigError(f"{where} {f.name} must be {_typename(types)}, got {type(value).__name__} {value!r}")
        if check is not None and not check(value):
            raise ConfigError(f"{where} {f.name} must be {f.metadata['means']}, got {value!r}")
        values[f.name] = float(value) if types == _NUMBER else value
    return cls(**values)


def parse_config(data: dict, source: str = "<dict>") -> DaemonConfig:
    """Validate a config dict (as read from TOML); pure: no file, device or secret is touched."""
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) [{'], ['.join(unknown)}]; known: {', '.join(SECTIONS)}")
    raw = {}
    for name in SECTIONS:
        raw[name] = data.get(name, {})
        if not isinstance(raw[name], dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
    sec = {name: _parse_section(SECTIONS[name], raw[name], f"{source}: [{name}]")
           for name in ("camera", "model", "selection", "mavlink", "service")}
    try:
        sec["selection"].validate()
    except ValueError as e:
        raise ConfigError(f"{source}: [selection] {e}") from None
    sec["mavlink"] = _check_mavlink(sec["mavlink"], source)
    _check_camera(sec["camera"], source)
    if sec["selection"].trigger in ("pose", "both") and not sec["mavlink"].enabled:
        raise ConfigError(f"{source}: [selection] trigger = {sec['selection'].trigger!r} needs [mavlink] enabled")
    try:
        outbox = OutboxConfig.from_dict({"root": DaemonConfig().outbox.root, **raw["outbox"]})
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [outbox] {e}") from None
    if not sec["mavlink"].signing_state_file:
        sec["mavlink"] = replace(sec["mavlink"], signing_state_file=str(state_directory(outbox) / SIGNING_STATE_NAME))
    return DaemonConfig(**sec, outbox=outbox, uplink=_parse_uplink(raw["uplink"], source), source=source)


SIGNING_STATE_NAME = "mavlink-signing.json"


def state_directory(outbox: OutboxConfig) -> Path:
    """The daemon's state directory: systemd's StateDirectory= ($STATE_DIRECTORY), else the
    directory that holds the outbox (/var/lib/mininet-edge by default)."""
    env = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(env) if env else Path(os.path.abspath(outbox.root)).parent


def _check_camera(c: CameraSection, source: str) -> None:
    from edge.camera import CameraError, classify_source

    try:
        kind, _ = classify_source(c.source)
    except CameraError as e:
        raise ConfigError(f"{source}: [camera] source: {e}") from None
    if c.rate == "fast" and kind != "file":
        raise ConfigError(f"{source}: [camera] rate = 'fast' is only for video files, the source is {kind}")


def _check_mavlink(m: MavlinkSection, source: str) -> MavlinkSection:
    from edge.mavlink.link import MavlinkError, mavlink, parse_connection
    from edge.mavlink.telemetry import DEFAULT_RATES_HZ

    try:
        parse_connection(m.connection, m.baud)
    except MavlinkError as e:
        raise ConfigError(f"{source}: [mavlink] connection: {e}") from None
    for name in m.signing_allow_unsigned:
        if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
            raise ConfigError(f"{source}: [mavlink] signing_allow_unsigned: unknown message {name!r}")
    if m.rates is None:
        return replace(m, rates=dict(DEFAULT_RATES_HZ))
    for name, hz in m.rates.items():
        if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
            raise ConfigError(f"{source}: [mavlink.rates] unknown message {name!r}")
        if isinstance(hz, bool) or not isinstance(hz, _NUMBER):
            raise ConfigError(f"{source}: [mavlink.rates] {name} must be a number (Hz), got {hz!r}")
    return replace(m, rates={k: float(v) for k, v in m.rates.items()})


def _parse_uplink(raw: dict, source: str) -> UplinkSection:
    from edge.outbox.transports import transport_config

    up = dict(raw)
    transport = up.pop("transport", "")
    settings = up.pop("settings", {})
    radio = up.pop("radio", {})
    if not isinstance(transport, str):
        raise ConfigError(f"{source}: [uplink] transport must be a string")
    if not isinstance(settings, dict):
        raise ConfigError(f"{source}: [uplink.settings] must be a table")
    if not isinstance(radio, dict):
        raise ConfigError(f"{source}: [uplink.radio] must be a table")
    try:
        radio_config = RadioConfig.from_dict(radio)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [uplink.radio] {e}") from None
    try:
        config = UplinkConfig.from_dict(up)
        if transport:
            transport_config(transport, settings)  # keys and values only: no secret is read here
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: [uplink] {e}") from None
    return UplinkSection(transport=transport, settings=settings, config=config, radio=radio_config)


def preflight(cfg: DaemonConfig, open_model: bool = False) -> None:
    """What the daemon will touch, checked before it starts: model and camera, secret files
    (signing key, the transport's password/token/key, readable by us only), the target profile
    and the CPUs; ``open_model``: load the model as the daemon will (``--check-config``). Raises
    ConfigError naming the file, section and key."""
    source = cfg.source
    model = Path(cfg.model.path)
    if not model.is_file():
        raise ConfigError(f"{source}: [model] path {model} does not exist (export one with "
                          "`edge-export CHECKPOINT -o DIR` and point path at the .onnx file)")
    from edge.camera import Camera, CameraError

    try:  # a V4L2 device that is missing or not ours, a video file that is not there
        Camera(cfg.camera.source, rate=cfg.camera.rate).check_exists()
    except CameraError as e:
        raise ConfigError(f"{source}: [camera] source: {e}") from None
    if cfg.mavlink.signing_key_file:
        from edge.security.mavlink_signing import MavlinkSigning

        try:  # the key must be readable now, by us only: refuse to start otherwise
            MavlinkSigning.from_config(cfg.mavlink)
        except ValueError as e:
            raise ConfigError(f"{source}: [mavlink] signing_key_file: {e}") from None
        state_dir = Path(cfg.mavlink.signing_state_file).parent
        existing = next(p for p in (state_dir, *state_dir.parents) if p.exists())
        if not (existing.is_dir() and os.access(existing, os.W_OK)):
            # Without it every restart forgets the timestamps: replays of the last minute get in.
            raise ConfigError(f"{source}: [mavlink] signing_state_file: cannot write in {state_dir} ({existing}"
                              " is not a writable directory); the signing timestamps must survive a restart")
    if cfg.uplink.transport:
        from edge.outbox.transports import make_transport

        try:  # reads its secret files (password, token, key), as the daemon will
            make_transport(cfg.uplink.transport, cfg.uplink.settings)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{source}: [uplink] {e}") from None
    if cfg.service.profile:
        from edge.target import TargetError, load_target

        try:
            load_target(cfg.service.profile)
        except TargetError as e:
            raise ConfigError(f"{source}: [service] profile: {e}") from None
    ncpu = os.cpu_count() or 1
    bad_cpus = [c for c in cfg.service.cpus if c >= ncpu]
    if bad_cpus:
        raise ConfigError(f"{source}: [service] cpus {bad_cpus} do not exist (this machine has {ncpu})")
    if open_model and cfg.selection.mode in ("semantic", "full"):  # base/quality run without the model
        from edge.segmenter import Segmenter, SegmenterError

        try:  # ONNX Runtime (edge.onnx_session) and the model's own description (edge.model_info)
            Segmenter(model, intra_op_threads=1, batch_parallel=False, target_class=cfg.model.target_class).close()
        except SegmenterError as e:
            raise ConfigError(f"{source}: [model] path: {e}") from None


def load_config(path: str | os.PathLike | None = None) -> DaemonConfig:
    """Read and validate the config (pure, see :func:`parse_config`). ``path=None``: the default
    path if it exists, else the built-in defaults."""
    if path is None:
        if not DEFAULT_CONFIG_PATH.exists():
            return parse_config({}, "<defaults>")
        path = DEFAULT_CONFIG_PATH
    return parse_config(read_toml(path, ConfigError), str(path))
