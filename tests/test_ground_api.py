"""The ground's read side (ground.api), who may read it (ground.viewer_auth), and the routes that
serve both (ground.viewer), on a real store."""

from __future__ import annotations

import base64
import http.client
import json
import threading
import time

import cv2
import numpy as np
import pytest

from edge.outbox import envelope as env_mod
from edge.outbox.transports.http import CONTENT_TYPE
from ground.api import GroundAPI
from ground.http import GroundHTTPServer
from ground.receiver import RateLimiter, TokenTable
from ground.store import GroundRefused, GroundStore
from ground.viewer import Viewer
from ground.viewer_auth import COOKIE, ViewerAuth

from helpers import jpeg

TOKENS = {"uav1": "u1-" + "a" * 40, "uav2": "u2-" + "b" * 40}
VIEWERS = {"ops": "op-" + "c" * 40}


def _envelope(item_id: str, vehicle: str = "uav1", created: float = 1000.0, seed: int = 0, **meta) -> bytes:
    payload = jpeg(np.random.default_rng(seed), 64, 48)
    return env_mod.encode(env_mod.Envelope(item_id, vehicle, created, float(meta.pop("priority", 0.5)), payload, meta))


def _pose(lat: float, lon: float) -> dict:
    return {"t": 1.0, "lat": lat, "lon": lon, "alt": 600.0, "relative_alt": 20.0, "ned": [1.0, 2.0, -20.0],
            "rpy_deg": [0.0, 1.0, 90.0], "extrapolated": False, "max_age_s": 0.2}


def _png(w: int = 32, h: int = 16) -> bytes:
    m = np.zeros((h, w), np.uint8)
    m[4:12, 8:24] = 255
    return cv2.imencode(".png", m)[1].tobytes()


@pytest.fixture()
def store(tmp_path):
    s = GroundStore(tmp_path / "ground")
    yield s
    s.close()


def test_keyframes_newest_first_by_capture_or_arrival_with_a_cursor(store):
    api = GroundAPI(store)
    # The uplink sends the highest priority first: arrival order is not capture order.
    for i, created in enumerate([1005.0, 1001.0, 1003.0, 1002.0, 1004.0]):
        store.store(_envelope(f"k{i}", created=created, seed=i, frame=i, pose=_pose(-35.0 + i * 1e-4, 149.0)), "http")
        time.sleep(0.002)
    captured = [k["id"] for k in api.keyframes("uav1")["keyframes"]]
    assert captured == ["k0", "k4", "k2", "k3", "k1"]
    assert [k["id"] for k in api.keyframes("uav1", order="received")["keyframes"]] == ["k4", "k3", "k2", "k1", "k0"]
    seen, cursor = [], None
    while True:  # pages of two, each starting where the last ended
        page = api.keyframes("uav1", limit=2, before=cursor)
        seen += [k["id"] for k in page["keyframes"]]
        cursor = page["next"]
        if cursor is None:
            break
    assert seen == captured
    track = api.track("uav1")
    assert [p["id"] for p in track["points"]] == captured[::-1]  # the flight in capture order
    assert track["points"][0]["lat"] == pytest.approx(-35.0 + 1e-4) and track["points"][0]["ned"] == [1.0, 2.0, -20.0]
    assert api.keyframes("uav2")["keyframes"] == []
    for bad in ({"order": "sideways"}, {"limit": 0}, {"limit": 5000}, {"before": "garbage"}):
        with pytest.raises(ValueError):
            api.keyframes("uav1", **bad)


def test_one_keyframe_its_image_words_and_mask(store):
    api = GroundAPI(store)
    blob = _envelope("k1", frame=42, base_frame=40, base_reason="translation", window=[38, 44], sc_quality=0.7,
                     sc_semantic=0.9, text_fraction=0.04, pose=_pose(-35.1, 149.2), words=["EXIT", {"text": "STOP", "conf": 0.8}],
                     words_by="tesseract", text_mask="data:image/png;base64," + base64.b64encode(_png()).decode())
    store.store(blob, "mqtt")
    k = api.keyframe("uav1", "k1")
    assert (k["frame"], k["base_frame"], k["base_reason"], k["window"]) == (42, 40, "translation", [38, 44])
    assert (k["sc_quality"], k["sc_semantic"], k["pose"]["lat"], k["received"]["via"]) == (0.7, 0.9, -35.1, "mqtt")
    assert k["words"] == [{"text": "EXIT"}, {"text": "STOP", "conf": 0.8}] and k["words_by"] == "tesseract"
    assert k["has_mask"] and api.mask("uav1", "k1") == _png()
    assert api.image("uav1", "k1") == (env_mod.decode(blob).payload, "image/jpeg")
    assert api.keyframe("uav2", "k1") is None and api.image("uav2", "k1") is None  # another vehicle's id: nothing
    assert api.keyframe("uav1", "nope") is None


