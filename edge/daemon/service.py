"""The daemon: camera → keyframe selection → outbox, with MAVLink telemetry and camera announcements.

Threads and queues::

    camera-reader ──(camera buffer, drop-oldest)──▶ selector ──(keyframe queue, blocking)──▶ writer
                                                      ▲ pose at frame time                  │ outbox.enqueue
    mavlink-reader ─▶ telemetry ─▶ PoseBuffer ────────┘                                     └▶ CAMERA_IMAGE_CAPTURED
    main: signals, sd_notify (READY / WATCHDOG / STATUS), status file

Backpressure policy: a selected keyframe is never dropped. The keyframe queue between the
selector and the writer blocks when full, which stalls the selector; frames waiting for the
selector (candidates) are what gets dropped, oldest first, in the camera's bounded buffer
(``[camera] buffer``), and counted as ``dropped`` in the status. The selector itself keeps at
most ``[selection] max_window`` frames.

Inference runs in the selector thread: ONNX Runtime's ``threads`` intra-op workers (from
``[service] threads``, else the target profile's ``threads``, else 2), pinned with the selector
thread to ``[service] cpus`` (default: the last ``threads`` CPUs this process may use, which leaves
CPU 0 to capture, telemetry and the flight stack's helpers on a 4-core board).

Stopping (SIGTERM/SIGINT): capture stops; the selector decides the windows still open with the
frames it has (``KeyframeSelector.finish``), the writer stores every keyframe in the outbox
(durable on return), then MAVLink and the uplink close — all within ``[service] stop_timeout_s``.
SIGHUP re-reads the config: ``[selection]``, ``[model]`` and ``[service] log_level`` apply live;
a change elsewhere is reported as needing a restart and the running values are kept.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

from edge.camera import Camera, CameraError
from edge.daemon.config import ConfigError, DaemonConfig, load_config, preflight
from edge.durable import write_atomic
from edge.sdnotify import Notifier, watchdog_interval

__all__ = ["Daemon", "DaemonError"]

log = logging.getLogger("edge.daemon")

_STATUS_PERIOD_S = 0.5
_SENTINEL = object()
_AUTO_BUFFER_MAX_BYTES = 256 << 20   # frames held for the selector, at most (MemoryHigh is 700M)


class DaemonError(RuntimeError):
    """Start-up failure with a one-line reason (the CLI prints it and exits 1)."""


@dataclass
class _Counters:
    frames: int = 0
    selected: int = 0
    stored: int = 0
    store_failed: int = 0
    reloads: int = 0


class Daemon:
    def __init__(self, config: DaemonConfig, config_path: str | None = None, notifier: Notifier | None = None):
        self.config = config
        self.config_path = config_path
        self.notifier = notifier or Notifier()
        self.counters = _Counters()
        self.state = "starting"
        self.exit_reason = ""
        self._stop = threading.Event()          # stop everything (signal or end of input)
        self._reload = threading.Event()
        self._pending_selector = None           # swapped in by the selector thread (SIGHUP)
        self._kf_queue: queue.Queue = queue.Queue(maxsize=config.service.keyframe_queue)
        self._last_frame_mono = 0.0
        self._fps_times: list[float] = []
        self._threads: list[threading.Thread] = []
        self._worker_error: str | None = None
        self.camera: Camera | None = None
        self.selector = None
        self.segmenter = None
        self.outbox = None
        self.uplink = None
        self.link = None
        self.telemetry = None
        self.camera_component = None
        self.pose_buffer = None
        self.last_keyframe: dict | None = None
        self.threads, self.cpus, self.profile_name = self._threads_and_cpus()
        self._buffer_cap = 8

    # -- set-up ------------------------------------------------------------------------------

    def _threads_and_cpus(self) -> tuple[int, list[int], str]:
        svc = self.config.service
        threads, name = svc.threads, ""
        if svc.profile:
            from edge.target import load_target  # validated at config load

            target = load_target(svc.profile)
            name = target.name
            threads = threads or target.threads
        threads = threads or 2
        allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        cpus = list(svc.cpus) or allowed[-threads:]
        return threads, cpus, name

    def _pin_current_thread(self) -> None:
        if self.cpus and hasattr(os, "sched_setaffinity"):
            try:
                os.sched_setaffinity(0, self.cpus)  # Linux: pid 0 = the calling thread only
            except OSError as e:
                log.warning("daemon: cannot pin to CPUs %s: %s", self.cpus, e.strerror)

    def _load_segmenter(self, model_cfg: dict):
        from edge.segmenter import Segmenter, SegmenterError

        # ORT creates its worker threads inside the constructor; they inherit this thread's
        # CPU mask, so pin while building the session and restore afterwards.
        saved = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        self._pin_current_thread()
        try:
            return Segmenter(model_cfg.path, intra_op_threads=self.threads, inter_op_threads=1,
                             spinning=False, target_class=model_cfg.target_class)
        except SegmenterError as e:
            raise DaemonError(str(e)) from None
        finally:
            if saved is not None:
                os.sched_setaffinity(0, saved)

    def _build_selector(self, sel, segmenter, fps: float):
        from edge.keyframes import KeyframeSelector

        try:
            return KeyframeSelector(sel.selector_config(fps), segmenter if sel.mode in ("semantic", "full") else None,
                                    profile=False)
        except ValueError as e:
            raise DaemonError(f"selection: {e}") from None

    def setup(self) -> None:
        cfg = self.config
        self.notifier.extend_timeout(60)  # model load and device open can be slow on a cold board
        if cfg.selection.mode in ("semantic", "full"):
            self.segmenter = self._load_segmenter(cfg.model)
            log.info("daemon: model %s (%s, %dx%d), %d threads on CPUs %s%s", cfg.model.path,
                     self.segmenter.info.precision, *self.segmenter.input_size, self.threads, self.cpus,
                     f", profile {self.profile_name}" if self.profile_name else "")
        from edge.outbox import Outbox, OutboxError

        try:
            self.outbox = Outbox(cfg.outbox)
        except (OutboxError, ValueError) as e:
            raise DaemonError(str(e)) from None
        if cfg.uplink.transport:
            from edge.outbox import Uplink, make_transport

            self.uplink = Uplink(self.outbox, make_transport(cfg.uplink.transport, cfg.uplink.settings),
                                 cfg.uplink.config)
        c = cfg.camera
        try:
            self.camera = Camera(c.source, rate=c.rate, loop=c.loop, buffer=c.buffer or 8,
                                 width=c.width, height=c.height, fps=c.fps, backoff_max_s=c.backoff_max_s)
            self.camera.open()
        except CameraError as e:
            raise DaemonError(str(e)) from None
        self.selector = self._build_selector(cfg.selection, self.segmenter, self.camera.native_fps)
        w, h = self.camera.frame_size
        self._buffer_cap = max(8, _AUTO_BUFFER_MAX_BYTES // max(1, (w or 1280) * (h or 720) * 3))
        self.camera.buffer = c.buffer or self._auto_buffer()
        if cfg.mavlink.enabled:
            self._setup_mavlink()

    def _auto_buffer(self) -> int:
        """Frames the camera buffer must hold so the selector's longest stall loses none.

        The selector stops taking frames while one candidate window goes through the model
        (up to ⌈max_window / 3⌉ frames in one batch). That call is timed here on frames of the
        camera's size — which also warms ONNX Runtime up — and the buffer sized for 1.5× the
        frames arriving meanwhile, plus 4.
        """
        fps = self.config.selection.fps or self.camera.native_fps or self.camera.fps_request or 30.0
        if self.segmenter is None:
            return 8
        import numpy as np

        w, h = self.camera.frame_size
        w, h = (w, h) if w and h else (self.camera.width or 1280, self.camera.height or 720)
        q = -(-self.config.selection.max_window // 3)
        frames = [np.full((h, w, 3), 127, np.uint8)] * q
        self.segmenter.run(self.segmenter.prepare(frames[:1]))  # first call allocates: not timed
        t0 = time.perf_counter()
        self.segmenter.masks_from_logits(self.segmenter.run(self.segmenter.prepare(frames)))
        stall = time.perf_counter() - t0
        n = int(np.ceil(stall * fps * 1.5)) + 4
        cap_n = self._buffer_cap
        if n > cap_n:
            log.warning("daemon: a model window takes %.2f s; the camera buffer is capped at %d frames "
                        "(%d MiB): frames will be dropped while the model runs (fewer [service] threads "
                        "elsewhere, a smaller [selection] max_window or a faster model helps)",
                        stall, cap_n, _AUTO_BUFFER_MAX_BYTES >> 20)
            n = cap_n
        log.info("daemon: one %d-frame model window takes %.2f s: camera buffer %d frames (%.0f MiB at %dx%d)",
                 q, stall, n, n * w * h * 3 / 2**20, w, h)
        return n

    def _grow_buffer(self) -> None:
        """Auto buffer only: the camera dropped frames (a model call ran longer than at start,
        e.g. the CPU got busier), so give it room for half as many again, up to the cap."""
        cam = self.camera
        if self.config.camera.buffer or cam.buffer >= self._buffer_cap:
            return
        new = min(self._buffer_cap, max(cam.buffer + 4, int(cam.buffer * 1.5)))
        cam.buffer = new
        log.warning("daemon: the selector fell behind (%d frames dropped so far); camera buffer grown to %d",
                    cam.stats.dropped, new)

    def _setup_mavlink(self) -> None:
        from edge.mavlink import CameraComponent, MavlinkError, MavlinkLink, Telemetry, TimesyncFilter
        from edge.pose import PoseBuffer

        m = self.config.mavlink
        try:
            from edge.security.mavlink_signing import MavlinkSigning

            # Signing (docs/security.md) is set up on open, before the first byte is sent.
            self.signing = MavlinkSigning.from_config(m)
            self.link = MavlinkLink(m.connection, baud=m.baud, source_system=m.system_id,
                                    source_component=m.component_id,
                                    on_open=[self.signing.setup] if self.signing else [])
            self.link.open()
        except (MavlinkError, ValueError) as e:
            raise DaemonError(str(e)) from None
        self.pose_buffer = PoseBuffer(maxlen=4096, max_gap_s=1.0)
        self.telemetry = Telemetry(self.link, rates_hz=m.rates, timesync_hz=m.timesync_hz,
                                   timeout_s=m.telemetry_timeout_s,
                                   timesync=TimesyncFilter(max_rtt_ns=int(m.timesync_max_rtt_ms * 1e6)))
        pb = self.pose_buffer
        self.telemetry.on_attitude.append(lambda t, q: t is not None and pb.add_quaternion(t, q))
        self.telemetry.on_position.append(
            lambda t, lat, lon, alt, rel: t is not None and pb.add_global(t, lat, lon, alt, rel))
        self.telemetry.on_local.append(lambda t, x, y, z: t is not None and pb.add_local_ned(t, x, y, z))
        import math

        from edge.pose import quat_from_euler

        frame = self.camera.frame_size
        roll, pitch, yaw = (math.radians(a) for a in self.config.camera.mount_rpy_deg)
        self.camera_component = CameraComponent(
            self.link, self.telemetry, healthy=self.healthy, heartbeat_hz=m.heartbeat_hz,
            next_index=self.outbox.stats().counters.get("enqueued", 0), resolution=frame,
            mount_q=tuple(quat_from_euler(roll, pitch, yaw)))

    # -- health ------------------------------------------------------------------------------

    def frames_flowing(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return self._last_frame_mono > 0 and now - self._last_frame_mono <= self.config.service.stall_s

    def healthy(self) -> bool:
        return self._worker_error is None and self.frames_flowing() \
            and all(t.is_alive() for t in self._threads)

    def fps_in(self) -> float:
        """Frames per second the selector took over its last 60 frames (bursts after a model call)."""
        ts = self._fps_times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def status(self) -> dict:
        now = time.monotonic()
        cam = self.camera.stats if self.camera else None
        tel = self.telemetry
        age = tel.age(now) if tel else None
        link = tel.state(now) if tel else "disabled"
        ob = None
        try:
            ob = self.outbox.stats() if self.outbox else None
        except Exception:  # closed during shutdown
            ob = None
        sel = self.selector
        s = {
            "pid": os.getpid(),
            "state": self.state,
            "updated_unix": time.time(),
            "config": self.config.source,
            "fps_in": round(cam.fps, 2) if cam else 0.0,          # what the camera delivers
            "fps_processed": round(self.fps_in(), 2),            # what the selector took, last 60 frames
            "frames": self.counters.frames,
            "candidates": sel.base_count if sel else 0,
            "model_frames": sel.model_frames if sel else 0,
            "model_calls": sel.model_calls if sel else 0,
            "selected": self.counters.selected,
            "stored": self.counters.stored,
            "store_failed": self.counters.store_failed,
            "keyframe_queue": self._kf_queue.qsize(),
            "camera": {"source": str(self.config.camera.source), "kind": self.camera.kind if self.camera else "",
                       "connected": cam.connected if cam else False, "captured": cam.captured if cam else 0,
                       "dropped": cam.dropped if cam else 0, "reconnects": cam.reconnects if cam else 0,
                       "ended": cam.ended if cam else False, "last_error": cam.last_error if cam else ""},
            "telemetry": {"link": link, "age_s": None if age is None else round(age, 2),
                          "clock": tel.clock_source if tel else "none",
                          "timesync_samples": tel.timesync.samples if tel else 0,
                          "autopilot": list(tel.autopilot) if tel and tel.autopilot else None,
                          "bad_data": self.link.stats.bad_data if self.link else 0,
                          "captures_sent": self.camera_component.sent_captures if self.camera_component else 0},
            "outbox": None if ob is None else {"items": ob.items, "bytes": ob.bytes, "line": ob.line()},
            "uplink": self.uplink.stats.line() if self.uplink else None,
            "threads": self.threads, "cpus": self.cpus, "profile": self.profile_name,
            "last_keyframe": self.last_keyframe,
            "exit_reason": self.exit_reason,
        }
        return s

    def status_line(self, s: dict | None = None) -> str:
        s = s or self.status()
        tel = s["telemetry"]
        if tel["link"] == "disabled":
            link = "mavlink off"
        elif tel["age_s"] is None:
            link = "mavlink waiting"
        else:
            link = f"mavlink {tel['link']} age {tel['age_s']:.1f}s"
        depth = s["keyframe_queue"] + (s["outbox"]["items"] if s["outbox"] else 0)
        return (f"{s['state']}: {s['fps_in']:.1f} fps in, {s['candidates']} candidates, {s['selected']} selected, "
                f"queue {s['keyframe_queue']}+{depth - s['keyframe_queue']} outbox, {link}, "
                f"dropped {s['camera']['dropped']}")

    def _publish_status(self) -> None:
        s = self.status()
        self.notifier.status(self.status_line(s))
        path = Path(self.config.service.status_file)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # 0644: `edge-daemon status` is for any local user; the unit's UMask=0027 would hide it
            write_atomic(path, json.dumps(s, indent=1, default=str), chmod=0o644)
        except OSError as e:
            if not getattr(self, "_status_warned", False):
                log.warning("daemon: cannot write status file %s: %s", path, e.strerror)
                self._status_warned = True

    # -- worker threads ----------------------------------------------------------------------

    def _pose_at(self, t: float):
        if self.telemetry is None or self.telemetry.state() != "ok":
            return None  # telemetry lost: the visual trigger carries on without poses
        return self.pose_buffer.at(t)

    def _emit(self, keyframes) -> None:
        for kf in keyframes:
            self._kf_queue.put(kf)  # blocks when full: never drop a selected keyframe

    def _selector_loop(self) -> None:
        self._pin_current_thread()
        seen_dropped = 0
        try:
            while not self._stop.is_set():
                if self._pending_selector is not None:
                    old, self.selector, self._pending_selector = self.selector, self._pending_selector, None
                    self._emit(old.finish())
                f = self.camera.read(timeout=0.2)
                if f is None:
                    if self.camera.finished:
                        self.exit_reason = "camera ended"
                        log.info("daemon: camera source ended after %d frames", self.counters.frames)
                        break
                    continue
                if self.camera.stats.dropped > seen_dropped:
                    seen_dropped = self.camera.stats.dropped
                    self._grow_buffer()
                kfs = self.selector.push(f.image, f.t, self._pose_at(f.t))
                now = time.monotonic()
                self.counters.frames += 1
                self._last_frame_mono = now
                self._fps_times.append(now)
                if len(self._fps_times) > 60:
                    del self._fps_times[:-60]
                self._emit(kfs)
            self._emit(self.selector.finish())  # in-flight windows: decide with the frames there are
        except Exception as e:
            self._worker_error = f"selector: {type(e).__name__}: {e}"
            log.exception("daemon: selector thread failed")
        finally:
            self._kf_queue.put(_SENTINEL)

    def _writer_loop(self) -> None:
        from edge.outbox import OutboxError

        while True:
            kf = self._kf_queue.get()
            if kf is _SENTINEL:
                return
            self.counters.selected += 1
            meta = kf.to_dict()
            cam = self.camera_component
            if cam is not None:
                meta["image_index"] = cam.next_index
            if self.segmenter is not None:
                meta["model"] = self.segmenter.info.metadata.get("model_hash", Path(self.segmenter.info.path).name)
            if self.telemetry is not None:
                meta["time_utc_us"] = self.telemetry.utc_us_at(kf.t)
                meta["telemetry"] = self.telemetry.state()
            priority = kf.sc_semantic if kf.sc_semantic is not None else (kf.sc_quality or 0.0)
            try:
                res = self.outbox.enqueue(kf.image, meta, priority)
            except (OutboxError, ValueError) as e:
                self.counters.store_failed += 1
                log.error("daemon: keyframe %d not stored: %s", kf.frame, e)
                continue
            except Exception as e:  # a bug must not stop the writer: the selector would block on a full queue
                self.counters.store_failed += 1
                log.exception("daemon: keyframe %d not stored: %s: %s", kf.frame, type(e).__name__, e)
                continue
            if res.stored:
                self.counters.stored += 1
            if cam is not None:
                cam.image_captured(kf.t, kf.pose, file_url=f"outbox:{res.id}", ok=res.stored)
            self.last_keyframe = {"frame": kf.frame, "id": res.id, "score": round(float(priority), 4),
                                  "pose": kf.pose is not None, "image_index": meta.get("image_index")}
            log.info("daemon: keyframe frame %d (%s, score %.3f) → outbox %s%s", kf.frame, kf.base_reason,
                     priority, res.id, "" if kf.pose is not None else " (no pose)")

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
        needs_restart = [n for n in ("camera", "mavlink", "outbox", "uplink")
                         if getattr(new, n) != getattr(old, n)]
        svc_changed = [f.name for f in fields(new.service)
                       if f.name != "log_level" and getattr(new.service, f.name) != getattr(old.service, f.name)]
        if svc_changed:
            needs_restart.append("service (" + ", ".join(svc_changed) + ")")
        if needs_restart:
            log.warning("daemon: reload: [%s] changed and needs a restart (systemctl restart edge-daemon); "
                        "keeping the running values there", "], [".join(needs_restart))
        try:
            if new.model != old.model or new.selection != old.selection:
                seg = self._load_segmenter(new.model) if new.selection.mode in ("semantic", "full") else None
                sel = self._build_selector(new.selection, seg, self.camera.native_fps)
                self.segmenter = seg or self.segmenter
                self._pending_selector = sel
                self.config = old = replace(old, model=new.model, selection=new.selection)
                log.info("daemon: reload: selection %s with model %s", new.selection.mode, new.model.path)
        except DaemonError as e:
            log.error("daemon: reload refused, keeping the running model and selection: %s", e)
        if new.service.log_level != old.service.log_level:
            logging.getLogger().setLevel(new.service.log_level.upper())
            self.config = replace(old, service=replace(old.service, log_level=new.service.log_level))
        self.counters.reloads += 1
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
        if self.link is not None:
            self.link.start()
            self.telemetry.start()
            self.camera_component.start()
        if self.uplink is not None:
            self.uplink.start()
        self._threads = [threading.Thread(target=self._selector_loop, name="selector", daemon=True),
                         threading.Thread(target=self._writer_loop, name="writer", daemon=True)]
        for t in self._threads:
            t.start()
        self.state = "waiting for first frame"
        wd = watchdog_interval()
        ready = False
        next_status = next_wd = 0.0
        selector_thread = self._threads[0]
        while not self._stop.is_set():
            now = time.monotonic()
            if not ready and self.counters.frames > 0:
                ready = True
                self.state = "running"
                log.info("daemon: running (%s camera %s, mavlink %s)", self.camera.kind, cfg.camera.source,
                         cfg.mavlink.connection if self.link else "off")
                self.notifier.ready(self.status_line())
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
            if not selector_thread.is_alive():
                if self._worker_error:
                    self.exit_reason = self._worker_error
                    break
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
        if self.camera is not None:
            self.camera.stop(timeout=2.0)
        for t in self._threads:
            t.join(max(0.1, t_end - time.monotonic() - 1.0))
        unfinished = [t.name for t in self._threads if t.is_alive()]
        if self.uplink is not None:
            self.uplink.stop(timeout=max(0.1, min(3.0, t_end - time.monotonic() - 0.5)))
        if self.camera_component is not None:
            self.camera_component.stop()
        if self.telemetry is not None:
            self.telemetry.stop()
        self.state = "stopped"
        self._publish_status()
        if self.link is not None:
            self.link.stop()
        if self.outbox is not None and not unfinished:
            self.outbox.close()
        if unfinished:
            log.error("daemon: %s did not finish within %.0f s", ", ".join(unfinished),
                      self.config.service.stop_timeout_s)
            return 1
        if self._worker_error:
            log.error("daemon: %s", self._worker_error)
            return 1
        log.info("daemon: stopped: %d frames, %d keyframes stored", self.counters.frames, self.counters.stored)
        return 0
