"""The daemon's set-up: each part built from its config section, in the order ``Daemon.setup`` runs them.

Inference threads and CPUs: ONNX Runtime gets ``[service] threads`` intra-op workers (else the
target profile's ``threads``, else 2), pinned with the selector thread to ``[service] cpus``
(default: the last ``threads`` CPUs this process may use, which leaves CPU 0 to capture,
telemetry and the flight stack's helpers on a 4-core board).

Every failure is a :class:`DaemonError` with a one-line reason (the CLI logs it and exits 2 or 3).
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from edge.camera import Camera, CameraError
from edge.daemon.config import CameraSection, DaemonConfig, ModelSection, SelectionSection

__all__ = ["DaemonError", "resolve_threads", "pin_current_thread", "load_segmenter", "build_selector",
           "open_outbox", "build_uplink", "feed_radio_status", "open_camera", "buffer_cap", "auto_buffer", "grown_buffer",
           "MavlinkParts", "open_mavlink", "capture_log_path", "file_url_for", "AUTO_BUFFER_MAX_BYTES"]

log = logging.getLogger("edge.daemon")

AUTO_BUFFER_MAX_BYTES = 256 << 20   # frames held for the selector, at most (MemoryHigh is 700M)


class DaemonError(RuntimeError):
    """Start-up failure with a one-line reason. The CLI logs it and exits ``exit_code``: 3, a
    runtime failure (a camera that does not open, an outbox that cannot be written), or 2 where
    the input is bad (a model file that does not load) (docs/cli.md)."""

    def __init__(self, message: str, exit_code: int = 3):
        super().__init__(message)
        self.exit_code = exit_code


def resolve_threads(service) -> tuple[int, list[int], str]:
    """(inference threads, CPUs to pin them to, target profile name or "")."""
    threads, name = service.threads, ""
    if service.profile:
        from edge.target import load_target  # checked by the pre-flight

        target = load_target(service.profile)
        name = target.name
        threads = threads or target.threads
    threads = threads or 2
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpus = list(service.cpus) or allowed[-threads:]
    return threads, cpus, name


def pin_current_thread(cpus: list[int]) -> None:
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, cpus)  # Linux: pid 0 = the calling thread only
        except OSError as e:
            log.warning("daemon: cannot pin to CPUs %s: %s", cpus, e.strerror)


def load_segmenter(model: ModelSection, threads: int, cpus: list[int]):
    from edge.segmenter import Segmenter, SegmenterError

    # ORT creates its worker threads inside the constructor; they inherit this thread's
    # CPU mask, so pin while building the session and restore afterwards.
    saved = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    pin_current_thread(cpus)
    try:
        return Segmenter(model.path, intra_op_threads=threads, inter_op_threads=1, spinning=False,
                         target_class=model.target_class)
    except SegmenterError as e:
        raise DaemonError(str(e), exit_code=2) from None
    finally:
        if saved is not None:
            os.sched_setaffinity(0, saved)


def build_selector(selection: SelectionSection, segmenter, camera_fps: float):
    from edge.keyframes import KeyframeSelector

    try:
        return KeyframeSelector(selection.selector_config(camera_fps),
                                segmenter if selection.mode in ("semantic", "full") else None, profile=False)
    except ValueError as e:
        raise DaemonError(f"selection: {e}") from None


def open_outbox(cfg: DaemonConfig):
    from edge.outbox import Outbox, OutboxError

    try:
        return Outbox(cfg.outbox)
    except (OutboxError, ValueError) as e:
        raise DaemonError(str(e)) from None


def build_uplink(cfg: DaemonConfig, outbox):
    """The uplink for ``[uplink] transport``, None without one (keyframes stay in the outbox). Its
    budget follows RADIO_STATUS (``uplink.radio``, fed by :func:`feed_radio_status`) unless
    ``[uplink.radio] enabled = false`` or MAVLink is off."""
    if not cfg.uplink.transport:
        return None
    from edge.outbox import RadioStatusAdapter, Uplink, make_transport

    radio = RadioStatusAdapter(cfg.uplink.radio) if cfg.uplink.radio.enabled and cfg.mavlink.enabled else None
    return Uplink(outbox, make_transport(cfg.uplink.transport, cfg.uplink.settings), cfg.uplink.config,
                  radio=radio)


def feed_radio_status(link, radio) -> None:
    """Every RADIO_STATUS on the link (injected by the telemetry radio, or forwarded by the autopilot)
    updates the uplink's budget adaptation, stamped with its arrival time."""
    link.add_handler("RADIO_STATUS", lambda msg, t_rx: radio.update_from_mavlink(msg, now=t_rx))


