"""edge.camera: sources, timestamps, drop-oldest hand-off, reconnect, clear errors."""

from __future__ import annotations

import functools
import http.server
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.camera import Camera, CameraError, classify_source

from helpers import need_file

MOTION = "videos/pexels_sample_video_for_motion.mp4"


@pytest.fixture()
def short_video(tmp_path: Path) -> Path:
    """A 40-frame 25 fps clip written here, so the test does not depend on shared data."""
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 96))
    assert w.isOpened()
    for i in range(40):
        img = np.zeros((96, 160, 3), np.uint8)
        cv2.putText(img, str(i), (10, 70), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 3)
        w.write(img)
    w.release()
    return path


def test_classify_source():
    assert classify_source(0) == ("v4l2", 0)
    assert classify_source("2") == ("v4l2", 2)
    assert classify_source("/dev/video1") == ("v4l2", "/dev/video1")
    assert classify_source("rtsp://10.0.0.2:8554/cam")[0] == "url"
    assert classify_source("http://x/y.mjpg")[0] == "url"
    assert classify_source("v4l2src device=/dev/video0 ! videoconvert ! appsink")[0] == "gstreamer"
    assert classify_source("clip.mp4") == ("file", "clip.mp4")
    with pytest.raises(CameraError):
        classify_source("")


def test_missing_device_is_a_clear_error():
    with pytest.raises(CameraError, match="/dev/video97 does not exist"):
        Camera("/dev/video97").open()
    with pytest.raises(CameraError, match="does not exist"):
        Camera(97).open()
    with pytest.raises(CameraError, match="video file .* does not exist"):
        Camera("/nonexistent/clip.mp4").open()


def test_gstreamer_without_backend_is_a_clear_error():
    if cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
        pytest.skip("this OpenCV has GStreamer; the no-backend error cannot be shown")
    with pytest.raises(CameraError, match="GStreamer"):
        Camera("videotestsrc ! videoconvert ! appsink").open()


def test_fast_file_delivers_every_frame_in_order(short_video):
    cam = Camera(str(short_video), rate="fast", buffer=2).start()
    got = []
    while True:
        f = cam.read(timeout=2.0)
        if f is None:
            break
        got.append(f)
        time.sleep(0.002)  # a consumer slower than decoding: fast mode must wait, not drop
    cam.stop()
    assert [f.index for f in got] == list(range(40))
    assert cam.stats.dropped == 0 and cam.stats.ended
    ts = [f.t for f in got]
    assert all(b >= a for a, b in zip(ts, ts[1:]))


def test_native_file_is_paced_and_stamped_by_pts(short_video):
    cam = Camera(str(short_video), rate="native", buffer=64).start()
    t_start = time.monotonic()
    frames = []
    while (f := cam.read(timeout=2.0)) is not None:
        frames.append(f)
    elapsed = time.monotonic() - t_start
    cam.stop()
    assert len(frames) == 40
    assert all(f.stamp_source == "pts" for f in frames)
    steps = np.diff([f.t for f in frames])
    np.testing.assert_allclose(steps, 1 / 25, atol=1e-3)  # PTS spacing, not arrival jitter
    assert elapsed > 39 / 25 * 0.8  # played at its rate, not as fast as it decodes


@pytest.mark.slow
def test_slow_consumer_drops_oldest_not_newest(short_video):
    cam = Camera(str(short_video), rate="native", buffer=2).start()
    time.sleep(1.0)  # ~25 frames arrive; only the 2 newest are kept
    first = cam.read(timeout=1.0)
    cam.stop()
    assert cam.stats.dropped >= 15
    assert first.index >= 15  # what the consumer gets is recent, the old ones went
    assert cam.stats.captured == cam.stats.delivered + cam.stats.dropped + len(cam._buf)


@pytest.mark.slow
def test_stream_reconnects_with_backoff(tmp_path, shared_data):
    """An HTTP stream that ends is reopened; frames keep coming and the reconnect is counted."""
    video = need_file(shared_data / MOTION)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(video.parent))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/{video.name}"
    cam = Camera(url, buffer=4, backoff_initial_s=0.1, backoff_max_s=0.5).start()
    try:
        deadline = time.monotonic() + 30
        seen = 0
        while time.monotonic() < deadline and cam.stats.reconnects < 1:
            if cam.read(timeout=0.5) is not None:
                seen += 1
        after = None
        while time.monotonic() < deadline and after is None:
            after = cam.read(timeout=0.5)
    finally:
        cam.stop()
        server.shutdown()
    assert seen > 30  # drop-oldest may skip many: the stream is read unpaced
    assert cam.stats.reconnects >= 1
    assert after is not None and after.stamp_source == "arrival"


def test_buffer_can_be_resized_and_shrinking_counts_drops(short_video):
    cam = Camera(str(short_video), rate="native", buffer=64).start()
    time.sleep(0.6)  # ~15 frames buffered, none taken
    cam.buffer = 3
    assert cam.buffer == 3 and len(cam._buf) <= 3
    cam.stop()
    assert cam.stats.dropped >= 10
    with pytest.raises(CameraError):
        cam.buffer = 0


def test_v4l2_buffer_timestamps_used_only_when_on_the_monotonic_clock():
    """OpenCV's V4L2 backend reports the kernel buffer time (CLOCK_MONOTONIC) as POS_MSEC."""

    class FakeCap:
        def __init__(self, ms):
            self.ms = ms

        def get(self, prop):
            assert prop == cv2.CAP_PROP_POS_MSEC
            return self.ms

    cam = Camera("/dev/video0")  # not opened: only the stamping rule is exercised
    now = time.monotonic()
    cam._cap = FakeCap((now - 0.030) * 1000)  # exposed 30 ms before it reached us
    assert cam._stamp(now) == (pytest.approx(now - 0.030), "v4l2")
    cam._cap = FakeCap(0.0)  # before the first dequeue
    assert cam._stamp(now) == (now, "arrival")
    cam._cap = FakeCap(1.7e12)  # a driver stamping on the wall clock: not believed
    assert cam._stamp(now) == (now, "arrival")
    cam._cap = None
