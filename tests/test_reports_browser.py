"""edge-profile's and edge-replay's report.html as people see them: opened in headless Chromium
(tests/helpers.py's DevTools client) and checked on the rendered page, not in the file."""

from __future__ import annotations

import functools
import http.server
import json
import threading
from pathlib import Path

import pytest

from helpers import REPO, Chromium, make_red_text_model, model_metadata

pytestmark = pytest.mark.slow  # subprocesses and a browser


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    root = tmp_path_factory.mktemp("reports")
    fp32 = make_red_text_model(root / "model.onnx", 128, 64)
    int8 = make_red_text_model(root / "model.int8.onnx", 128, 64,
                               metadata={**model_metadata(128, 64, precision="int8"), "quantization_preset": "avx2"})
    from edge.replay.cli import main as replay
    from profiles.cli import main as profile

    rc = profile([str(fp32), str(int8), "--target", "rpi5", "--target", "host-2t", "--runs", "20", "--warmup", "1",
                  "--profile-runs", "2", "-q", "-o", str(root / "profile")])
    assert rc in (0, 1)  # 1: a budget missed on a loaded host; the report is written either way
    assert replay([str(REPO / "edge" / "samples" / "text_sign.mp4"), "--model", str(fp32), "-o", str(root / "replay"),
                   "--limit", "150", "-q"]) == 0
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *a: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    browser = Chromium(root)
    yield {"root": root, "base": f"http://127.0.0.1:{server.server_address[1]}", "page": browser.page()}
    browser.close()
    server.shutdown()


def test_profile_report_renders_verdicts_budget_overlay_and_markdown(reports):
    page = reports["page"]
    page.goto(reports["base"] + "/profile/report.html")
    page.wait("document.body.getAttribute('data-plots-rendered') > 0", what="the plots to lay out")
    cards = page.eval("""[...document.querySelectorAll('.card')].map(c => ({target: c.dataset.target,
        text: c.innerText, visible: c.getBoundingClientRect().height > 0}))""")
    assert sorted(c["target"] for c in cards) == ["host-2t", "rpi5"] and all(c["visible"] for c in cards)
    rpi5 = next(c["text"] for c in cards if c["target"] == "rpi5")
    assert "headroom" in rpi5 and "CPU share" in rpi5 and ("fits" in rpi5 or "misses" in rpi5)
    assert "model quantized with preset avx2, the target's preset is neon" in rpi5  # beside the verdict
    assert "the target runs aarch64/neon" in rpi5
    # the budget line is drawn inside every latency plot, whatever the latencies
    plots = page.eval("""[...document.querySelectorAll('svg.plot[data-plot=histogram], svg.plot[data-plot=cdf]')]
        .map(s => { const b = s.querySelector('line[data-marker=budget]'); if (!b) return null;
                    const r = s.getBoundingClientRect(), l = b.getBoundingClientRect();
                    return l.left >= r.left && l.right <= r.right; })""")
    assert plots and all(plots), plots
    overlay = page.eval("""[...document.querySelectorAll('svg.plot[data-plot=overlay]')].map(s =>
        s.querySelectorAll('polyline[data-series]').length)""")
    assert overlay and all(n == 2 for n in overlay)
    ratio = page.eval("document.querySelector('.ratio').innerText")
    assert "INT8/FP32 latency ratio: p50" in ratio and "×" in ratio
    heads = page.eval("[...document.querySelectorAll('table')[0].querySelectorAll('th')].map(t => t.innerText)")
    assert "p90 ms" in heads and "peak+ MiB" in heads
    md = page.eval("document.querySelector('.md').innerText")
    assert "Budget verdict per target" in md and "**" not in md and "|---" not in md
    assert page.eval("document.querySelectorAll('.md table tr').length") >= 3
    assert page.eval("document.querySelectorAll('pre').length") == 0


def test_replay_report_renders_summary_card_timeline_and_sheet(reports):
    page = reports["page"]
    page.goto(reports["base"] + "/replay/report.html")
    page.wait("[...document.images].every(i => i.complete)", what="the images to load")
    card = page.eval("document.querySelector('#summary').innerText")
    summary = json.loads((reports["root"] / "replay" / "summary.json").read_text())
    assert f"{summary['frames']} frames" in card and "changed vs base" in card
    assert "against the 3 ms target" in card and f"{summary['cpu_ms_per_frame']:.2f} ms" in card
    segs = page.eval("""[...document.querySelectorAll('.stagebar .seg')].map(s => ({stage: s.dataset.stage,
        w: s.getBoundingClientRect().width}))""")
    assert len(segs) >= 3 and all(s["w"] > 0 for s in segs)
    assert abs(sum(s["w"] for s in segs) - page.eval("document.querySelector('.stagebar').clientWidth")) < 3
    # the raw summary.json is folded away, not the first thing on the page
    assert page.eval("document.querySelector('details').open") is False
    sizes = page.eval("[...document.images].slice(0, 2).map(i => [i.naturalWidth, i.naturalHeight])")
    assert all(w > 300 and h > 100 for w, h in sizes), sizes
    heads = page.eval("[...document.querySelectorAll('th')].map(t => t.innerText)")
    assert "text % of frame" in heads


def test_timeline_has_a_time_axis_and_two_scales(reports):
    """The PNG's axes: tick labels in seconds along the bottom, 0-1 on the left, text % on the right
    (checked on the pixels: dark text in the bottom and both side margins)."""
    import cv2

    img = cv2.imread(str(reports["root"] / "replay" / "report" / "timeline.png"))
    h, w = img.shape[:2]
    dark = (img.min(axis=2) < 120)
    cols = dark[h - 90 + 20: h - 90 + 40, 60:w - 60].any(axis=0)      # the seconds under the axis:
    labels = int((cols[1:] & ~cols[:-1]).sum())                        # separate tick labels
    assert labels >= 4, labels
    assert dark[40:h - 90, :65].sum() > 100                          # left scale
    red = (img[:, :, 2] > 180) & (img[:, :, 0] < 80) & (img[:, :, 1] < 80)
    assert red[40:h - 90, w - 68:].sum() > 50                        # the text % scale, in its colour
