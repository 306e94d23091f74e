"""edge-daemon: config validation, sd_notify, journald prefixes, and the end-to-end run.

End to end: the daemon runs as a subprocess on the shared text video (its camera) while the real
shared flight log is replayed over UDP loopback by a test autopilot (edge.mavlink.recorded_autopilot) and a
test ground station listens. Keyframes must land in the outbox with poses, the ground station
must receive CAMERA_IMAGE_CAPTURED, READY/WATCHDOG/STATUS must reach a fake $NOTIFY_SOCKET, the
status must be right, SIGHUP must reload, and SIGTERM must end it cleanly.
"""

from __future__ import annotations

import io
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge.daemon.config import ConfigError, load_config, parse_config, preflight
from edge.cli import setup_logging
from edge.sdnotify import Notifier, watchdog_interval
from helpers import NotifySocket, free_udp_port, need_file

REPO = Path(__file__).resolve().parents[1]
VIDEO = "videos/pexels_sample_video_for_text.mp4"
TLOG = "mavlink_logs/dronekit_flight_replay_flight.tlog"


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """An untrained MiniNet(2) exported to ONNX with the metadata the runtime reads."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from export.onnx_export import export_onnx, save_model
    from mininet.models import MiniNet

    torch.manual_seed(0)
    meta = {"class_names": json.dumps(["background", "text"]), "input_width": "320", "input_height": "192",
            "precision": "fp32", "architecture": "mininet"}
    path = tmp_path_factory.mktemp("model") / "mininet.onnx"
    save_model(export_onnx(MiniNet(2), (320, 192), meta, dynamic_batch=True), path)
    return path


# -- config ------------------------------------------------------------------------------------

def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "daemon.toml"
    p.write_text(text)
    return p


def test_defaults_run_without_a_file():
    cfg = parse_config({})
    assert Path(cfg.camera.source).is_file()  # the built-in sample video ships with the package
    assert cfg.mavlink.connection == "udpin:0.0.0.0:14550" and cfg.mavlink.rates
    assert cfg.service.stop_timeout_s == 20.0
    # The daemon's default selection is the selector's (edge-replay runs the same one).
    from edge.keyframes import SelectorConfig

    assert cfg.selection.brightness == SelectorConfig().brightness == "exposure"
    assert cfg.selection.sharpness == SelectorConfig().sharpness
    assert cfg.selection.new_content_only == SelectorConfig().new_content_only
    assert cfg.selection.selector_config().visual.rule == SelectorConfig().visual.rule == "orb-slam2"


@pytest.mark.parametrize("text, message", [
    ("[camera]\nsorce = 0\n", "[camera] unknown key(s) sorce"),
    ("[cameras]\n", "unknown section(s) [cameras]"),
    ("[camera]\nbuffer = '4'\n", "[camera] buffer must be an integer, got str '4'"),
    ("[camera]\nloop = 1\n", "[camera] loop must be true/false"),
    ("[mavlink]\nconnection = 'udp:1.2.3.4'\n", "[mavlink] connection"),
    ("[mavlink.rates]\nATTITUDE_QUAT = 10\n", "unknown message 'ATTITUDE_QUAT'"),
    ("[selection]\nmode = 'best'\n", "[selection] mode must be one of base, quality, semantic, full"),
    ("[selection]\nbrightness = 'contrast'\n", "[selection] brightness must be one of eq3, exposure"),
    ("[selection]\nsharpness = 'tenengrad'\n", "[selection] sharpness must be one of laplacian, relative"),
    ("[selection]\nvisual_rule = 'every-second'\n", "[selection] visual_rule must be one of orb-slam2, timer"),
    ("[outbox]\nmax_bytes = -1\n", "[outbox] outbox.max_bytes"),
    ("[camera]\nsource = 3\nrate = 'fast'\n", "only for video files"),
    ("[camera\n", "not valid TOML"),
])
def test_config_errors_are_one_line_and_name_the_key(tmp_path, text, message):
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, text))
    assert message in str(e.value) and "\n" not in str(e.value)
    assert str(tmp_path / "daemon.toml") in str(e.value)


@pytest.mark.parametrize("text, message", [
    ("[model]\npath = '{tmp}/nope.onnx'\n", "nope.onnx does not exist"),
    ("[camera]\nsource = '{tmp}/nope.mp4'\n", "[camera] source: camera: video file {tmp}/nope.mp4 does not exist"),
    ("[camera]\nsource = '/dev/video9'\n", "[camera] source: camera: V4L2 device /dev/video9 does not exist"),
    ("[camera]\nsource = 9\n", "V4L2 device /dev/video9 does not exist"),
    ("[service]\ncpus = [999]\n", "cpus [999] do not exist"),
    ("[service]\nprofile = 'no-such-board'\n", "[service] profile: unknown target 'no-such-board'"),
])
def test_preflight_checks_what_parsing_does_not_touch(tmp_path, text, message):
    """Parsing is pure (`edge-daemon status` needs nothing else); the pre-flight finds these."""
    (tmp_path / "m.onnx").write_bytes(b"not loaded by the pre-flight")
    if "[model]" not in text:
        text = "[model]\npath = '{tmp}/m.onnx'\n" + text
    cfg = load_config(_write(tmp_path, text.format(tmp=tmp_path)))
    with pytest.raises(ConfigError) as e:
        preflight(cfg)
    assert message.format(tmp=tmp_path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_check_config_cli(tmp_path, model_path):
    good = _write(tmp_path, f"[model]\npath = '{model_path}'\n[outbox]\nroot = '{tmp_path / 'ob'}'\n")
    r = subprocess.run([sys.executable, "-m", "edge.daemon", "--check-config", "-c", str(good)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "OK" in r.stdout and "udpin:0.0.0.0:14550" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nbuffer = 'x'\n")
    r = subprocess.run([sys.executable, "-m", "edge.daemon", "--check-config", "-c", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "buffer must be an integer" in r.stderr


@pytest.mark.slow
def test_check_config_opens_the_model_with_onnx_runtime(tmp_path):
    """--check-config loads the model as the daemon will: random bytes, a model without the class the
    config names, or one whose input is not the contract's NCHW/float32 image are one line, exit 1."""
    from helpers import make_red_text_model, model_metadata

    good = make_red_text_model(tmp_path / "good.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(os.urandom(4096))
    nhwc = make_red_text_model(tmp_path / "nhwc.onnx", metadata={**model_metadata(128, 64), "input_layout": "NHWC"})
    cases = [(good, "text", 0, "OK"), (junk, "text", 2, "[model] path: cannot load model"),
             (good, "sign", 2, "has no class 'sign'"), (nhwc, "text", 2, "is not NCHW/float32")]
    for model, cls, rc, says in cases:
        conf = _write(tmp_path, f"[model]\npath = '{model}'\ntarget_class = '{cls}'\n"
                                f"[outbox]\nroot = '{tmp_path / 'ob'}'\n")
        r = subprocess.run([sys.executable, "-m", "edge.daemon", "--check-config", "-c", str(conf)],
                           capture_output=True, text=True, timeout=60, cwd=REPO)
        out = r.stdout if rc == 0 else r.stderr
        assert r.returncode == rc and says in out, (model, r.stdout, r.stderr)
        if rc:
            assert r.stderr.count("\n") == 1


# -- sd_notify and logs ------------------------------------------------------------------------

def test_sdnotify_abstract_and_path_sockets(tmp_path):
    fake = NotifySocket()
    try:
        n = Notifier(fake.name)
        assert n.ready("warming up") and n.watchdog() and n.status("1 fps")
        deadline = time.monotonic() + 2
        while len(fake.messages) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fake.messages[0] == {"READY": "1", "STATUS": "warming up"}
        assert fake.has("WATCHDOG", "1") and fake.has("STATUS", "1 fps")
    finally:
        fake.close()
    path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(path))
    assert Notifier(str(path)).stopping()
    assert srv.recv(100) == b"STOPPING=1"
    srv.close()
    assert not Notifier("").enabled and Notifier("").ready() is False  # outside systemd: no-op
    assert Notifier(str(tmp_path / "gone.sock")).watchdog() is False    # supervisor gone: no exception


