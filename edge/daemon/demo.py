"""``edge-daemon demo``: the daemon on the built-in sample video and flight log, no hardware.

It writes a real config (``OUT/daemon.toml``), replays ``edge/samples/flight_slice.tlog`` as the
autopilot over UDP loopback, listens as a ground station, starts ``edge-ground`` beside it (a
token for the drone and one for the viewer, made by ``edge-keygen``; the store in ``OUT/ground``),
runs ``edge-daemon`` as a separate process exactly as systemd would (stopped with SIGTERM after
``--seconds`` or at the end of the video), its uplink sending each keyframe to the ground over
HTTP, then shows what reached the ground: a table, ``OUT/keyframes/*.jpg``, ``OUT/keyframes.json``
and the viewer's URL. From a terminal the ground keeps serving the viewer until Ctrl-C.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from edge.daemon.config import SAMPLE_VIDEO, SAMPLES_DIR

SAMPLE_TLOG = SAMPLES_DIR / "flight_slice.tlog"


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DemoGround:
    """edge-ground beside the daemon, as its own process: HTTP on a loopback port, the drone's
    token and a viewer token (``edge-keygen token``) in ``OUT/secrets``, the store in ``OUT/ground``."""

    def __init__(self, out: Path):
        from edge.security import keygen

        secrets_dir = out / "secrets"
        secrets_dir.mkdir(mode=0o700)
        self.drone_token_file = secrets_dir / "drone-token"
        tokens, viewers = secrets_dir / "ground-tokens", secrets_dir / "viewer-tokens"
        for argv in (["token", "--vehicle", "demo", str(self.drone_token_file), "--ground-file", str(tokens)],
                     ["token", "--vehicle", "viewer", str(secrets_dir / "viewer-token"), "--ground-file", str(viewers)]):
            if keygen.main(argv) != 0:
                raise RuntimeError("edge-keygen failed")
        self.viewer_token = (secrets_dir / "viewer-token").read_text().strip()
        self.port = _free_tcp_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.url = f"{self.base}/v1/keyframes"
        self.args = ["-o", str(out / "ground"), "--http", f"127.0.0.1:{self.port}", "--token-file", str(tokens),
                     "--viewer-token-file", str(viewers)]
        self.log = out / "ground.log"
        self.proc: subprocess.Popen | None = None

    @property
    def viewer_url(self) -> str:
        # The token rides in the fragment, which the browser never sends to a server (or a log).
        return f"{self.base}/viewer/#token={self.viewer_token}"

    def start(self) -> "DemoGround":
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "ground", *self.args], stdout=subprocess.PIPE,
                                         stderr=log, text=True)
        line = self.proc.stdout.readline()
        if "ready" not in line:
            self.stop()
            raise RuntimeError(f"edge-ground did not start (see {self.log}): {line.strip()!r}")
        return self

    def get(self, path: str) -> bytes:
        req = urllib.request.Request(self.base + path, headers={"Authorization": f"Bearer {self.viewer_token}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.read()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc = None


def _drain_rest(out: Path, ground: DemoGround) -> int:
    """Send what the daemon's uplink had not sent when it stopped; returns the items left over."""
    from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport

    with Outbox(OutboxConfig(root=str(out / "outbox"), vehicle="demo")) as box:
        if box.stats().items:
            transport = make_transport("http", {"url": ground.url, "token_file": str(ground.drone_token_file)})
            up = Uplink(box, transport, UplinkConfig(rate_bytes_s=2_000_000, burst_bytes=500_000))
            try:
                up.drain(30.0)
            finally:
                up.stop()
        return box.stats().items


def _ground_has(ground: DemoGround, vehicle: str) -> bool:
    return any(v["vehicle"] == vehicle for v in json.loads(ground.get("/v1/vehicles"))["vehicles"])