def test_a_ground_stations_file_url_names_a_keyframe(store):
    api = GroundAPI(store)
    store.store(_envelope("k1"), "http")
    for url in ("mininet-edge://uav1/k1", "http://ground:8080/v1/keyframes/uav1/k1.jpg", "outbox:k1"):
        assert api.resolve(url) == ("uav1", "k1"), url
    for url in ("mininet-edge://uav2/k1", "mininet-edge://uav1/nope", "mininet-edge://uav1/../k1", "ftp://x/uav1/k1.jpg",
                "http://ground/v1/keyframes/uav1/k1.png", "", "outbox:"):
        assert api.resolve(url) is None, url


def test_what_a_drone_sent_is_type_checked(store):
    api = GroundAPI(store)
    store.store(_envelope("k1", frame="42", sc_quality=True, sc_semantic=[1], base_reason={"x": 1},
                          pose={"lat": 95.0, "lon": 149.0, "ned": [1, "2", 3], "rpy_deg": "up"},
                          words=[1, {"text": 5}, "ok", {"text": "A", "box": [1, 2]}],
                          text_mask=base64.b64encode(b"GIF89a not a png").decode()), "http")
    k = api.keyframe("uav1", "k1")
    assert (k["frame"], k["sc_quality"], k["sc_semantic"], k["base_reason"]) == (None, None, None, None)
    assert k["pose"] is None  # a latitude of 95 is no position, and the NED has a string in it
    assert k["words"] == [{"text": "ok"}, {"text": "A"}]
    assert not k["has_mask"] and api.mask("uav1", "k1") is None
    store.store(_envelope("k2", seed=1, text_mask="%%% not base64"), "http")
    assert api.mask("uav1", "k2") is None


def test_link_health_counts_arrivals_duplicates_bytes_and_refusals(store):
    api = GroundAPI(store)
    blobs = [_envelope(f"k{i}", seed=i) for i in range(3)]
    for b in blobs:
        store.store(b, "http", vehicle="uav1")
    store.store(blobs[0], "http", vehicle="uav1")  # a re-send after a lost ack
    with pytest.raises(GroundRefused):
        store.store(_envelope("k9", vehicle="uav2"), "http", vehicle="uav1")  # uav1 posing as uav2: 403
    with pytest.raises(env_mod.EnvelopeError):
        store.store(b"garbage", "http", vehicle="uav1")  # 400
    store.note_refusal(None, 401, "invalid token")  # an unknown sender
    s = api.stats("uav1", window_s=60, bin_s=5)
    assert len(s["bins"]["items"]) == 12 and sum(s["bins"]["items"]) == 3 and sum(s["bins"]["duplicates"]) == 1
    assert sum(s["bins"]["bytes"]) == sum(map(len, blobs)) + len(blobs[0])
    assert s["rates"]["window"]["items_per_s"] == pytest.approx(3 / 60)
    assert s["rates"]["last_minute"]["bytes_per_s"] == pytest.approx(sum(s["bins"]["bytes"]) / 60)
    assert s["keyframes"] == 3 and s["duplicates"] == 1 and time.time() - s["last_arrival"] < 60
    assert {r["code"]: r["count"] for r in s["refusals"]["by_code"]} == {400: 1, 403: 1}
    v = api.vehicles()
    assert [(x["vehicle"], x["keyframes"], x["refusals"]) for x in v["vehicles"]] == [("uav1", 3, 2)]
    assert v["unidentified"]["refusals"] == 1
    assert "unidentified" not in api.vehicles(frozenset({"uav1"}))
    assert api.vehicles(frozenset({"uav2"}))["vehicles"] == []
    with pytest.raises(ValueError):
        api.stats("uav1", window_s=5)


