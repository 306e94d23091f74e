"""MQTT uplink over TLS with a login, against a Mosquitto that lets no one else in (loopback)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport
from edge.outbox import envelope as env_mod
from ground.mqtt import GroundMQTTSubscriber
from ground.store import GroundStore
from edge.outbox.transports.mqtt import MQTTSecurity, new_client

from helpers import jpeg, wait_for
from helpers import FAST, MOSQUITTO, MOSQUITTO_PASSWD, OPENSSL, SecureMosquitto, TestPKI, drain_all, secret_file

pytestmark = [
    pytest.mark.skipif(MOSQUITTO is None or MOSQUITTO_PASSWD is None or OPENSSL is None,
                       reason="needs Debian's mosquitto (with mosquitto_passwd) and openssl "
                              "(listed in scripts/system-packages.txt)"),
    pytest.mark.slow,  # a TLS broker and its clients, for real
]

PASSWORDS = {"uav1": "uav1-pw-5b0c1e7d", "uav2": "uav2-pw-90af22c1", "ground": "ground-pw-77e1d0aa"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    p = TestPKI(tmp_path_factory.mktemp("pki"))
    p.client = p.leaf("uav1")
    return p


@pytest.fixture(scope="module")
def broker(tmp_path_factory, pki):
    d = tmp_path_factory.mktemp("broker")
    b = SecureMosquitto(d, pki, PASSWORDS).start()
    yield b
    b.stop()


@pytest.fixture()
def pwfiles(tmp_path):
    return {u: secret_file(tmp_path / f"{u}.pw", pw + "\n") for u, pw in PASSWORDS.items()}


@pytest.fixture()
def ground(tmp_path, broker, pki, pwfiles):
    store = GroundStore(tmp_path / "ground")
    sec = MQTTSecurity(ca_file=str(pki.ca), username="ground", password_file=str(pwfiles["ground"]))
    # A fresh client id per test: the broker keeps persistent sessions between tests otherwise.
    sub = GroundMQTTSubscriber(store, "127.0.0.1", broker.port, client_id=f"ground-{tmp_path.name}", security=sec)
    sub.start()
    assert sub.connected.wait(10), "ground could not log in to the broker"
    yield store
    sub.stop()
    store.close()


def mqtt_settings(broker, pki, tmp_path, **kw):
    s = {"host": "127.0.0.1", "port": broker.port, "ca_file": str(pki.ca), "connect_wait_s": 2.0,
         "client_id": f"uav-{tmp_path.name}-{len(kw)}"}
    s.update(kw)
    return s


def new_box(tmp_path, vehicle="uav1", name="box") -> Outbox:
    return Outbox(OutboxConfig(root=str(tmp_path / name), vehicle=vehicle, min_free_bytes=0))


def run(up: Uplink):
    stop = threading.Event()
    t = threading.Thread(target=up.run, args=(stop,), daemon=True)
    t.start()
    return stop, t


def test_our_vehicle_delivers_over_tls_with_its_login_and_the_password_never_shows(
        tmp_path, broker, pki, ground, pwfiles, caplog):
    caplog.set_level(logging.DEBUG)
    box = new_box(tmp_path)
    rng = np.random.default_rng(0)
    sent = {box.enqueue(jpeg(rng, 64, 48), {"i": i}).id for i in range(5)}
    t = make_transport("mqtt", mqtt_settings(broker, pki, tmp_path, username="uav1",
                                             password_file=str(pwfiles["uav1"])))
    up = Uplink(box, t, UplinkConfig(**FAST))
    try:
        assert up.drain(30), f"not drained: {up.stats.last_error}"
        text = " ".join([repr(t.config), repr(t.security.password), t.describe(), up.stats.line(),
                         repr(vars(up.stats)), caplog.text])
    finally:
        up.stop()
    assert set(ground.ids()) == sent
    assert "tls/user uav1" in t.describe()
    assert PASSWORDS["uav1"] not in text


@pytest.mark.parametrize("login", ["none", "wrong password"])
def test_a_client_without_valid_credentials_is_refused(tmp_path, broker, pki, ground, login):
    kw = {}
    if login == "wrong password":
        kw = {"username": "uav1", "password_file": str(secret_file(tmp_path / "bad.pw", "guess"))}
    box = new_box(tmp_path)
    box.enqueue(jpeg(np.random.default_rng(1), 32, 24))
    t = make_transport("mqtt", mqtt_settings(broker, pki, tmp_path, connect_wait_s=0.3, **kw))
    up = Uplink(box, t, UplinkConfig(**FAST))
    try:
        assert not up.drain(1.0)
        err = up.stats.last_error
    finally:
        up.stop()
    assert "not connected" in err and "broker refused connection" in err and "authori" in err.lower(), err
    assert up.stats.link_up is False and box.stats().items == 1 and ground.count() == 0


def test_a_broker_we_do_not_trust_is_refused(tmp_path, broker, pwfiles):
    other = TestPKI(tmp_path / "other", "other-ca")  # the broker's certificate is not signed by this CA
    box = new_box(tmp_path)
    box.enqueue(jpeg(np.random.default_rng(2), 32, 24))
    t = make_transport("mqtt", {"port": broker.port, "ca_file": str(other.ca), "username": "uav1",
                                "password_file": str(pwfiles["uav1"]), "connect_wait_s": 1.0})
    up = Uplink(box, t, UplinkConfig(**FAST))
    try:
        assert not up.drain(1.5)
        err = up.stats.last_error
    finally:
        up.stop()
    assert "certificate not trusted" in err, err
    assert box.stats().items == 1


def test_plain_mqtt_to_the_tls_listener_gets_nowhere(tmp_path, broker, pwfiles):
    box = new_box(tmp_path)
    box.enqueue(jpeg(np.random.default_rng(3), 32, 24))
    t = make_transport("mqtt", {"port": broker.port, "username": "uav1", "password_file": str(pwfiles["uav1"]),
                                "connect_wait_s": 0.5})
    up = Uplink(box, t, UplinkConfig(**FAST))
    try:
        assert not up.drain(1.0)
    finally:
        up.stop()
    assert box.stats().items == 1 and up.stats.link_up is False


def _envelope(item_id: str, vehicle: str) -> bytes:
    return env_mod.encode(env_mod.Envelope(item_id, vehicle, time.time(), 1.0, b"\xff\xd8forged", {}))


def test_another_vehicle_cannot_publish_as_ours(tmp_path, broker, pki, ground, pwfiles):
    """uav2 logs in fine, but the ACL drops what it publishes on uav1's topic, and the ground refuses
    an envelope on uav2's own topic that claims to be uav1's."""
    c = new_client(f"intruder-{tmp_path.name}")
    MQTTSecurity(ca_file=str(pki.ca), username="uav2", password_file=str(pwfiles["uav2"])).apply(c)
    connected = threading.Event()
    c.on_connect = lambda cl, u, f, rc, p=None: (not rc.is_failure) and connected.set()
    c.connect("127.0.0.1", broker.port)
    c.loop_start()
    try:
        assert connected.wait(10)
        c.publish("edge/uav1/keyframes/forged1", _envelope("forged1", "uav1"), qos=1).wait_for_publish(5)
        c.publish("edge/uav2/keyframes/forged2", _envelope("forged2", "uav1"), qos=1).wait_for_publish(5)
        c.publish("edge/uav2/keyframes/own", _envelope("own", "uav2"), qos=1).wait_for_publish(5)
        # uav2's own keyframe is delivered (so the two before it have been through the broker) ...
        wait_for(lambda: "own" in ground.ids(), 10, "uav2's own keyframe")
        # ... and then ours, after the forgeries.
        box = new_box(tmp_path)
        real = box.enqueue(jpeg(np.random.default_rng(4), 32, 24)).id
        up = Uplink(box, make_transport("mqtt", mqtt_settings(broker, pki, tmp_path, username="uav1",
                                                              password_file=str(pwfiles["uav1"]))),
                    UplinkConfig(**FAST))
        try:
            assert up.drain(20)
        finally:
            up.stop()
    finally:
        c.loop_stop()
        c.disconnect()
    assert sorted(ground.ids()) == sorted(["own", real])


def test_mutual_tls_client_certificate(tmp_path_factory, tmp_path, pki, pwfiles):
    """With require_certificate, our certificate gets us in; without one the handshake fails."""
    b = SecureMosquitto(tmp_path_factory.mktemp("mtls"), pki, PASSWORDS, require_certificate=True).start()
    try:
        crt, key = pki.client
        results = {}
        for name, extra in (("with cert", {"cert_file": str(crt), "key_file": str(key)}), ("without", {})):
            box = new_box(tmp_path, name=name.replace(" ", "-"))
            box.enqueue(jpeg(np.random.default_rng(5), 32, 24))
            t = make_transport("mqtt", {"port": b.port, "ca_file": str(pki.ca), "username": "uav1",
                                        "password_file": str(pwfiles["uav1"]), "connect_wait_s": 0.1,
                                        "client_id": f"mtls-{name.replace(' ', '-')}", **extra})
            t.bind_vehicle("uav1")
            t.open()
            results[name] = t.wait_connected(3.0 if extra else 1.0)
            t.close()
    finally:
        b.stop()
    assert results == {"with cert": True, "without": False}


def test_edge_ground_cli_logs_in_over_tls(tmp_path, broker, pki, pwfiles):
    import signal
    import subprocess
    import sys

    from helpers import REPO

    proc = subprocess.Popen([sys.executable, "-m", "ground", "--root", str(tmp_path / "g"),
                             "--mqtt", f"127.0.0.1:{broker.port}", "--client-id", f"ground-cli-{tmp_path.name}",
                             "--mqtt-ca", str(pki.ca), "--mqtt-username", "ground",
                             "--mqtt-password-file", str(pwfiles["ground"])],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = proc.stdout.readline()
        assert "ready" in ready and "(tls/user ground)" in ready, ready
        box = new_box(tmp_path)
        ids = {box.enqueue(jpeg(np.random.default_rng(7), 32, 24)).id for _ in range(3)}
        drain_all(box, make_transport("mqtt", mqtt_settings(broker, pki, tmp_path, username="uav1",
                                                             password_file=str(pwfiles["uav1"]))))
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert {p.stem for p in (tmp_path / "g" / "uav1").glob("*.jpg")} == ids
    assert PASSWORDS["ground"] not in ready + err
