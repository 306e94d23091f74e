"""``edge-daemon demo``: the daemon on the built-in sample video and flight log, no hardware.

It writes a real config (``OUT/daemon.toml``), replays ``edge/samples/flight_slice.tlog`` as the
autopilot over UDP loopback, listens as a ground station, runs ``edge-daemon`` as a separate
process exactly as systemd would (stopped with SIGTERM after ``--seconds`` or at the end of the
video), then shows what it selected: a table, ``OUT/keyframes/*.jpg`` and ``OUT/keyframes.json``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from edge.daemon.config import SAMPLE_VIDEO, SAMPLES_DIR

SAMPLE_TLOG = SAMPLES_DIR / "flight_slice.tlog"


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def run_demo(model: Path, out: Path, seconds: float | None = None, video: Path = SAMPLE_VIDEO,
             tlog: Path = SAMPLE_TLOG) -> int:
    from edge.mavlink.ground_station import GroundStation
    from edge.mavlink.recorded_autopilot import RecordedAutopilot
    from edge.outbox import Outbox, OutboxConfig
    from edge.outbox.envelope import decode

    model = Path(model).resolve()
    if not model.is_file():
        print(f"edge-daemon demo: model {model} does not exist", file=sys.stderr)
        return 1
    out = Path(out).resolve()
    if (out / "outbox").exists():
        print(f"edge-daemon demo: {out} holds an earlier run; remove it or pick another --out", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    port = _free_udp_port()
    cfg = out / "daemon.toml"
    cfg.write_text(f"""# Written by `edge-daemon demo`: the built-in sample video as the camera, a replayed flight as the autopilot.
[camera]
source = "{video}"
[model]
path = "{model}"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
[outbox]
root = "{out / 'outbox'}"
vehicle = "demo"
[service]
status_file = "{out / 'status.json'}"
""")
    autopilot = RecordedAutopilot(tlog, f"udpout:127.0.0.1:{port}", loop=True).start()
    gs = GroundStation(f"udpout:127.0.0.1:{port}").start()
    print(f"demo: camera {video.name}, autopilot replaying {tlog.name} on udp {port}, config {cfg}")
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "--config", str(cfg)], env=env)
    try:
        t0 = time.monotonic()
        while proc.poll() is None:
            if seconds is not None and time.monotonic() - t0 > seconds:
                proc.send_signal(signal.SIGTERM)
                break
            time.sleep(0.2)
        rc = proc.wait(timeout=60)
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        time.sleep(0.5)  # the last CAMERA_IMAGE_CAPTURED in flight
        gs.stop()
        autopilot.stop()
    captures = gs.of_type("CAMERA_IMAGE_CAPTURED")
    try:
        status = json.loads((out / "status.json").read_text())
    except (OSError, json.JSONDecodeError):
        status = {}
    kdir = out / "keyframes"
    kdir.mkdir(exist_ok=True)
    rows = []
    with Outbox(OutboxConfig(root=str(out / "outbox"), vehicle="demo")) as box:
        for item in sorted(box.list(), key=lambda it: it.meta.get("frame", 0)):
            meta = item.meta
            jpg = kdir / f"{meta.get('image_index', 0):04d}_frame{meta.get('frame', 0):05d}.jpg"
            jpg.write_bytes(decode(box.read(item.id)).payload)
            rows.append({"image_index": meta.get("image_index"), "frame": meta.get("frame"), "t": meta.get("t"),
                         "reason": meta.get("base_reason"), "sc_quality": meta.get("sc_quality"),
                         "sc_semantic": meta.get("sc_semantic"), "text_fraction": meta.get("text_fraction"),
                         "pose": meta.get("pose"), "outbox_id": item.id, "jpeg": jpg.name})
    (out / "keyframes.json").write_text(json.dumps(rows, indent=1))
    print(f"\n{'idx':>4} {'frame':>6} {'reason':<10} {'quality':>8} {'semantic':>9} {'text%':>6}  pose (lat, lon, rel alt)")
    for r in rows:
        p = r["pose"] or {}
        pose = (f"{p['lat']:.6f}, {p['lon']:.6f}, {p.get('relative_alt', float('nan')):.1f} m"
                if p.get("lat") is not None else "- (no telemetry yet)")
        fmt = (lambda v, spec: format(v, spec) if v is not None else "-")
        print(f"{r['image_index']:>4} {r['frame']:>6} {r['reason'] or '-':<10} {fmt(r['sc_quality'], '8.3f'):>8} "
              f"{fmt(r['sc_semantic'], '9.3f'):>9} "
              f"{fmt(None if r['text_fraction'] is None else 100 * r['text_fraction'], '6.2f'):>6}  {pose}")
    print(f"\ndemo: {status.get('frames', '?')} frames, {status.get('candidates', '?')} candidate windows, "
          f"{len(rows)} keyframes in the outbox ({kdir}), {len(captures)} CAMERA_IMAGE_CAPTURED at the ground "
          f"station, {status.get('camera', {}).get('dropped', '?')} frames dropped, telemetry "
          f"{status.get('telemetry', {}).get('link', '?')}; daemon exit code {rc}")
    return 0 if rc == 0 else 1
