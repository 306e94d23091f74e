"""The ground viewer in a real browser (Debian's headless Chromium over the DevTools protocol),
against an edge-ground fed the demo's way: `edge-daemon demo` on the built-in samples, its uplink
sending over HTTP with the drone's token. Then more keyframes arrive through a real outbox and
uplink while the page is open. The API is also read with curl.

Screenshots: ``$TEST_ARTIFACTS`` (default ``test-artifacts/`` in the repository), files
``ground-viewer.png`` (the page with a keyframe open) and ``ground-viewer-login.png``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import REPO, Chromium, Ground, drain_all, make_red_text_model

pytestmark = pytest.mark.slow

ARTIFACTS = Path(os.environ.get("TEST_ARTIFACTS") or REPO / "test-artifacts")
TILES = "document.querySelectorAll('#grid .tile').length"


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The demo's chain, then its ground started again from the command the demo printed."""
    work = tmp_path_factory.mktemp("viewer")
    model = make_red_text_model(work / "red.onnx")
    r = subprocess.run([sys.executable, "-m", "edge.daemon", "demo", "--model", str(model), "--out", str(work / "demo"),
                        "--seconds", "14", "--no-serve"], capture_output=True, text=True, timeout=240, cwd=REPO)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    viewer_url = re.search(r"the viewer \(what reached the ground, on one page\): (\S+)", r.stdout)[1]
    args = re.search(r"to serve it again: edge-ground (.+)", r.stdout)[1].split()
    rows = json.loads((work / "demo" / "keyframes.json").read_text())
    assert len(rows) >= 2 and "0 left in the outbox" in r.stdout
    assert args[0] == "-o" and args[2] == "--http"
    port = int(args[3].rpartition(":")[2])
    # The tests open several browser contexts, each with its own pool of up to 6 connections and
    # an event stream, all from 127.0.0.1: above the default per-address cap (8, docs/ground.md).
    ground = Ground(Path(args[1]), port, extra_args=(*args[4:], "--max-per-ip", "32")).start()
    secrets = work / "demo" / "secrets"
    browser = Chromium(work)
    yield {"work": work, "ground": ground, "viewer_url": viewer_url, "base": f"http://127.0.0.1:{port}",
           "viewer_token": (secrets / "viewer-token").read_text().strip(),
           "drone_token_file": secrets / "drone-token", "rows": rows, "browser": browser}
    browser.close()
    ground.stop()


def _api(chain, path: str, token: str | None = None, *curl_args: str) -> tuple[int, object]:
    """GET with curl (a client we did not write); returns (status, parsed JSON or raw bytes)."""
    cmd = ["curl", "-s", "-o", "-", "-w", "\n%{http_code}", *curl_args, chain["base"] + path]
    if token:
        cmd[1:1] = ["-H", f"Authorization: Bearer {token}"]
    out = subprocess.run(cmd, capture_output=True, timeout=20).stdout
    body, _, code = out.rpartition(b"\n")
    try:
        return int(code), json.loads(body)
    except ValueError:
        return int(code), body


def _send(chain, n: int = 1, **meta) -> list[str]:
    """n keyframes through a real outbox and the HTTP uplink, with the drone's token."""
    import cv2
    import numpy as np

    from edge.outbox import Outbox, OutboxConfig, make_transport

    ids = []
    root = chain["work"] / f"outbox-{time.monotonic_ns()}"
    with Outbox(OutboxConfig(root=str(root), vehicle="demo")) as box:
        for i in range(n):
            img = np.full((360, 640, 3), 235, np.uint8)
            cv2.putText(img, "EXIT", (180, 220), cv2.FONT_HERSHEY_SIMPLEX, 4, (0, 0, 220), 12)
            ids.append(box.enqueue(img, {"t": 100.0 + i, **meta}, 0.9).id)
        drain_all(box, make_transport("http", {"url": chain["ground"].url, "token_file": str(chain["drone_token_file"])}))
    return ids


