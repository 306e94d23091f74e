"""The daemon's status record: written every 0.5 s to ``[service] status_file``, read by ``edge-daemon status``.

One typed record (:class:`DaemonStatus`) for both sides, so the writer and the reader cannot
disagree about a field. The JSON field names are stable; a status file from an older daemon
(a field missing) still reads, with that field at its default.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from edge.durable import write_atomic

__all__ = ["DaemonStatus", "CameraStatus", "TelemetryStatus", "OutboxStatus", "BudgetStatus", "RadioStatus",
           "LastKeyframe", "show_status",
           "STALE_AFTER_S"]

STALE_AFTER_S = 5.0  # a status file not rewritten for this long belongs to a daemon that is gone


def _from(cls, d: Any):
    """``cls`` from a dict, tolerating missing and unknown keys (older or newer daemons)."""
    if not isinstance(d, dict):
        return None
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class CameraStatus:
    source: str = ""
    kind: str = ""
    connected: bool = False
    captured: int = 0
    dropped: int = 0
    reconnects: int = 0
    ended: bool = False
    last_error: str = ""


@dataclass
class TelemetryStatus:
    link: str = "disabled"          # disabled | waiting | ok | lost
    age_s: float | None = None      # since the autopilot was last heard; None = never
    clock: str = "none"             # timesync | arrival | none
    timesync_samples: int = 0
    autopilot: list | None = None   # [system, component]
    bad_data: int = 0
    captures_sent: int = 0


@dataclass
class OutboxStatus:
    items: int = 0
    bytes: int = 0
    line: str = ""


@dataclass
class RadioStatus:
    """The last RADIO_STATUS the uplink's budget follows (edge.outbox.budget.RadioStatusAdapter)."""

    txbuf: int | None = None        # free transmit buffer, %
    rssi: int | None = None         # local signal strength (SiK scale 0..254)
    slowdown_ms: int = 0            # ArduPilot's stream_slowdown_ms state
    factor: float = 1.0             # the budget's scale now: 1000 / (1000 + slowdown_ms); 1 when stale
    age_s: float | None = None      # since the last RADIO_STATUS; None = never heard
    updates: int = 0


@dataclass
class BudgetStatus:
    rate_bytes_s: float = 0.0       # the uplink's budget now
    base_rate_bytes_s: float = 0.0  # [uplink] rate_bytes_s
    radio: RadioStatus | None = None  # None: the budget does not follow RADIO_STATUS


@dataclass
class LastKeyframe:
    frame: int = 0                  # the selector's frame count (see Keyframe.frame)
    id: str = ""
    score: float = 0.0
    pose: bool = False
    image_index: int | None = None  # the CAMERA_IMAGE_CAPTURED index, when MAVLink is on
    source_frame: int | None = None  # the camera's own frame index (differs from frame once frames drop)


@dataclass
class DaemonStatus:
    pid: int = 0
    state: str = "starting"
    updated_unix: float = 0.0
    config: str = ""
    fps_in: float = 0.0             # what the camera delivers
    fps_processed: float = 0.0      # what the selector took, last 60 frames
    frames: int = 0
    candidates: int = 0
    model_frames: int = 0
    model_calls: int = 0
    selected: int = 0
    stored: int = 0
    store_failed: int = 0
    keyframe_queue: int = 0
    camera: CameraStatus = field(default_factory=CameraStatus)
    telemetry: TelemetryStatus = field(default_factory=TelemetryStatus)
    outbox: OutboxStatus | None = None
    uplink: str | None = None       # the uplink's one-line summary
    budget: BudgetStatus | None = None  # None: no uplink
    threads: int = 0                # inference threads
    cpus: list = field(default_factory=list)
    profile: str = ""
    last_keyframe: LastKeyframe | None = None
    exit_reason: str = ""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DaemonStatus":
        s = _from(cls, d)
        s.camera = _from(CameraStatus, d.get("camera")) or CameraStatus()
        s.telemetry = _from(TelemetryStatus, d.get("telemetry")) or TelemetryStatus()
        s.outbox = _from(OutboxStatus, d.get("outbox"))
        s.last_keyframe = _from(LastKeyframe, d.get("last_keyframe"))
        s.budget = _from(BudgetStatus, d.get("budget"))
        if s.budget is not None:
            s.budget.radio = _from(RadioStatus, s.budget.radio)
        return s

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        # 0644: `edge-daemon status` is for any local user; the unit's UMask=0027 would hide it
        write_atomic(path, json.dumps(self.to_dict(), indent=1, default=str), chmod=0o644)

    @classmethod
    def read(cls, path: Path) -> "DaemonStatus":
        return cls.from_dict(json.loads(path.read_text(encoding="utf-8")))

    def line(self) -> str:
        """One line for sd_notify STATUS= and the journal."""
        tel = self.telemetry
        if tel.link == "disabled":
            link = "mavlink off"
        elif tel.age_s is None:
            link = "mavlink waiting"
        else:
            link = f"mavlink {tel.link} age {tel.age_s:.1f}s"
        stored = self.outbox.items if self.outbox else 0
        return (f"{self.state}: {self.fps_in:.1f} fps in, {self.candidates} candidates, {self.selected} selected, "
                f"queue {self.keyframe_queue}+{stored} outbox, {link}, dropped {self.camera.dropped}")

    def alive(self) -> bool:
        """The process still exists and keeps the file fresh."""
        try:
            os.kill(int(self.pid), 0)
        except (ProcessLookupError, ValueError, OverflowError):
            return False
        except PermissionError:
            pass
        return time.time() - self.updated_unix <= STALE_AFTER_S