def test_refusal_counts_are_batched_and_survive_a_restart(tmp_path):
    store = GroundStore(tmp_path / "g")
    for _ in range(500):  # a flood: counted in memory, written about once a second
        store.note_refusal("uav1", 429, "rate limit")
    store.close()  # writes what is pending
    store = GroundStore(tmp_path / "g")
    try:
        assert GroundAPI(store).stats("uav1")["refusals"]["by_code"][0]["count"] == 500
    finally:
        store.close()


def _tables(tmp_path):
    from helpers import secret_file

    tokens = TokenTable.load(str(secret_file(tmp_path / "tokens", "".join(f"{v} {t}\n" for v, t in TOKENS.items()))))
    viewers = TokenTable.load(str(secret_file(tmp_path / "viewers", "".join(f"{v} {t}\n" for v, t in VIEWERS.items()))))
    return tokens, viewers


def test_who_may_look(tmp_path):
    tokens, viewers = _tables(tmp_path)
    now = [1_000_000.0]
    auth = ViewerAuth(tokens, viewers, clock=lambda: now[0])
    uav1 = auth.identify(f"Bearer {TOKENS['uav1']}", None)
    assert uav1.vehicles == frozenset({"uav1"}) and uav1.may_see("uav1") and not uav1.may_see("uav2")
    ops = auth.identify(f"bearer {VIEWERS['ops']}", None)
    assert ops.kind == "viewer" and ops.vehicles is None
    assert auth.identify("Bearer wrong", None) is None and auth.identify(None, None) is None
    # The session cookie: derived from the token, never the token, and checked against it.
    value = auth.session_value(ops)
    assert VIEWERS["ops"] not in value and value.startswith("viewer~ops~")
    assert auth.identify(None, f"other=1; {COOKIE}={value}").name == "ops"
    kind, name, expiry, mac = value.split("~")
    assert auth.identify(None, f"{COOKIE}=vehicle~uav1~{expiry}~{mac}") is None  # one cookie, another principal
    assert auth.identify(None, f"{COOKIE}={kind}~{name}~{int(expiry) + 999}~{mac}") is None  # a longer life
    assert auth.identify(None, f"{COOKIE}=garbage") is None
    now[0] += auth.session_s + 1
    assert auth.identify(None, f"{COOKIE}={value}") is None  # expired
    # A token taken out of the file (at the next start) ends its sessions too.
    other_viewers = TokenTable({"ops": b"op-" + b"d" * 40})
    assert ViewerAuth(tokens, other_viewers, clock=lambda: now[0] - auth.session_s).identify(
        None, f"{COOKIE}={value}") is None
    # Mutual TLS: a vehicle's token only with that vehicle's certificate.
    mtls = ViewerAuth(tokens, viewers, client_ca=True)
    assert mtls.login(TOKENS["uav1"], cert_vehicle="uav2") is None and mtls.login(TOKENS["uav1"], "uav1").name == "uav1"
    assert ViewerAuth(None, None, client_ca=True).identify(None, None, "uav2").vehicles == frozenset({"uav2"})
    assert ViewerAuth().identify(None, None).kind == "open"


@pytest.fixture()
def served(tmp_path):
    tokens, viewers = _tables(tmp_path)
    store = GroundStore(tmp_path / "served")
    limiter = RateLimiter(0.5, 5)
    srv = GroundHTTPServer(store, "127.0.0.1", 0, tokens=tokens, limiter=limiter)
    srv.viewer = Viewer(GroundAPI(store), ViewerAuth(tokens, viewers), limiter=limiter)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    yield srv
    srv.shutdown()
    srv.server_close()
    store.close()


def _req(srv, method: str, path: str, token: str | None = None, body: bytes | None = None,
         headers: dict | None = None) -> tuple[int, bytes, dict]:
    conn = http.client.HTTPConnection(*srv.server_address[:2], timeout=5)
    h = dict(headers or {})
    if token:
        h["Authorization"] = f"Bearer {token}"
    try:
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        return r.status, r.read(), {k.lower(): v for k, v in r.getheaders()}
    finally:
        conn.close()


