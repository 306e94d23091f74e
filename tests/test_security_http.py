"""edge-ground's HTTP receiver lets no one in: tokens, (mutual) TLS, size/type/schema checks,
path-safe ids, replay de-duplication, per-vehicle rate limits. All on 127.0.0.1."""

from __future__ import annotations

import http.client
import json
import ssl
import time

import numpy as np
import pytest

from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport
from edge.outbox import envelope as env_mod
from edge.outbox.transports.http import CONTENT_TYPE
from ground.receiver import RateLimiter, TokenTable
from edge.security.tls import client_context, server_context

from helpers import ground_db, jpeg, raw_envelope
from helpers import FAST, OPENSSL, TestPKI, drain_all, secret_file

TOKENS = {"uav1": "t1-" + "a" * 40, "uav2": "t2-" + "b" * 40}


@pytest.fixture()
def token_file(tmp_path):
    return secret_file(tmp_path / "tokens", "# vehicle token\n" + "".join(f"{v} {t}\n" for v, t in TOKENS.items()))


def envelope(item_id="k1", vehicle="uav1", payload=b"\xff\xd8keyframe", **meta) -> bytes:
    return env_mod.encode(env_mod.Envelope(item_id, vehicle, time.time(), 1.0, payload, meta))


def post(srv, body: bytes, token: str | None = None, ctype: str = CONTENT_TYPE, context=None,
         headers: dict | None = None) -> tuple[int, dict, dict]:
    host, port = srv.server_address[:2]
    conn = (http.client.HTTPSConnection(host, port, timeout=5, context=context) if context
            else http.client.HTTPConnection(host, port, timeout=5))
    h = {"Content-Type": ctype, **(headers or {})}
    if token is not None:
        h["Authorization"] = f"Bearer {token}"
    try:
        conn.request("POST", "/v1/keyframes", body=body, headers=h)
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"{}"), dict(r.getheaders())
    finally:
        conn.close()


def test_missing_and_wrong_tokens_are_refused_and_store_nothing(serve, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)))
    body = envelope()
    code, resp, hdrs = post(srv, body)
    assert code == 401 and "Bearer" in hdrs["WWW-Authenticate"]
    assert post(srv, body, token="t1-" + "a" * 39 + "b")[0] == 401  # one character off
    assert post(srv, body, token="")[0] == 401
    # uav2's valid token does not let it deliver uav1's keyframes
    code, resp, _ = post(srv, body, token=TOKENS["uav2"])
    assert code == 403 and "uav2" in resp["error"]
    assert srv.store.count() == 0
    assert post(srv, body, token=TOKENS["uav1"])[:2] == (200, {"id": "k1", "duplicate": False})
    assert srv.store.ids() == ["k1"]


def test_oversize_body_wrong_type_and_no_length_are_refused_before_reading(serve):
    srv = serve(max_body_bytes=4096)
    big = envelope(payload=b"\xff\xd8" + bytes(10_000))
    code, resp, hdrs = post(srv, big)
    assert code == 413 and "1..4096" in resp["error"] and hdrs.get("Connection") == "close"
    code, resp, _ = post(srv, envelope(), ctype="application/json")
    assert code == 415 and CONTENT_TYPE in resp["error"]
    assert post(srv, envelope(), ctype="")[0] == 415
    assert srv.store.count() == 0
    assert post(srv, envelope())[0] == 200  # the same receiver takes a proper request


@pytest.mark.parametrize("header, field", [
    ({"id": "k1", "vehicle": "uav1", "priority": "high"}, "priority"),
    ({"id": "k1", "vehicle": "uav1", "meta": ["not", "an", "object"]}, "meta"),
    ({"id": "k1", "vehicle": "uav1", "owner": "root"}, "Additional properties"),
    ({"id": "k1", "vehicle": "uav1", "content_type": "text/html"}, "content_type"),
    ({"id": "k1", "vehicle": "uav1", "payload_sha256": "ZZ" * 32}, "payload_sha256"),
    ({"id": "k1", "vehicle": "uav1", "created": -5}, "created"),
])
def test_malformed_metadata_is_refused_by_the_schema(serve, header, field):
    srv = serve()
    code, resp, _ = post(srv, raw_envelope(header))
    assert code == 400 and "metadata" in resp["error"] and field in resp["error"], resp
    assert srv.store.count() == 0


@pytest.mark.parametrize("item_id, vehicle", [("../../escape", "uav1"), ("k1", ".."), ("a/b", "uav1"),
                                              ("..", "uav1"), ("k1", "uav1/../../x")])