def run_demo(model: Path, out: Path, seconds: float | None = None, video: Path = SAMPLE_VIDEO,
             tlog: Path = SAMPLE_TLOG, serve: bool | None = None) -> int:
    """``serve``: keep the ground (and its viewer) up after the run until Ctrl-C; None: when
    stdin is a terminal."""
    model = Path(model).resolve()
    if not model.is_file():
        print(f"edge-daemon demo: error: model {model} does not exist", file=sys.stderr)
        return 2
    out = Path(out).resolve()
    if any((out / d).exists() for d in ("outbox", "ground", "secrets")):
        print(f"edge-daemon demo: error: {out} holds an earlier run; remove it or pick another -o/--out",
              file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    try:
        ground = DemoGround(out).start()
    except (RuntimeError, OSError) as e:
        print(f"edge-daemon demo: error: {e}", file=sys.stderr)
        return 3
    try:
        rc = _run(model, out, seconds, video, tlog, ground)
        print(f"\ndemo: the viewer (what reached the ground, on one page): {ground.viewer_url}", flush=True)
        if serve if serve is not None else sys.stdin.isatty():
            print("demo: edge-ground keeps serving it; Ctrl-C to stop", flush=True)
            try:
                ground.proc.wait()
            except KeyboardInterrupt:
                pass
        else:
            print("demo: to serve it again: edge-ground " + " ".join(ground.args))
        return rc
    finally:
        ground.stop()


def _run(model: Path, out: Path, seconds: float | None, video: Path, tlog: Path, ground: DemoGround) -> int:
    from edge.mavlink.ground_station import GroundStation
    from edge.mavlink.recorded_autopilot import RecordedAutopilot
    port = _free_udp_port()
    cfg = out / "daemon.toml"
    cfg.write_text(f"""# Written by `edge-daemon demo`: the built-in sample video as the camera, a replayed flight as the autopilot.
[camera]
source = "{video}"
[model]
path = "{model}"
[selection]
# The sample is a near-static view of one sign: ORB-SLAM2's rule (the default) keyframes it 3
# times in 31 s, the first two before the replayed flight's first pose arrives. The timer rule
# adds a keyframe a second, so the demo shows selection at work on each and poses on most.
visual_rule = "timer"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
[outbox]
root = "{out / 'outbox'}"
vehicle = "demo"
[uplink]
transport = "http"
rate_bytes_s = 2000000  # loopback: no radio link to share
burst_bytes = 500000
[uplink.settings]
url = "{ground.url}"
token_file = "{ground.drone_token_file}"
[service]
status_file = "{out / 'status.json'}"
""")
    autopilot = RecordedAutopilot(tlog, f"udpout:127.0.0.1:{port}", loop=True).start()
    gs = GroundStation(f"udpout:127.0.0.1:{port}").start()
    print(f"demo: camera {video.name}, autopilot replaying {tlog.name} on udp {port}, config {cfg}")
    print(f"demo: edge-ground on {ground.base} storing in {out / 'ground'}; watch the keyframes arrive at\n"
          f"      {ground.viewer_url}", flush=True)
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
    left = _drain_rest(out, ground)
    kdir = out / "keyframes"
    kdir.mkdir(exist_ok=True)
    rows = []
    page = json.loads(ground.get("/v1/vehicles/demo/keyframes?limit=1000")) if _ground_has(ground, "demo") else {}
    for k in sorted(page.get("keyframes", []), key=lambda k: k["frame"] or 0):
        jpg = kdir / f"{int(k['image_index'] or 0):04d}_frame{int(k['frame'] or 0):05d}.jpg"
        jpg.write_bytes(ground.get(k["image_url"]))
        rows.append({"image_index": k["image_index"], "frame": k["frame"], "t": k["t"], "reason": k["base_reason"],
                     "sc_quality": k["sc_quality"], "sc_semantic": k["sc_semantic"],
                     "text_fraction": k["text_fraction"], "pose": k["pose"], "outbox_id": k["id"], "jpeg": jpg.name})
    (out / "keyframes.json").write_text(json.dumps(rows, indent=1))
    print(f"\n{'idx':>4} {'frame':>6} {'reason':<10} {'quality':>8} {'semantic':>9} {'text%':>6}  pose (lat, lon, rel alt)")
    for r in rows:
        p = r["pose"] or {}
        pose = (f"{p['lat']:.6f}, {p['lon']:.6f}, {p.get('relative_alt', float('nan')):.1f} m"
                if p.get("lat") is not None else "- (no telemetry yet)")
        fmt = (lambda v, spec: format(v, spec) if v is not None else "-")
        print(f"{fmt(r['image_index'], '4.0f'):>4} {fmt(r['frame'], '6.0f'):>6} {r['reason'] or '-':<10} "
              f"{fmt(r['sc_quality'], '8.3f'):>8} {fmt(r['sc_semantic'], '9.3f'):>9} "
              f"{fmt(None if r['text_fraction'] is None else 100 * r['text_fraction'], '6.2f'):>6}  {pose}")
    print(f"\ndemo: {status.get('frames', '?')} frames, {status.get('candidates', '?')} candidate windows, "
          f"{len(rows)} keyframes at the ground ({kdir}), {left} left in the outbox, {len(captures)} "
          f"CAMERA_IMAGE_CAPTURED at the ground station, {status.get('camera', {}).get('dropped', '?')} frames "
          f"dropped, telemetry {status.get('telemetry', {}).get('link', '?')}; daemon exit code {rc}")
    return 0 if rc == 0 else 3