def _age(unix: float) -> str:
    return f"{time.time() - unix:.1f} s ago"


def show_status(path: Path, as_json: bool) -> int:
    """``edge-daemon status``: 0 while the daemon runs, 3 when it does not (the last state shown),
    2 for a status file that cannot be read."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        s = DaemonStatus.from_dict(raw)
    except FileNotFoundError:
        print(f"edge-daemon: no status at {path} (not running, or another status_file in its config)",
              file=sys.stderr)
        return 3
    except (OSError, json.JSONDecodeError, TypeError) as e:
        print(f"edge-daemon: error: cannot read status {path}: {e}", file=sys.stderr)
        return 2
    alive = s.alive()
    if as_json:
        raw["alive"] = alive
        print(json.dumps(raw, indent=1))
        return 0 if alive else 3
    state = s.state if alive else f"not running (last state {s.state!r}, {_age(s.updated_unix)})"
    cam, tel = s.camera, s.telemetry
    print(f"edge-daemon pid {s.pid}: {state}")
    print(f"  camera     {cam.kind} {cam.source}: {'connected' if cam.connected else 'NOT connected'}, "
          f"{s.fps_in:.1f} fps, {cam.captured} captured, {cam.dropped} dropped, "
          f"{cam.reconnects} reconnects{', ended' if cam.ended else ''}"
          f"{(', last error: ' + cam.last_error) if cam.last_error else ''}")
    failed = f", {s.store_failed} NOT stored" if s.store_failed else ""
    print(f"  selection  {s.frames} frames, {s.candidates} candidates, {s.selected} selected, "
          f"{s.stored} stored{failed}; {s.threads} threads on CPUs {s.cpus}")
    age = "never heard" if tel.age_s is None else f"last heard {tel.age_s:.1f} s before the status"
    print(f"  telemetry  {tel.link} ({age}), clock {tel.clock}, autopilot {tel.autopilot}, "
          f"{tel.captures_sent} CAMERA_IMAGE_CAPTURED sent, {tel.bad_data} bad packets")
    print(f"  outbox     {s.outbox.line if s.outbox else 'closed'}; keyframe queue {s.keyframe_queue}")
    if s.uplink:
        print(f"  uplink     {s.uplink}")
    radio = s.budget.radio if s.budget else None
    if radio is not None:
        heard = "no RADIO_STATUS yet" if radio.age_s is None else (
            f"txbuf {radio.txbuf} %, rssi {radio.rssi}, slowdown {radio.slowdown_ms} ms, "
            f"{radio.age_s:.1f} s ago")
        print(f"  radio      budget x{radio.factor:.2f} of {s.budget.base_rate_bytes_s / 1000:.1f} kB/s ({heard})")
    if s.last_keyframe:
        k = s.last_keyframe
        print(f"  last       frame {k.frame} score {k.score} → {k.id}{'' if k.pose else ' (no pose)'}")
    if s.exit_reason:
        print(f"  exit       {s.exit_reason}")
    return 0 if alive else 3