def test_path_traversal_ids_are_refused_and_nothing_lands_outside_the_store(serve, tmp_path, item_id, vehicle):
    srv = serve()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    code, resp, _ = post(srv, raw_envelope({"id": item_id, "vehicle": vehicle}))
    assert code == 400, resp
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert [p for p in after if p not in before and "ground.db" not in p.name] == []
    with pytest.raises(env_mod.EnvelopeError):
        srv.store._vehicle_dir(vehicle, item_id)  # the store's own check agrees


def test_replayed_id_is_acked_as_duplicate_and_stored_once(serve, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)))
    body = envelope("r1", meta_note="first")
    assert post(srv, body, token=TOKENS["uav1"])[:2] == (200, {"id": "r1", "duplicate": False})
    f = srv.store.root / "uav1" / "r1.jpg"
    mtime = f.stat().st_mtime_ns
    # the same id again, even with other bytes: acked as a duplicate, the stored copy kept
    again = envelope("r1", payload=b"\xff\xd8replaced?", meta_note="second")
    assert post(srv, again, token=TOKENS["uav1"])[:2] == (200, {"id": "r1", "duplicate": True})
    assert post(srv, body, token=TOKENS["uav1"])[:2] == (200, {"id": "r1", "duplicate": True})
    assert f.read_bytes() == b"\xff\xd8keyframe" and f.stat().st_mtime_ns == mtime
    db = ground_db(srv.store.root)
    assert db.execute("SELECT COUNT(*), SUM(duplicates) FROM keyframes").fetchone() == (1, 2)
    assert db.execute("SELECT COUNT(*) FROM arrivals").fetchone()[0] == 3
    # another vehicle cannot claim the id (nor have it acked as "already stored")
    code, resp, _ = post(srv, envelope("r1", vehicle="uav2"), token=TOKENS["uav2"])
    assert code == 409


def test_rate_limit_is_per_vehicle(serve, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)), limiter=RateLimiter(0.2, 3))
    codes = [post(srv, envelope(f"a{i}"), token=TOKENS["uav1"])[0] for i in range(4)]
    assert codes == [200, 200, 200, 429]
    code, resp, hdrs = post(srv, envelope("a9"), token=TOKENS["uav1"])
    assert code == 429 and int(hdrs["Retry-After"]) >= 1
    assert post(srv, envelope("b0", vehicle="uav2"), token=TOKENS["uav2"])[0] == 200  # uav2 has its own budget
    assert sorted(srv.store.ids()) == ["a0", "a1", "a2", "b0"]


def test_failed_logins_are_rate_limited_per_address(serve, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)), limiter=RateLimiter(0.2, 3))
    codes = [post(srv, envelope(), token="x" * 40)[0] for _ in range(5)]
    assert codes == [401, 401, 401, 429, 429]


def test_token_table_refuses_short_or_shared_tokens(tmp_path):
    with pytest.raises(ValueError, match="line 1: the token for uav1 must be >= 32"):
        TokenTable.load(str(secret_file(tmp_path / "t1", "uav1 short\n")))
    with pytest.raises(ValueError, match="share a token"):
        TokenTable.load(str(secret_file(tmp_path / "t2", f"uav1 {'c' * 40}\nuav2 {'c' * 40}\n")))
    with pytest.raises(ValueError) as e:
        TokenTable.load(str(secret_file(tmp_path / "t3", f"uav1 {'d' * 40} extra\n")))
    assert "d" * 40 not in str(e.value)  # a token is never echoed in an error


def _box(tmp_path, n=3, vehicle="uav1") -> tuple[Outbox, set]:
    box = Outbox(OutboxConfig(root=str(tmp_path / f"box-{vehicle}"), vehicle=vehicle, min_free_bytes=0))
    rng = np.random.default_rng(0)
    return box, {box.enqueue(jpeg(rng, 48, 32)).id for _ in range(n)}


def test_uplink_with_a_wrong_token_backs_the_link_off_and_keeps_the_items(serve, tmp_path, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)))
    box, ids = _box(tmp_path)
    bad = secret_file(tmp_path / "bad.token", "z" * 40)
    up = Uplink(box, make_transport("http", {"url": srv.url, "token_file": str(bad)}), UplinkConfig(**FAST))
    try:
        assert not up.drain(1.0)
    finally:
        up.stop()
    assert "refused our credentials: 401" in up.stats.last_error
    assert up.stats.link_failures >= 1 and up.stats.item_failures == 0 and box.stats().items == 3