def open_camera(c: CameraSection) -> Camera:
    try:
        camera = Camera(c.source, rate=c.rate, loop=c.loop, buffer=c.buffer or 8, width=c.width, height=c.height,
                        fps=c.fps, backoff_max_s=c.backoff_max_s)
        camera.open()
    except CameraError as e:
        raise DaemonError(str(e)) from None
    return camera


def buffer_cap(camera: Camera) -> int:
    """Frames the automatic camera buffer may hold: AUTO_BUFFER_MAX_BYTES of the camera's frames."""
    w, h = camera.frame_size
    return max(8, AUTO_BUFFER_MAX_BYTES // max(1, (w or 1280) * (h or 720) * 3))


def auto_buffer(camera: Camera, segmenter, selection: SelectionSection, cap: int) -> int:
    """Frames the camera buffer must hold so the selector's longest stall loses none.

    The selector stops taking frames while one candidate window goes through the model
    (up to ⌈max_window / 3⌉ frames in one batch). That call is timed here on frames of the
    camera's size — which also warms ONNX Runtime up — and the buffer sized for 1.5× the
    frames arriving meanwhile, plus 4.
    """
    fps = selection.fps or camera.native_fps or camera.fps_request or 30.0
    if segmenter is None:
        return 8
    import numpy as np

    w, h = camera.frame_size
    w, h = (w, h) if w and h else (camera.width or 1280, camera.height or 720)
    q = -(-selection.max_window // 3)
    frames = [np.full((h, w, 3), 127, np.uint8)] * q
    segmenter.run(segmenter.prepare(frames[:1]))  # first call allocates: not timed
    t0 = time.perf_counter()
    segmenter.masks_from_logits(segmenter.run(segmenter.prepare(frames)))
    stall = time.perf_counter() - t0
    n = int(np.ceil(stall * fps * 1.5)) + 4
    if n > cap:
        log.warning("daemon: a model window takes %.2f s; the camera buffer is capped at %d frames "
                    "(%d MiB): frames will be dropped while the model runs (fewer [service] threads "
                    "elsewhere, a smaller [selection] max_window or a faster model helps)",
                    stall, cap, AUTO_BUFFER_MAX_BYTES >> 20)
        n = cap
    log.info("daemon: one %d-frame model window takes %.2f s: camera buffer %d frames (%.0f MiB at %dx%d)",
             q, stall, n, n * w * h * 3 / 2**20, w, h)
    return n


def grown_buffer(current: int, cap: int) -> int:
    """After drops (a model call ran longer than at start, e.g. the CPU got busier): room for half
    as many again, up to the cap."""
    return min(cap, max(current + 4, int(current * 1.5)))


@dataclass
class MavlinkParts:
    link: Any
    signing: Any
    telemetry: Any
    pose_buffer: Any
    camera_component: Any


def capture_log_path(cfg: DaemonConfig) -> Path:
    """``[mavlink] capture_log``, else captures.db in the daemon's state directory
    (``edge.daemon.config.state_directory``: /var/lib/mininet-edge/captures.db by default)."""
    from edge.daemon.config import state_directory

    return Path(cfg.mavlink.capture_log) if cfg.mavlink.capture_log else state_directory(cfg.outbox) / "captures.db"


def file_url_for(cfg: DaemonConfig) -> Callable[[str, int], str]:
    """CAMERA_IMAGE_CAPTURED.file_url of outbox item ``id`` with image index ``index``: ``[mavlink]
    file_url``, else the item's URL on an HTTP receiver, else ``mininet-edge://<vehicle>/<id>``
    (``edge.file_url``)."""
    from edge import file_url

    http_url = ""
    if cfg.uplink.transport == "http":
        from edge.outbox.transports import transport_config

        http_url = transport_config("http", cfg.uplink.settings).url  # its default when not set
    template = file_url.template_for(cfg.mavlink.file_url, cfg.uplink.transport, http_url)
    vehicle = cfg.outbox.vehicle
    return lambda item_id, index: file_url.render(template, vehicle, item_id, index)


def open_mavlink(cfg: DaemonConfig, camera: Camera, healthy: Callable[[], bool],
                 request_capture: Callable[[], bool], capacity_mib: Callable[[], float]) -> MavlinkParts:
    """The link (signed when a key is set), telemetry feeding the pose buffer, and the camera
    component with its capture log (``request_capture``: the operator's trigger)."""
    from edge.mavlink import CameraComponent, MavlinkError, MavlinkLink, Telemetry, TimesyncFilter
    from edge.mavlink.capture_log import CaptureLog, CaptureLogError
    from edge.pose import PoseBuffer, quat_from_euler
    from edge.security.mavlink_signing import MavlinkSigning

    m = cfg.mavlink
    file_url = file_url_for(cfg)
    try:
        captures = CaptureLog(capture_log_path(cfg), file_url)
    except CaptureLogError as e:
        raise DaemonError(f"{e} ([mavlink] capture_log)") from None
    if captures.recovered:
        log.warning("daemon: %d capture(s) of the last run were never finalised; kept with time and position "
                    "unknown", captures.recovered)
    try:
        # Signing (docs/security.md) is set up on open, before the first byte is sent.
        signing = MavlinkSigning.from_config(m)
        link = MavlinkLink(m.connection, baud=m.baud, source_system=m.system_id, source_component=m.component_id,
                           on_open=[signing.setup] if signing else [])
        link.open()
    except (MavlinkError, ValueError) as e:
        captures.close()
        raise DaemonError(str(e)) from None
    if signing:  # the timestamps survive a restart: saved while messages arrive, and at shutdown
        link.add_handler("*", signing.save_if_due)
    pb = PoseBuffer(maxlen=4096, max_gap_s=1.0)
    telemetry = Telemetry(link, rates_hz=m.rates, timesync_hz=m.timesync_hz, timeout_s=m.telemetry_timeout_s,
                          timesync=TimesyncFilter(max_rtt_ns=int(m.timesync_max_rtt_ms * 1e6)))
    telemetry.on_attitude.append(lambda t, q: t is not None and pb.add_quaternion(t, q))
    telemetry.on_position.append(lambda t, lat, lon, alt, rel: t is not None and pb.add_global(t, lat, lon, alt, rel))
    telemetry.on_local.append(lambda t, x, y, z: t is not None and pb.add_local_ned(t, x, y, z))
    roll, pitch, yaw = (math.radians(a) for a in cfg.camera.mount_rpy_deg)
    component = CameraComponent(link, telemetry, capture_log=captures, healthy=healthy, heartbeat_hz=m.heartbeat_hz,
                                resolution=camera.frame_size, mount_q=tuple(quat_from_euler(roll, pitch, yaw)),
                                pose_at=pb.at, request_capture=request_capture, file_url=file_url,
                                capacity_mib=capacity_mib, pose_wait_s=m.pose_wait_s, resend_hz=m.resend_hz)
    return MavlinkParts(link, signing, telemetry, pb, component)