def test_watchdog_interval():
    assert watchdog_interval({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval({}) is None


def journal_stream_of(f) -> str:
    st = os.fstat(f.fileno())
    return f"{st.st_dev}:{st.st_ino}"


def test_journald_prefixes_only_when_stderr_is_the_journal(tmp_path, monkeypatch):
    """$JOURNAL_STREAM names the journal's stream; a terminal or a redirected stderr that merely
    inherited the variable gets plain lines."""
    journal, other = open(tmp_path / "journal", "w"), open(tmp_path / "other", "w")
    try:
        monkeypatch.setenv("JOURNAL_STREAM", journal_stream_of(journal))
        for stream, prefixed in ((journal, True), (other, False)):
            h = setup_logging("info", stream=stream)
            try:
                logging.getLogger("edge.test").warning("camera gone")
            finally:
                logging.getLogger().removeHandler(h)
            stream.flush()
        assert (tmp_path / "journal").read_text() == "<4>edge.test: camera gone\n"
        line = (tmp_path / "other").read_text()
        assert not line.startswith("<") and line.rstrip().endswith("WARNING edge.test: camera gone")
        monkeypatch.delenv("JOURNAL_STREAM")
        assert setup_logging("info", stream=journal).formatter.__class__.__name__ != "SyslogPrefixFormatter"
    finally:
        logging.getLogger().handlers[:] = [h for h in logging.getLogger().handlers
                                           if not getattr(h, "_edge_cli", False)]
        journal.close()
        other.close()


def test_logs_carry_syslog_priority_prefixes():
    buf = io.StringIO()
    h = setup_logging("info", stream=buf, journald=True)
    try:
        logging.getLogger("edge.test").warning("camera gone\nsecond line")
        logging.getLogger("edge.test").info("hello")
        logging.getLogger("edge.test").debug("hidden")
    finally:
        logging.getLogger().removeHandler(h)
    assert buf.getvalue().splitlines() == ["<4>edge.test: camera gone | second line", "<6>edge.test: hello"]


# -- end to end --------------------------------------------------------------------------------

@pytest.mark.slow
def test_end_to_end_video_and_replayed_flight(tmp_path, model_path, shared_data):
    video, tlog = need_file(shared_data / VIDEO), need_file(shared_data / TLOG)
    from edge.mavlink import mavlink
    from edge.mavlink.ground_station import GroundStation
    from edge.mavlink.recorded_autopilot import RecordedAutopilot
    from edge.outbox import Outbox, OutboxConfig

    port = free_udp_port()
    status_file = tmp_path / "status.json"
    cfg_text = f"""
[camera]
source = "{video}"
[model]
path = "{model_path}"
[selection]
max_window = 30
visual_rule = "timer"  # a keyframe a second: this video gives ORB-SLAM2's rule only 3 in 31 s
[mavlink]
connection = "udpin:127.0.0.1:{port}"
timesync_hz = 10
telemetry_timeout_s = 1.0
[outbox]
root = "{tmp_path / 'outbox'}"
[service]
status_file = "{status_file}"
threads = 1
"""
    cfg = _write(tmp_path, cfg_text)
    fake = NotifySocket()
    env = {**os.environ, "NOTIFY_SOCKET": fake.name, "WATCHDOG_USEC": "2000000", "PYTHONUNBUFFERED": "1"}
    log_path = tmp_path / "daemon.log"
    with open(log_path, "w") as log_file:
        env["JOURNAL_STREAM"] = journal_stream_of(log_file)  # as systemd: stderr is "the journal"
        proc = subprocess.Popen([sys.executable, "-m", "edge.daemon", "-c", str(cfg)], env=env,
                                stdout=log_file, stderr=subprocess.STDOUT)
    env_watchdog_pid = proc.pid  # noqa: F841  (WATCHDOG_PID unset: the interval applies to the child)
    # Test autopilot: the real flight, airborne part (from 490 s), over UDP loopback.
    autopilot = RecordedAutopilot(tlog, f"udpout:127.0.0.1:{port}", start_s=490, duration_s=60).start()
    # Test ground station: records what the camera component (100) sends.
    gs = GroundStation(f"udpout:127.0.0.1:{port}", hello_s=0.5).start()

    def status() -> dict:
        try:
            return json.loads(status_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            s = status()
            if s.get("selected", 0) >= 4 and s.get("telemetry", {}).get("clock") == "timesync":
                break
            time.sleep(0.25)
        assert proc.poll() is None, log_path.read_text()
        s = status()
        assert s["state"] == "running", s
        assert s["telemetry"]["link"] == "ok" and s["telemetry"]["autopilot"] == [1, 1]
        assert s["selected"] >= 4 and s["stored"] == s["selected"]
        assert s["camera"]["kind"] == "file" and 20 < s["fps_in"] < 30
        # `edge-daemon status` for people reads the same file.
        r = subprocess.run([sys.executable, "-m", "edge.daemon", "status", "--status-file", str(status_file)],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0 and "running" in r.stdout and "telemetry  ok" in r.stdout
        # SIGHUP: a live change applies; a camera change is refused with the reason.
        cfg.write_text(cfg_text.replace("max_window = 30", "max_window = 24")
                       .replace(f'source = "{video}"', f'source = "{video}"\nloop = true'))
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.5)
        assert fake.has("READY", "1") and fake.has("WATCHDOG", "1")
        assert any("RELOADING" in m for m in fake.messages)
        assert any(m.get("STATUS", "").startswith("running:") for m in fake.messages)
        cfg.write_text("[camera\n")  # a broken config: the reload is refused, the daemon carries on
        proc.send_signal(signal.SIGHUP)
        # Telemetry loss: the autopilot goes silent; selection carries on, the status says so.
        autopilot.stop()
        frames_before = status()["frames"]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and status().get("telemetry", {}).get("link") != "lost":
            time.sleep(0.2)
        time.sleep(1.0)
        lost = status()
        assert lost["telemetry"]["link"] == "lost" and lost["state"] == "running", lost
        assert lost["frames"] > frames_before + 10
        assert any("mavlink lost" in m.get("STATUS", "") for m in fake.messages)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        stop_s = time.monotonic() - t_term
    finally:
        if proc.poll() is None:
            proc.kill()
        gs.stop()
        autopilot.stop()
        fake.close()
    log = log_path.read_text()
    assert rc == 0, log
    assert stop_s < 20.0  # [service] stop_timeout_s; the unit's TimeoutStopSec is 30 s
    assert "<6>edge.daemon: daemon: reload: selection full" in log
    assert "[camera] changed and needs a restart" in log
    assert "reload refused, keeping the running config" in log and "not valid TOML" in log
    assert fake.has("STOPPING", "1")
    final = status()
    assert final["state"] == "stopped" and final["exit_reason"] == "SIGTERM"
    r = subprocess.run([sys.executable, "-m", "edge.daemon", "status", "--status-file", str(status_file)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 3 and "not running (last state 'stopped'" in r.stdout

    # Keyframes are in the outbox, durable, with poses from the replayed flight.
    with Outbox(OutboxConfig(root=str(tmp_path / "outbox"))) as box:
        items = box.list()
        assert len(items) == final["stored"] >= 4
        posed = [it.meta for it in items if it.meta.get("pose")]
        assert posed, "no keyframe carried a pose"
        for meta in posed:
            assert meta["pose"]["lat"] == pytest.approx(-35.362, abs=0.01)
            assert meta["pose"]["lon"] == pytest.approx(149.165, abs=0.01)
        # Attitude arrives at ~2 Hz in this log: a keyframe right after the link came up may
        # have a position and no attitude yet; the later ones have both.
        assert any(len(meta["pose"].get("q", ())) == 4 for meta in posed)
    # The ground station saw the camera component and its geotagged captures.
    hb = gs.of_type("HEARTBEAT")
    caps = gs.of_type("CAMERA_IMAGE_CAPTURED")
    assert hb and hb[0].type == mavlink.MAV_TYPE_CAMERA
    assert len(caps) >= 3
    idx = [c.image_index for c in caps]
    assert idx == sorted(idx) and len(set(idx)) == len(idx)
    geo = [c for c in caps if c.lat != 2**31 - 1]  # INT32_MAX: position unknown (tests/test_camera_protocol.py)
    assert geo and all(abs(c.lat / 1e7 + 35.362) < 0.01 for c in geo)
    assert all(c.file_url.startswith("mininet-edge://drone/") for c in caps)


def test_threads_and_pinning_come_from_the_profile(tmp_path):
    from edge.daemon.build import pin_current_thread, resolve_threads

    allowed = sorted(os.sched_getaffinity(0))
    threads, cpus, profile = resolve_threads(parse_config({"service": {"profile": "rpi5"}}).service)
    assert threads == 2 and profile == "rpi5"  # edge/targets/rpi5.toml: threads = 2
    assert cpus == allowed[-2:]
    threads, cpus, _ = resolve_threads(parse_config({"service": {"threads": 1, "cpus": [allowed[0]]}}).service)
    assert threads == 1 and cpus == [allowed[0]]
    seen = []

    def probe():
        pin_current_thread(cpus)
        seen.append(sorted(os.sched_getaffinity(0)))

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    assert seen == [[allowed[0]]]
    assert sorted(os.sched_getaffinity(0)) == allowed  # only that thread was pinned


@pytest.mark.slow
def test_demo_on_the_built_in_samples(tmp_path, model_path):
    r = subprocess.run([sys.executable, "-m", "edge.daemon", "demo", "--model", str(model_path),
                        "--out", str(tmp_path / "demo"), "--seconds", "6"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = json.loads((tmp_path / "demo" / "keyframes.json").read_text())
    assert len(rows) >= 2
    assert all((tmp_path / "demo" / "keyframes" / row["jpeg"]).stat().st_size > 1000 for row in rows)
    assert any(row["pose"] and row["pose"].get("lat") for row in rows)
    assert "CAMERA_IMAGE_CAPTURED at the ground station" in r.stdout and "daemon exit code 0" in r.stdout


def test_auto_buffer_grows_on_drops_up_to_the_cap_and_a_fixed_one_never():
    from edge.daemon.service import Daemon

    class Cam:
        def __init__(self):
            self.buffer = 10
            self.stats = type("Stats", (), {"dropped": 3})()

    d = Daemon(parse_config({}))
    d.camera, d._buffer_cap = Cam(), 20
    sizes = []
    for _ in range(3):
        d._grow_buffer()
        sizes.append(d.camera.buffer)
    assert sizes == [15, 20, 20]
    fixed = Daemon(parse_config({"camera": {"buffer": 10}}))
    fixed.camera, fixed._buffer_cap = Cam(), 20
    fixed._grow_buffer()
    assert fixed.camera.buffer == 10


@pytest.mark.slow
@pytest.mark.parametrize("case", ["dead camera", "corrupt model"])
def test_start_up_failures_exit_with_one_line(tmp_path, model_path, case):
    model = model_path
    source = str(REPO / "edge" / "samples" / "text_sign.mp4")
    if case == "dead camera":
        source = "/dev/video97"
    else:
        model = tmp_path / "corrupt.onnx"
        model.write_bytes(b"\x08\x07not a model" * 100)
    cfg = _write(tmp_path, f"""
[camera]
source = "{source}"
[model]
path = "{model}"
[mavlink]
enabled = false
[outbox]
root = "{tmp_path / 'outbox'}"
[service]
status_file = "{tmp_path / 'status.json'}"
""")
    journal = tmp_path / "journal.log"
    with open(journal, "w") as stderr:
        env = {**os.environ, "JOURNAL_STREAM": journal_stream_of(stderr)}
        r = subprocess.run([sys.executable, "-m", "edge.daemon", "-c", str(cfg)], stdout=subprocess.PIPE,
                           stderr=stderr, text=True, timeout=60, env=env)
    logged = journal.read_text()
    # both are bad input found by the pre-flight (a configured device that does not exist, a model
    # file that does not load): exit 2 (docs/cli.md); a camera that exists but fails later is 3
    assert r.returncode == 2, logged
    errors = [line for line in logged.splitlines() if line.startswith("<3>")]
    assert len(errors) == 1 and "Traceback" not in logged, logged
    want = "/dev/video97 does not exist" if case == "dead camera" else "cannot load model"
    assert want in errors[0]


def _task_cpus() -> dict[str, str]:
    out = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            for line in (task / "status").read_text().splitlines():
                if line.startswith("Cpus_allowed_list:"):
                    out[task.name] = line.split(":", 1)[1].strip()
        except OSError:
            pass
    return out


@pytest.mark.slow
def test_inference_threads_are_pinned(model_path):
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2 or not Path("/proc/self/task").is_dir():
        pytest.skip("needs Linux and at least 2 CPUs to tell pinned from unpinned")
    from edge.daemon.build import load_segmenter

    cfg = parse_config({"model": {"path": str(model_path)}})
    before = set(_task_cpus())
    seg = load_segmenter(cfg.model, 2, [allowed[-1]])
    new = {tid: cpus for tid, cpus in _task_cpus().items() if tid not in before}
    assert seg.threads["intra_op"] * seg.threads["batch_workers"] == 2
    assert new, "the segmenter started no worker thread"
    assert set(new.values()) == {str(allowed[-1])}  # the inference workers inherited the pinned mask
    assert sorted(os.sched_getaffinity(0)) == allowed  # and the calling thread got its own back