needs_openssl = pytest.mark.skipif(OPENSSL is None, reason="openssl not installed (scripts/system-packages.txt)")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    p = TestPKI(tmp_path_factory.mktemp("pki"))
    p.server = p.leaf("localhost", server=True)
    p.uav1 = p.leaf("uav1")
    p.uav2 = p.leaf("uav2")
    return p


@needs_openssl
def test_uplink_over_https_with_token_delivers_everything(serve, tmp_path, pki, token_file):
    srv = serve(tokens=TokenTable.load(str(token_file)), tls=server_context(*map(str, pki.server)))
    assert srv.url.startswith("https://")
    box, ids = _box(tmp_path, 4)
    tok = secret_file(tmp_path / "uav1.token", TOKENS["uav1"] + "\n")
    t = make_transport("http", {"url": srv.url, "ca_file": str(pki.ca), "token_file": str(tok)})
    drain_all(box, t)
    assert set(srv.store.ids()) == ids
    assert TOKENS["uav1"] not in t.describe() + repr(t.config)


@needs_openssl
def test_https_receiver_we_do_not_trust_is_link_down(serve, tmp_path, pki):
    srv = serve(tls=server_context(*map(str, pki.server)))
    other = TestPKI(tmp_path / "other", "other-ca")
    box, _ = _box(tmp_path, 1)
    up = Uplink(box, make_transport("http", {"url": srv.url, "ca_file": str(other.ca)}), UplinkConfig(**FAST))
    try:
        assert not up.drain(1.0)
    finally:
        up.stop()
    assert "certificate not trusted" in up.stats.last_error and box.stats().items == 1


@needs_openssl
def test_mutual_tls_the_certificate_names_the_vehicle(serve, tmp_path, pki):
    srv = serve(tls=server_context(*map(str, pki.server), client_ca=str(pki.ca)))
    # no client certificate: the handshake itself fails
    with pytest.raises((ssl.SSLError, ConnectionError)):
        post(srv, envelope(), context=client_context(str(pki.ca)))
    uav1 = client_context(str(pki.ca), *map(str, pki.uav1))
    assert post(srv, envelope("m1"), context=uav1)[:2] == (200, {"id": "m1", "duplicate": False})
    code, resp, _ = post(srv, envelope("m2", vehicle="uav2"), context=uav1)  # uav1's cert, uav2's envelope
    assert code == 403
    # and through the uplink, with the certificate in the transport config
    box, ids = _box(tmp_path, 2, vehicle="uav2")
    crt, key = pki.uav2
    drain_all(box, make_transport("http", {"url": srv.url, "ca_file": str(pki.ca), "cert_file": str(crt),
                                             "key_file": str(key)}))
    assert set(srv.store.ids()) == ids | {"m1"}


def test_http_transport_config_refuses_unsafe_settings(tmp_path):
    tok = str(secret_file(tmp_path / "tok", "x" * 40))
    with pytest.raises(ValueError, match="in clear to 10.0.0.5; use an https"):
        make_transport("http", {"url": "http://10.0.0.5:8080/v1/keyframes", "token_file": tok})
    with pytest.raises(ValueError, match="need an https"):
        make_transport("http", {"url": "http://127.0.0.1:8080/v1/keyframes", "ca_file": tok})
    with pytest.raises(ValueError, match="go together"):
        make_transport("http", {"url": "https://127.0.0.1/v1/keyframes", "cert_file": tok})


@needs_openssl
@pytest.mark.slow
def test_edge_ground_cli_serves_https_with_tokens(tmp_path, pki, token_file):
    import signal
    import subprocess
    import sys

    from helpers import REPO, free_port, wait_port

    port = free_port()
    crt, key = pki.server
    proc = subprocess.Popen([sys.executable, "-m", "ground", "--root", str(tmp_path / "g"),
                             "--http", f"127.0.0.1:{port}", "--token-file", str(token_file), "--tls-cert", str(crt),
                             "--tls-key", str(key), "--rate", "50"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        ready = proc.stdout.readline()
        assert "ready" in ready and "https://" in ready and "bearer tokens for 2 vehicle(s), TLS" in ready, ready
        wait_port(port)
        box, ids = _box(tmp_path, 3)
        tok = secret_file(tmp_path / "uav1.token", TOKENS["uav1"])
        drain_all(box, make_transport("http", {"url": f"https://localhost:{port}/v1/keyframes",
                                                 "ca_file": str(pki.ca), "token_file": str(tok)}))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)
    assert {p.stem for p in (tmp_path / "g" / "uav1").glob("*.jpg")} == ids
