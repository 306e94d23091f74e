"""Daemon CPU at 30 fps 1280x720 input, video decode included, and frames dropped by its pipeline.

    python bench/daemon.py [--model M.onnx] [--seconds 40] [--codec MJPG] [--out bench-out/daemon.json]

What runs, side by side on this machine in one invocation:

1. A 1280x720 30 fps clip is made from the built-in sample video (upscaled, MJPG by default: what
   a UVC camera sends at 720p30; ``--codec mp4v`` for an MPEG-4 stream).
2. Baseline: decode only — an ``edge.camera.Camera`` reading the clip at its native rate, in its
   own process, nothing else.
3. The daemon — ``edge-daemon`` with that clip as its camera (native rate), the model, MAVLink
   telemetry from the built-in flight log replayed over UDP loopback, the outbox on disk.

CPU is measured with psutil on each process (user + system, all threads) over the steady part of
its run (from the first frame + ``--warmup`` s to the end of the clip) and given as % of 2 cores.
"Dropped" is frames the daemon's own pipeline discarded (camera hand-off drop-oldest because the
selector was behind). Targets (issue 22): daemon CPU <= 25 % of 2 cores including decode, 0 frames
dropped. ``--rule timer`` runs the visual trigger with the timer (a keyframe at least every
second, so the model runs about once a second, as it did before ORB-SLAM2's rule was the
default); the host line and load average are printed first (other jobs inflate CPU time too).

Without ``--model``, an untrained MiniNet(2) is exported at 512x256 (the shipped models' input
size): weights do not change the cost, only the scores. That needs torch (dev install).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.daemon.config import SAMPLES_DIR  # noqa: E402
from edge.host_cpu import host_line  # noqa: E402

SAMPLE_VIDEO = SAMPLES_DIR / "text_sign.mp4"
SAMPLE_TLOG = SAMPLES_DIR / "flight_slice.tlog"
CORES = 2
TARGET_PERCENT = 25.0

_DECODE_ONLY = """
import sys, time
from edge.camera import Camera
cam = Camera(sys.argv[1], rate="native", buffer=64).start()
n = 0
while cam.read(timeout=5.0) is not None:
    n += 1
cam.stop()
print(n, cam.stats.dropped)
"""


def make_clip(path: Path, seconds: float, codec: str, fps: float = 30.0, size=(1280, 720)) -> int:
    src = cv2.VideoCapture(str(SAMPLE_VIDEO))
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size)
    if not out.isOpened():
        raise SystemExit(f"bench: cannot write a {codec} clip with this OpenCV")
    n, need = 0, int(seconds * fps)
    while n < need:
        ok, img = src.read()
        if not ok:
            src.set(cv2.CAP_PROP_POS_FRAMES, 0)
            continue
        out.write(cv2.resize(img, size, interpolation=cv2.INTER_LINEAR))
        n += 1
    out.release()
    src.release()
    return n


def export_untrained(path: Path, size=(512, 256)) -> None:
    try:
        import torch
        from export.onnx_export import export_onnx, save_model
        from mininet.models import MiniNet
    except ImportError as e:
        raise SystemExit(f"bench: no --model given and cannot export one ({e}); pass --model M.onnx")
    torch.manual_seed(0)
    meta = {"class_names": json.dumps(["background", "text"]), "input_width": str(size[0]),
            "input_height": str(size[1]), "precision": "fp32", "architecture": "mininet"}
    save_model(export_onnx(MiniNet(2), size, meta, dynamic_batch=True), path)


class CpuWindow:
    """CPU seconds of one process between two marks."""

    def __init__(self, pid: int):
        self.p = psutil.Process(pid)
        self.t0 = self.c0 = self.t1 = self.c1 = None

    def _cpu(self) -> float:
        t = self.p.cpu_times()
        return t.user + t.system

    def start(self):
        self.t0, self.c0 = time.monotonic(), self._cpu()

    def mark(self):
        try:
            self.t1, self.c1 = time.monotonic(), self._cpu()
        except psutil.NoSuchProcess:
            pass

    @property
    def percent_of_cores(self) -> float:
        return 100.0 * (self.c1 - self.c0) / (self.t1 - self.t0) / CORES


def run_decode_only(clip: Path, warmup: float) -> dict:
    proc = subprocess.Popen([sys.executable, "-c", _DECODE_ONLY, str(clip)], stdout=subprocess.PIPE, text=True,
                            cwd=REPO)
    w = CpuWindow(proc.pid)
    time.sleep(warmup)
    w.start()
    while proc.poll() is None:
        w.mark()
        time.sleep(0.2)
    out = proc.communicate()[0].split()
    return {"cpu_percent_of_2_cores": round(w.percent_of_cores, 1), "frames": int(out[0]), "dropped": int(out[1]),
            "seconds": round(w.t1 - w.t0, 1)}


def run_daemon(clip: Path, model: Path, work: Path, warmup: float, threads: int, buffer: int,
               rule: str = "orb-slam2") -> dict:
    from edge.mavlink.recorded_autopilot import RecordedAutopilot

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    status_file = work / "status.json"
    cfg = work / "daemon.toml"
    cfg.write_text(f"""