def _mask_png() -> str:
    import base64

    import cv2
    import numpy as np

    mask = np.zeros((90, 160), np.uint8)
    mask[40:60, 45:115] = 255
    return base64.b64encode(cv2.imencode(".png", mask)[1].tobytes()).decode()


def test_keyframes_appear_live_and_a_click_shows_the_detail(chain):
    status, page = _api(chain, "/v1/vehicles/demo/keyframes?limit=1000", chain["viewer_token"])
    assert status == 200
    listed = page["keyframes"]
    assert len(listed) == len(chain["rows"])  # everything the demo selected reached the ground
    tab = chain["browser"].page()
    tab.goto(chain["viewer_url"])  # the demo's URL: the token rides in the fragment
    tab.wait(f"{TILES} === {len(listed)}", 20, f"{len(listed)} keyframe tiles")
    assert tab.eval("location.hash") == ""  # the page dropped the token from the address bar
    assert tab.eval("[...document.querySelectorAll('#grid .tile')].map(t => t.dataset.id)") == [k["id"] for k in listed]
    tab.wait("document.querySelector('#grid .tile img').naturalWidth > 0", 10, "the newest tile's image")
    _, track = _api(chain, "/v1/vehicles/demo/track", chain["viewer_token"])
    assert track["points"] and tab.eval("document.querySelectorAll('#track circle.kf').length") == len(track["points"])

    # A click on a tile opens its detail: image, time, pose, scores, the base keyframe it replaced.
    k = next(k for k in listed if k["pose"] and k["pose"].get("lat") is not None)
    tab.click(f'#grid .tile[data-id="{k["id"]}"]')
    tab.wait("!document.getElementById('detail').hidden && document.getElementById('detail-img').naturalWidth > 0",
             10, "the detail panel with its image")
    text = tab.eval("document.getElementById('detail').innerText")
    assert k["id"] in text and f"{k['pose']['lat']:.7f}, {k['pose']['lon']:.7f}" in text
    assert f"frame {k['base_frame']} ({k['base_reason']})" in text and f"{k['sc_quality']:.3f}" in text
    assert tab.eval("document.getElementById('detail-words').hidden") is True  # the demo's envelopes carry no words

    tab.press("Escape")
    tab.wait("document.getElementById('detail').hidden", 5, "Esc to close the detail")

    # Live: a keyframe with words and a text mask arrives while the page is open (no reload).
    tab.eval("window.stillTheSamePage = true")
    pose = {"t": 1.0, "lat": k["pose"]["lat"] + 2e-4, "lon": k["pose"]["lon"] + 2e-4, "alt": 600.0, "relative_alt": 30.0,
            "extrapolated": False, "max_age_s": 0.1}
    new_id, = _send(chain, frame=9999, base_frame=9990, base_reason="translation", sc_quality=0.8, sc_semantic=0.97,
                    text_fraction=0.05, pose=pose, words=[{"text": "EXIT", "conf": 0.93}], words_by="tesseract",
                    text_mask=_mask_png())
    tab.wait(f"{TILES} === {len(listed) + 1}", 15, "the new keyframe to appear")
    assert tab.eval("window.stillTheSamePage") is True
    assert tab.eval("document.querySelector('#grid .tile').dataset.id") == new_id  # newest first
    # The new keyframe is on the track too; a click on a point of it opens that keyframe.
    tab.wait(f"document.querySelectorAll('#track circle.kf').length === {len(track['points']) + 1}", 10,
             "the new keyframe on the track")
    tab.click(f'#track circle.kf[data-id="{k["id"]}"]')
    tab.wait(f"document.getElementById('detail-title').textContent.endsWith({json.dumps(k['id'])})", 10,
             "the track point's keyframe")
    # The grid is re-rendered when the live list refreshes; a click whose press and release
    # straddle that lands on a replaced node and is lost (seen on a loaded 2-core box), so the
    # click is repeated until the detail shows the new keyframe, at most three times.
    title = f"document.getElementById('detail-title').textContent.endsWith({json.dumps(new_id)})"
    for _ in range(3):
        tab.click(f'#grid .tile[data-id="{new_id}"]')
        try:
            tab.wait(title, 5, "the new keyframe's detail")
            break
        except TimeoutError:
            continue
    tab.wait(title, 1, "the new keyframe's detail")
    tab.wait("!document.getElementById('detail-words').hidden", 10, "the words read")
    assert tab.eval("[...document.querySelectorAll('#words li')].map(li => li.textContent)") == ["EXIT"]
    tab.wait("document.getElementById('detail-mask').naturalWidth === 160 && !document.getElementById('detail-mask').hidden",
             10, "the text mask over the image")
    assert "frame 9990 (translation)" in tab.eval("document.getElementById('detail-fields').innerText")

    # Link health follows: the stored count, and a refusal (an envelope for another vehicle: 403).
    _refused_upload(chain)
    tab.wait("document.getElementById('refusals').innerText.includes('403')", 15, "the refusal in the link health")
    health = tab.eval("document.getElementById('health').innerText")
    assert f"{len(listed) + 1} keyframes" in health and "keyframes/s" in health and "last received" in health
    tab.eval("window.scrollTo(0, 0)")
    shot = tab.screenshot(ARTIFACTS / "ground-viewer.png")
    assert shot.stat().st_size > 20_000
    # A ground station's CAMERA_IMAGE_CAPTURED.file_url opens its keyframe (docs/daemon.md).
    from urllib.parse import quote

    tab.goto(chain["base"] + "/viewer/?open=" + quote(f"mininet-edge://demo/{k['id']}", safe=""))
    tab.wait(f"document.getElementById('detail-title').textContent === {json.dumps('demo / ' + k['id'])}", 15,
             "the keyframe a file_url names")
    # Nothing came from outside the host, and nothing failed or broke the page's CSP.
    assert all(u.startswith(chain["base"] + "/") or u.startswith("about:") for u in tab.requests), tab.requests
    assert tab.errors == []