@pytest.mark.slow
def test_the_routes_keep_each_vehicle_to_itself(served):
    for v in ("uav1", "uav2"):
        code, _, _ = _req(served, "POST", "/v1/keyframes", TOKENS[v], _envelope(f"{v}-k1", vehicle=v),
                          {"Content-Type": CONTENT_TYPE})
        assert code == 200
    code, body, h = _req(served, "GET", "/v1/vehicles", TOKENS["uav1"])
    assert code == 200 and [x["vehicle"] for x in json.loads(body)["vehicles"]] == ["uav1"]
    assert "default-src 'none'" in h["content-security-policy"] and h["cache-control"] == "no-store"
    for path in ("/v1/vehicles/uav2/keyframes", "/v1/vehicles/uav2/keyframes/uav2-k1/image", "/v1/vehicles/uav2"):
        assert _req(served, "GET", path, TOKENS["uav1"])[0] == 404  # another vehicle's: as if it did not exist
    code, img, h = _req(served, "GET", "/v1/vehicles/uav2/keyframes/uav2-k1/image", VIEWERS["ops"])
    assert code == 200 and img[:2] == b"\xff\xd8" and h["content-type"] == "image/jpeg" and h["x-content-type-options"] == "nosniff"
    assert _req(served, "GET", "/v1/vehicles/uav1/keyframes/uav1-k1/mask", VIEWERS["ops"])[0] == 404
    # The receiver's item URL (the daemon's file_url with an HTTP uplink) is the image, under the same rules.
    assert _req(served, "GET", "/v1/keyframes/uav2/uav2-k1.jpg", VIEWERS["ops"])[1] == img
    assert _req(served, "GET", "/v1/keyframes/uav2/uav2-k1.jpg", TOKENS["uav1"])[0] == 404
    assert _req(served, "GET", "/v1/keyframes/uav2/uav2-k1.jpg")[0] == 401
    code, body, _ = _req(served, "GET", "/v1/resolve?file_url=mininet-edge://uav2/uav2-k1", VIEWERS["ops"])
    assert code == 200 and json.loads(body)["image_url"] == "/v1/vehicles/uav2/keyframes/uav2-k1/image"
    assert _req(served, "GET", "/v1/resolve?file_url=mininet-edge://uav2/uav2-k1", TOKENS["uav1"])[0] == 404
    # The page needs no login (it holds no data); the data does.
    code, page, h = _req(served, "GET", "/viewer/")
    assert code == 200 and b"viewer.js" in page and "script-src 'self'" in h["content-security-policy"]
    assert _req(served, "GET", "/")[2]["location"] == "/viewer/"
    assert _req(served, "GET", "/v1/vehicles")[0] == 401
    # Log in (JSON), then the cookie alone; log out clears it.
    code, body, h = _req(served, "POST", "/v1/session", body=json.dumps({"token": VIEWERS["ops"]}).encode(),
                         headers={"Content-Type": "application/json"})
    assert code == 200 and json.loads(body)["kind"] == "viewer" and "HttpOnly; SameSite=Strict" in h["set-cookie"]
    cookie = h["set-cookie"].split(";", 1)[0]
    assert _req(served, "GET", "/v1/me", headers={"Cookie": cookie})[0] == 200
    assert "Max-Age=0" in _req(served, "POST", "/v1/session/logout")[2]["set-cookie"]
    assert _req(served, "POST", "/v1/session", body=b"x" * 5000)[0] == 413
    # Guessing is rate limited per address, as on the receiver.
    codes = [_req(served, "POST", "/v1/session", body=b"token=wrong")[0] for _ in range(8)]
    assert codes[0] == 401 and codes[-1] == 429
    # Refusals on the receiver show in the link health of the sender (or as unidentified).
    assert _req(served, "POST", "/v1/keyframes", "bad-token", b"x", {"Content-Type": CONTENT_TYPE})[0] in (401, 429)
    assert _req(served, "POST", "/v1/keyframes", TOKENS["uav1"], b"x", {"Content-Type": "text/plain"})[0] == 415
    code, body, _ = _req(served, "GET", "/v1/vehicles/uav1/stats", VIEWERS["ops"])
    assert {r["code"]: r["count"] for r in json.loads(body)["refusals"]["by_code"]} == {415: 1}
    assert json.loads(_req(served, "GET", "/v1/vehicles", VIEWERS["ops"])[1])["unidentified"]["refusals"] >= 1