[camera]
source = "{clip}"
rate = "native"
buffer = {buffer}
[model]
path = "{model}"
[selection]
visual_rule = "{rule}"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
[outbox]
root = "{work / 'outbox'}"
[service]
status_file = "{status_file}"
threads = {threads}
log_level = "warning"
""")
    log = open(work / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(cfg)], cwd=REPO, stdout=log,
                            stderr=subprocess.STDOUT)
    autopilot = RecordedAutopilot(SAMPLE_TLOG, f"udpout:127.0.0.1:{port}", loop=True).start()
    w = CpuWindow(proc.pid)
    status = {}
    try:
        while proc.poll() is None:  # wait for the first frame
            try:
                status = json.loads(status_file.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                status = {}
            if status.get("frames", 0) > 0:
                break
            time.sleep(0.1)
        time.sleep(warmup)
        if proc.poll() is not None:
            raise SystemExit(f"bench: the daemon exited early ({proc.returncode}):\n"
                             + (work / "daemon.log").read_text()[-2000:])
        w.start()
        while proc.poll() is None:
            w.mark()
            try:
                status = json.loads(status_file.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                pass
            time.sleep(0.2)  # the daemon exits by itself when the clip ends (exit_when_camera_ends)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        autopilot.stop()
        log.close()
    status = json.loads(status_file.read_text())
    return {"cpu_percent_of_2_cores": round(w.percent_of_cores, 1), "seconds": round(w.t1 - w.t0, 1),
            "frames": status["frames"], "captured": status["camera"]["captured"],
            "dropped": status["camera"]["dropped"], "candidates": status["candidates"],
            "model_calls": status["model_calls"], "model_frames": status["model_frames"],
            "selected": status["selected"], "stored": status["stored"], "telemetry": status["telemetry"]["link"],
            "exit_code": rc, "threads": status["threads"], "cpus": status["cpus"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="ONNX model (default: untrained MiniNet(2) at 512x256)")
    ap.add_argument("--seconds", type=float, default=40.0, help="clip length (default 40)")
    ap.add_argument("--codec", default="MJPG", help="clip codec fourcc: MJPG (default) or mp4v")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds after the first frame not measured")
    ap.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    ap.add_argument("--buffer", type=int, default=0, help="[camera] buffer (default 0 = auto, the daemon default)")
    ap.add_argument("--rule", choices=("orb-slam2", "timer"), default="orb-slam2",
                    help="[selection] visual_rule: orb-slam2 (the default) or timer (a keyframe at least every "
                         "second: the model runs about once a second)")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    a = ap.parse_args(argv)
    print(f"host: {host_line()}")
    if (os.cpu_count() or 1) < CORES:
        print(f"bench: note: this machine has {os.cpu_count()} CPU(s); figures are % of {CORES} cores")
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp:
        work = Path(tmp)
        ext = "avi" if a.codec.upper() == "MJPG" else "mp4"
        clip = work / f"clip720p30.{ext}"
        n = make_clip(clip, a.seconds, a.codec)
        model = a.model
        if model is None:
            model = work / "mininet-untrained-512x256.onnx"
            export_untrained(model)
        print(f"clip: {n} frames 1280x720 @ 30 fps ({a.codec}), model {model.name}")
        base = run_decode_only(clip, a.warmup)
        print(f"decode only : {base['cpu_percent_of_2_cores']:5.1f} % of 2 cores over {base['seconds']} s, "
              f"{base['frames']} frames")
        d = run_daemon(clip, model, work, a.warmup, a.threads, a.buffer, a.rule)
        print(f"edge-daemon : {d['cpu_percent_of_2_cores']:5.1f} % of 2 cores over {d['seconds']} s, "
              f"{d['frames']} frames processed of {d['captured']} captured, {d['dropped']} dropped by the pipeline, "
              f"{d['candidates']} candidates, {d['selected']} selected ({d['model_frames']} frames through the model "
              f"in {d['model_calls']} calls), telemetry {d['telemetry']}, "
              f"{d['threads']} threads on CPUs {d['cpus']}, exit {d['exit_code']}")
        ratio = d["cpu_percent_of_2_cores"] / base["cpu_percent_of_2_cores"] if base["cpu_percent_of_2_cores"] else 0
        print(f"daemon / decode-only CPU: {ratio:.2f}x")
        ok_cpu = d["cpu_percent_of_2_cores"] <= TARGET_PERCENT
        ok_drop = d["dropped"] == 0
        print(f"load average after: {' / '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print(f"target CPU <= {TARGET_PERCENT:g} % of 2 cores: {'PASS' if ok_cpu else 'FAIL'}; "
              f"0 frames dropped: {'PASS' if ok_drop else 'FAIL'}")
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps({"clip": {"frames": n, "size": [1280, 720], "fps": 30, "codec": a.codec},
                                         "model": str(a.model or "untrained MiniNet(2) 512x256"), "rule": a.rule, "host": host_line(),
                                         "decode_only": base, "daemon": d, "ratio": round(ratio, 3),
                                         "pass": {"cpu": ok_cpu, "dropped": ok_drop}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