def _refused_upload(chain) -> None:
    from edge.outbox import envelope as env_mod
    from edge.outbox.transports.http import CONTENT_TYPE

    blob = env_mod.encode(env_mod.Envelope("refused1", "intruder", time.time(), 1.0, b"\xff\xd8\xff", {}))
    token = chain["drone_token_file"].read_text().strip()
    out = subprocess.run(["curl", "-s", "-o", "/dev/null", "-w", "%{http_code}", "-H", f"Authorization: Bearer {token}",
                          "-H", f"Content-Type: {CONTENT_TYPE}", "--data-binary", "@-", chain["ground"].url],
                         input=blob, capture_output=True, timeout=20).stdout
    assert out == b"403"


def test_an_unauthenticated_browser_sees_nothing(chain):
    tab = chain["browser"].page()  # a fresh browser context: no cookie
    tab.goto(chain["base"] + "/viewer/")
    tab.wait("!document.getElementById('login').hidden", 10, "the log-in form")
    assert tab.eval("document.getElementById('app').hidden") is True and tab.eval(TILES) == 0
    _, page = _api(chain, "/v1/vehicles/demo/keyframes", chain["viewer_token"])
    item = page["keyframes"][0]
    for path in ("/v1/vehicles", "/v1/vehicles/demo/keyframes", item["url"], item["image_url"],
                 "/v1/vehicles/demo/track", "/v1/vehicles/demo/stats"):
        assert tab.eval(f"fetch({json.dumps(path)}).then(r => r.status)") == 401, path
    tab.type_into("#token", "not-a-token-" + "x" * 40)
    tab.click("#login-form button")
    tab.wait("document.getElementById('login-error').textContent.includes('not known')", 10, "the refusal")
    assert tab.eval(TILES) == 0 and tab.eval("document.getElementById('app').hidden") is True
    assert tab.eval("document.querySelectorAll('img[src]').length") == 0  # no keyframe was drawn
    tab.screenshot(ARTIFACTS / "ground-viewer-login.png")
    # The right token in the same form logs in.
    tab.eval("document.getElementById('token').value = ''")
    tab.type_into("#token", chain["viewer_token"])
    tab.click("#login-form button")
    tab.wait(f"{TILES} > 0", 15, "the keyframes after logging in")
    tab.click("#logout")
    tab.wait("!document.getElementById('login').hidden", 10, "the log-in form after logging out")
    assert tab.eval("fetch('/v1/vehicles').then(r => r.status)") == 401


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl not installed")
def test_the_json_api_with_curl(chain, tmp_path):
    viewer, drone = chain["viewer_token"], chain["drone_token_file"].read_text().strip()
    assert _api(chain, "/v1/vehicles")[0] == 401
    assert _api(chain, "/v1/vehicles", "wrong-" + "y" * 40)[0] == 401
    status, everything = _api(chain, "/v1/vehicles", viewer)
    assert status == 200 and "demo" in [v["vehicle"] for v in everything["vehicles"]] and "unidentified" in everything
    # The drone's own token shows that drone only, and nothing of anyone else.
    status, mine = _api(chain, "/v1/vehicles", drone)
    assert status == 200 and [v["vehicle"] for v in mine["vehicles"]] == ["demo"] and "unidentified" not in mine
    if "intruder" in [v["vehicle"] for v in everything["vehicles"]]:
        assert _api(chain, "/v1/vehicles/intruder/stats", drone)[0] == 404
    status, page = _api(chain, "/v1/vehicles/demo/keyframes?limit=1", viewer)
    assert status == 200 and len(page["keyframes"]) == 1 and page["next"]
    status, older = _api(chain, f"/v1/vehicles/demo/keyframes?limit=1&before={page['next']}", viewer)
    assert status == 200 and older["keyframes"][0]["id"] != page["keyframes"][0]["id"]
    k = page["keyframes"][0]
    status, jpeg = _api(chain, k["image_url"], viewer)
    assert status == 200 and jpeg[:2] == b"\xff\xd8"
    status, rec = _api(chain, k["url"], viewer)
    assert status == 200 and rec["payload_sha256"] and rec["meta"] and rec["received"]["via"] == "http"
    status, stats = _api(chain, "/v1/vehicles/demo/stats?window_s=300&bin_s=30", viewer)
    assert status == 200 and len(stats["bins"]["items"]) == 10 and stats["keyframes"] >= len(chain["rows"])
    assert _api(chain, "/v1/vehicles/demo/stats?window_s=nan", viewer)[0] == 400
    assert _api(chain, "/v1/vehicles/demo/keyframes?order=sideways", viewer)[0] == 400
    assert _api(chain, "/v1/vehicles/../keyframes", viewer)[0] == 404
    # A browser-style session: log in with the token once, then the cookie alone.
    jar = tmp_path / "cookies"
    out = subprocess.run(["curl", "-s", "-i", "-c", str(jar), "-d", f"token={viewer}", chain["base"] + "/v1/session"],
                         capture_output=True, text=True, timeout=20).stdout
    assert out.startswith("HTTP/1.1 200") and re.search(r"Set-Cookie: edge_ground_session=\S+; .*HttpOnly; SameSite=Strict", out)
    assert viewer not in jar.read_text()  # the cookie is derived from the token, not the token
    assert _api(chain, "/v1/vehicles", None, "-b", str(jar))[0] == 200
    tampered = jar.read_text().replace("viewer~", "viewer2~")
    jar.write_text(tampered)
    assert _api(chain, "/v1/vehicles", None, "-b", str(jar))[0] == 401
