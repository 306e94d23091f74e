"""The daemon: camera → keyframe selection → outbox, with MAVLink telemetry and camera announcements.

Threads and queues::

    camera-reader ──(camera buffer, drop-oldest)──▶ selector ──(keyframe queue, blocking)──▶ writer
                                                      ▲ pose at frame time                  │ outbox.enqueue
    mavlink-reader ─▶ telemetry ─▶ PoseBuffer ────────┘                                     └▶ CAMERA_IMAGE_CAPTURED
    uplink: outbox ─▶ ground, its budget following RADIO_STATUS
    main (this class): signals, sd_notify (READY / WATCHDOG / STATUS), status file, reload, stop

The parts are built by ``edge.daemon.build``; the selector thread is ``selector_loop``, the
writer (metadata and priority policy) ``writer``, the status record ``status``. Backpressure:
frames waiting for the selector are what gets dropped, oldest first, in the camera's bounded
buffer (``[camera] buffer``, counted as ``dropped``); a selected keyframe never is.

Stopping (SIGTERM/SIGINT): capture stops; the selector decides the windows still open with the
frames it has, the writer stores every keyframe in the outbox (durable on return), then MAVLink
and the uplink close — all within ``[service] stop_timeout_s``. SIGHUP re-reads the config:
``[selection]``, ``[model]`` and ``[service] log_level`` apply live; a change elsewhere is reported
as needing a restart and the running values are kept.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from dataclasses import fields, replace
from pathlib import Path

import cv2

from edge.daemon import build
from edge.daemon.build import DaemonError
from edge.daemon.config import ConfigError, DaemonConfig, load_config, preflight
from edge.daemon.selector_loop import SelectorLoop
from edge.daemon.status import (BudgetStatus, CameraStatus, DaemonStatus, OutboxStatus, RadioStatus,
                                TelemetryStatus)
from edge.daemon.writer import KeyframeWriter
from edge.sdnotify import Notifier, watchdog_interval

__all__ = ["Daemon", "DaemonError"]

log = logging.getLogger("edge.daemon")

_STATUS_PERIOD_S = 0.5


class Daemon:
    def __init__(self, config: DaemonConfig, config_path: str | None = None, notifier: Notifier | None = None):
        self.config = config
        self.config_path = config_path
        self.notifier = notifier or Notifier()
        self.state = "starting"
        self.exit_reason = ""
        self.reloads = 0
        self._stop = threading.Event()          # stop everything (signal or end of input)
        self._reload = threading.Event()
        self._keyframes: queue.Queue = queue.Queue(maxsize=config.service.keyframe_queue)
        self._status_warned = False
        self.camera = self.selector = self.segmenter = self.outbox = self.uplink = None
        self.mavlink: build.MavlinkParts | None = None
        self.selector_loop: SelectorLoop | None = None
        self.writer: KeyframeWriter | None = None
        self.inference_threads, self.cpus, self.profile_name = build.resolve_threads(config.service)
        self._buffer_cap = 8

    @property
    def telemetry(self):
        return self.mavlink.telemetry if self.mavlink else None

    # -- set-up ------------------------------------------------------------------------------

    def setup(self) -> None:
        cfg = self.config
        # One OpenCV thread: the selector's per-frame images are small, and OpenCV's pool of
        # workers spinning in sched_yield between them cost the daemon about a fifth of its CPU
        # (perf, 720p30 on 2 cores); ONNX Runtime keeps its own threads for the model.
        cv2.setNumThreads(1)
        self.notifier.extend_timeout(60)  # model load and device open can be slow on a cold board
        if cfg.selection.mode in ("semantic", "full"):
            self.segmenter = build.load_segmenter(cfg.model, self.inference_threads, self.cpus)
            log.info("daemon: model %s (%s, %dx%d), %d threads on CPUs %s%s", cfg.model.path,
                     self.segmenter.info.precision, *self.segmenter.input_size, self.inference_threads, self.cpus,
                     f", profile {self.profile_name}" if self.profile_name else "")
        self.outbox = build.open_outbox(cfg)
        self.uplink = build.build_uplink(cfg, self.outbox)
        self.camera = build.open_camera(cfg.camera)
        self.selector = build.build_selector(cfg.selection, self.segmenter, self.camera.native_fps)
        self._buffer_cap = build.buffer_cap(self.camera)
        self.camera.buffer = cfg.camera.buffer or build.auto_buffer(self.camera, self.segmenter, cfg.selection,
                                                                    self._buffer_cap)
        if cfg.mavlink.enabled:
            self.mavlink = build.open_mavlink(cfg, self.camera, self.healthy, self._request_capture,
                                              self._outbox_room_mib)
            if self.uplink is not None and self.uplink.radio is not None:
                build.feed_radio_status(self.mavlink.link, self.uplink.radio)
        self.selector_loop = SelectorLoop(self.camera, self.selector, self._keyframes, cpus=self.cpus,
                                          pose_at=self._pose_at, on_drops=self._grow_buffer)
        self.writer = KeyframeWriter(self._keyframes, self.outbox,
                                     self.mavlink.camera_component if self.mavlink else None, self.telemetry,
                                     segmenter=lambda: self.segmenter)

    def _grow_buffer(self) -> None:
        """Auto buffer only: the camera dropped frames, so give it more room, up to the cap."""
        cam = self.camera
        if self.config.camera.buffer or cam.buffer >= self._buffer_cap:
            return
        cam.buffer = build.grown_buffer(cam.buffer, self._buffer_cap)
        log.warning("daemon: the selector fell behind (%d frames dropped so far); camera buffer grown to %d",
                    cam.stats.dropped, cam.buffer)

    def _request_capture(self) -> bool:
        """The operator's trigger (MAVLink IMAGE_START_CAPTURE): a keyframe now, if frames flow."""
        return self.healthy() and self.selector_loop.request_capture()

    def _outbox_room_mib(self) -> float:
        """Room left in the outbox (CAMERA_CAPTURE_STATUS.available_capacity)."""
        try:
            ob = self.outbox.stats()
        except Exception:  # closed during shutdown
            return float("nan")
        return max(0.0, (ob.max_bytes - ob.bytes) / 2**20)

    def _pose_at(self, t: float):
        tel = self.telemetry
        if tel is None or tel.state() != "ok":
            return None  # telemetry lost: the visual trigger carries on without poses
        return self.mavlink.pose_buffer.at(t)

    # -- health and status -------------------------------------------------------------------

    def frames_flowing(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        last = self.selector_loop.last_frame_mono if self.selector_loop else 0.0
        return last > 0 and now - last <= self.config.service.stall_s

    def _workers(self) -> list:
        return [w for w in (self.selector_loop, self.writer) if w is not None]

    def healthy(self) -> bool:
        return (self.selector_loop is not None and self.selector_loop.error is None and self.frames_flowing()
                and all(w.alive for w in self._workers()))

    def status(self) -> DaemonStatus:
        now = time.monotonic()
        cam = self.camera.stats if self.camera else None
        tel, mav = self.telemetry, self.mavlink
        try:
            ob = self.outbox.stats() if self.outbox else None
        except Exception:  # closed during shutdown
            ob = None
        sel = self.selector_loop.selector if self.selector_loop else self.selector
        counters = self.writer.counters if self.writer else None
        age = tel.age(now) if tel else None
        return DaemonStatus(
            pid=os.getpid(), state=self.state, updated_unix=time.time(), config=self.config.source,
            fps_in=round(cam.fps, 2) if cam else 0.0,
            fps_processed=round(self.selector_loop.processed_fps(), 2) if self.selector_loop else 0.0,
            frames=self.selector_loop.frames if self.selector_loop else 0,
            candidates=sel.base_count if sel else 0, model_frames=sel.model_frames if sel else 0,
            model_calls=sel.model_calls if sel else 0,
            selected=counters.selected if counters else 0, stored=counters.stored if counters else 0,
            store_failed=counters.store_failed if counters else 0, keyframe_queue=self._keyframes.qsize(),
            camera=CameraStatus(source=str(self.config.camera.source), kind=self.camera.kind if self.camera else "",
                                connected=cam.connected if cam else False, captured=cam.captured if cam else 0,
                                dropped=cam.dropped if cam else 0, reconnects=cam.reconnects if cam else 0,
                                ended=cam.ended if cam else False, last_error=cam.last_error if cam else ""),
            telemetry=TelemetryStatus(
                link=tel.state(now) if tel else "disabled", age_s=None if age is None else round(age, 2),
                clock=tel.clock_source if tel else "none", timesync_samples=tel.timesync.samples if tel else 0,
                autopilot=list(tel.autopilot) if tel and tel.autopilot else None,
                bad_data=mav.link.stats.bad_data if mav else 0,
                captures_sent=mav.camera_component.sent_captures if mav else 0),
            outbox=None if ob is None else OutboxStatus(items=ob.items, bytes=ob.bytes, line=ob.line()),
            uplink=self.uplink.stats.line() if self.uplink else None, budget=self._budget_status(now),
            threads=self.inference_threads, cpus=self.cpus, profile=self.profile_name,
            last_keyframe=self.writer.last if self.writer else None, exit_reason=self.exit_reason,
        )

    def _budget_status(self, now: float) -> BudgetStatus | None:
        up = self.uplink
        if up is None:
            return None
        r = up.radio
        radio = None if r is None else RadioStatus(
            txbuf=r.txbuf, rssi=r.rssi, slowdown_ms=r.slowdown_ms, factor=round(r.factor(now), 4),
            age_s=None if r.last_update is None else round(now - r.last_update, 2), updates=r.updates)
        return BudgetStatus(rate_bytes_s=round(up.stats.rate_bytes_s, 1), base_rate_bytes_s=up.config.rate_bytes_s,
                            radio=radio)

    def _publish_status(self) -> None:
        s = self.status()
        self.notifier.status(s.line())
        path = Path(self.config.service.status_file)
        try:
            s.write(path)
        except OSError as e:
            if not self._status_warned:
                log.warning("daemon: cannot write status file %s: %s", path, e.strerror)
                self._status_warned = True

    # -- reload ------------------------------------------------------------------------------

    def _do_reload(self) -> None:
        self.notifier.reloading()
        if not self.config_path:
            log.warning("daemon: reload: running on built-in defaults (no config file); nothing to reload")
            self.notifier.ready()
            return
        try:
            new = load_config(self.config_path)
            preflight(new)
        except ConfigError as e:
            log.error("daemon: reload refused, keeping the running config: %s", e)
            self.notifier.ready()
            return
        old = self.config
        needs_restart = [n for n in ("camera", "mavlink", "outbox", "uplink") if getattr(new, n) != getattr(old, n)]
        svc_changed = [f.name for f in fields(new.service)
                       if f.name != "log_level" and getattr(new.service, f.name) != getattr(old.service, f.name)]
        if svc_changed:
            needs_restart.append("service (" + ", ".join(svc_changed) + ")")
        if needs_restart:
            log.warning("daemon: reload: [%s] changed and needs a restart (systemctl restart edge-daemon); "
                        "keeping the running values there", "], [".join(needs_restart))
        try:
            if new.model != old.model or new.selection != old.selection:
                seg = (build.load_segmenter(new.model, self.inference_threads, self.cpus)
                       if new.selection.mode in ("semantic", "full") else None)
                sel = build.build_selector(new.selection, seg, self.camera.native_fps)
                self.segmenter = seg or self.segmenter
                self.selector_loop.replace_selector(sel)
                self.config = old = replace(old, model=new.model, selection=new.selection)
                log.info("daemon: reload: selection %s with model %s", new.selection.mode, new.model.path)
        except DaemonError as e:
            log.error("daemon: reload refused, keeping the running model and selection: %s", e)
        if new.service.log_level != old.service.log_level:
            logging.getLogger().setLevel(new.service.log_level.upper())
            self.config = replace(old, service=replace(old.service, log_level=new.service.log_level))
        self.reloads += 1
        self.notifier.ready()

    # -- running -----------------------------------------------------------------------------

    def request_stop(self, reason: str = "") -> None:
        if reason and not self.exit_reason:
            self.exit_reason = reason
        self._stop.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, lambda s, f: self.request_stop("SIGTERM"))
        signal.signal(signal.SIGINT, lambda s, f: self.request_stop("SIGINT"))
        signal.signal(signal.SIGHUP, lambda s, f: self._reload.set())

    def run(self) -> int:
        """Start everything, supervise until stopped, shut down cleanly. Returns the exit code."""
        cfg = self.config
        self.camera.start()
        if self.mavlink is not None:
            self.mavlink.link.start()
            self.mavlink.telemetry.start()
            self.mavlink.camera_component.start()
        if self.uplink is not None:
            self.uplink.start()
        self.selector_loop.start()
        self.writer.start()
        self.state = "waiting for first frame"
        wd = watchdog_interval()
        ready = False
        next_status = next_wd = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if not ready and self.selector_loop.frames > 0:
                ready = True
                self.state = "running"
                log.info("daemon: running (%s camera %s, mavlink %s)", self.camera.kind, cfg.camera.source,
                         cfg.mavlink.connection if self.mavlink else "off")
                self.notifier.ready(self.status().line())
            if ready:
                self.state = "running" if self.frames_flowing(now) else "stalled (no frames)"
            if self._reload.is_set():
                self._reload.clear()
                self._do_reload()
            if wd and now >= next_wd and self.healthy():
                self.notifier.watchdog()
                next_wd = now + wd
            if now >= next_status:
                self._publish_status()
                next_status = now + _STATUS_PERIOD_S
            if not self.selector_loop.alive:
                if self.selector_loop.error:
                    self.exit_reason = self.selector_loop.error
                    break
                if self.selector_loop.ended and not self.exit_reason:
                    self.exit_reason = "camera ended"
                if cfg.service.exit_when_camera_ends or not self.camera.finished:
                    break
            self._stop.wait(0.05)
        return self.shutdown()

    def shutdown(self) -> int:
        t_end = time.monotonic() + self.config.service.stop_timeout_s
        self.state = "stopping"
        self.notifier.stopping(f"stopping ({self.exit_reason or 'requested'})")
        log.info("daemon: stopping (%s)", self.exit_reason or "requested")
        self._stop.set()
        if self.selector_loop is not None:
            self.selector_loop.request_stop()  # decides the open windows, queues END (joined below)
        if self.camera is not None:
            self.camera.stop(timeout=2.0)
        for w in self._workers():
            w.join(max(0.1, t_end - time.monotonic() - 1.0))
        unfinished = [w.thread_name for w in self._workers() if w.alive]
        if self.uplink is not None:
            self.uplink.stop(timeout=max(0.1, min(3.0, t_end - time.monotonic() - 0.5)))
        if self.mavlink is not None:
            self.mavlink.camera_component.stop()
            self.mavlink.telemetry.stop()
        self.state = "stopped"
        self._publish_status()
        if self.mavlink is not None:
            self.mavlink.link.stop()
            if self.mavlink.signing:
                self.mavlink.signing.save()  # after the last message: a replay of any of them is refused
            self.mavlink.camera_component.log.close()
        if self.outbox is not None and not unfinished:
            self.outbox.close()
        if unfinished:
            log.error("daemon: %s did not finish within %.0f s", ", ".join(unfinished),
                      self.config.service.stop_timeout_s)
            return 1
        error = self.selector_loop.error if self.selector_loop else None
        if error:
            log.error("daemon: %s", error)
            return 1
        frames = self.selector_loop.frames if self.selector_loop else 0
        stored = self.writer.counters.stored if self.writer else 0
        log.info("daemon: stopped: %d frames, %d keyframes stored", frames, stored)
        return 0
