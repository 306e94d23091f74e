"""MQTT transport (paho-mqtt, QoS 1).

Topics, with ``<p>`` the topic prefix (default ``edge``) and ``<v>`` the vehicle id::

    <p>/<v>/keyframes/<id>       the envelope, published QoS 1 by the drone
    <p>/<v>/keyframes/<id>/ack   published QoS 1 by edge-ground once the keyframe is stored

The broker's PUBACK only means the broker has it; the item leaves the outbox on the ground's
ack. Both ends use persistent sessions (clean_session=False, fixed client ids) so the broker
keeps acks for a drone that is offline and keyframes for a ground station that is offline.

Security (docs/security.md): ``ca_file`` turns TLS on (the broker's certificate and host name are
verified against it), ``cert_file``/``key_file`` add a client certificate, ``username`` with
``password_file`` log in; the password is read from its file (which must be chmod 600) and never
appears in the config object, logs or status. A login without TLS is refused unless the broker is
on loopback: it would cross the network in clear. The broker's ACL should let vehicle ``<v>`` write
only ``<p>/<v>/keyframes/+`` and read only ``<p>/<v>/keyframes/+/ack``.
"""

from __future__ import annotations

import collections
import logging
import ssl
import sys
import threading
from dataclasses import dataclass
from typing import Any

from ...security.secrets import Secret, read_secret
from ...security.tls import client_context, is_loopback
from .. import envelope as env_mod
from . import LinkDown, Transport
from ..config_dict import from_dict

__all__ = ["MQTTConfig", "MQTTTransport", "MQTTSecurity", "keyframe_topic", "ack_topic", "parse_topic"]

log = logging.getLogger(__name__)


@dataclass
class MQTTConfig:
    host: str = "127.0.0.1"  # broker host
    port: int = 1883  # broker port
    vehicle: str | None = None  # topic level <v>; default (None): the outbox's vehicle, set by the uplink
    topic_prefix: str = "edge"
    client_id: str | None = None  # default: edge-<vehicle>-uplink (must be stable for the persistent session)
    keepalive_s: int = 30
    qos: int = 1
    connect_wait_s: float = 1.0  # open() waits this long for the first connection (then the uplink retries)
    ca_file: str | None = None  # TLS on: verify the broker's certificate and host name against this CA (PEM)
    cert_file: str | None = None  # mutual TLS: our client certificate (PEM) ...
    key_file: str | None = None  # ... and its private key (a secret file: chmod 600)
    username: str | None = None  # broker login ...
    password_file: str | None = None  # ... with the password in this file (chmod 600), never in the config

    def validate(self) -> "MQTTConfig":
        if not self.host:
            raise ValueError("mqtt.host: must be a host name or address")
        if not isinstance(self.port, int) or not 0 < self.port < 65536:
            raise ValueError(f"mqtt.port: must be 1..65535, got {self.port!r}")
        if self.vehicle is not None and not env_mod.valid_name(self.vehicle):
            raise ValueError(f"mqtt.vehicle: must be 1-64 of [A-Za-z0-9_.-], got {self.vehicle!r}")
        if not self.topic_prefix or any(c in self.topic_prefix for c in "+#"):
            raise ValueError(f"mqtt.topic_prefix: must be non-empty without wildcards, got {self.topic_prefix!r}")
        if self.qos not in (1, 2):
            raise ValueError(f"mqtt.qos: must be 1 or 2 (at-least-once needs broker acks), got {self.qos!r}")
        if not self.connect_wait_s >= 0:
            raise ValueError(f"mqtt.connect_wait_s: must be >= 0, got {self.connect_wait_s!r}")
        if not self.keepalive_s > 0:
            raise ValueError(f"mqtt.keepalive_s: must be > 0, got {self.keepalive_s!r}")
        MQTTSecurity.check_keys(self.ca_file, self.cert_file, self.key_file, self.username, self.password_file,
                                "mqtt", host=self.host)
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MQTTConfig":
        return from_dict(cls, "mqtt", d)


def keyframe_topic(prefix: str, vehicle: str, item_id: str) -> str:
    return f"{prefix}/{vehicle}/keyframes/{item_id}"


def ack_topic(prefix: str, vehicle: str, item_id: str) -> str:
    return f"{prefix}/{vehicle}/keyframes/{item_id}/ack"


def parse_topic(prefix: str, topic: str) -> tuple[str, str, bool] | None:
    """-> (vehicle, id, is_ack) for our topics, else None."""
    parts = topic.split("/")
    plen = len(prefix.split("/"))
    if "/".join(parts[:plen]) != prefix:
        return None
    rest = parts[plen:]
    if len(rest) == 3 and rest[1] == "keyframes":
        return rest[0], rest[2], False
    if len(rest) == 4 and rest[1] == "keyframes" and rest[3] == "ack":
        return rest[0], rest[2], True
    return None


class MQTTSecurity:
    """TLS context and login for one paho client (the uplink's and edge-ground's), loaded once.

    Loading checks every file (the key and password files must be chmod 600) and raises a
    ValueError naming the file, so a misconfigured uplink or ground refuses to start."""

    def __init__(self, ca_file: str | None = None, cert_file: str | None = None, key_file: str | None = None,
                 username: str | None = None, password_file: str | None = None, who: str = "mqtt",
                 host: str | None = None, tls_option: str | None = None):
        self.check_keys(ca_file, cert_file, key_file, username, password_file, who, host, tls_option)
        self.tls: ssl.SSLContext | None = (client_context(ca_file, cert_file, key_file, who=who)
                                           if ca_file is not None else None)
        self.username = username
        self.password: Secret | None = (read_secret(password_file, f"{who} password")
                                        if password_file is not None else None)

    @staticmethod
    def check_keys(ca_file, cert_file, key_file, username, password_file, who: str, host: str | None = None,
                   tls_option: str | None = None) -> None:
        """``host``: the broker; a login to anything but loopback needs TLS (``tls_option`` names the
        setting that turns it on, default ``<who>.ca_file``)."""
        for name, v in (("ca_file", ca_file), ("cert_file", cert_file), ("key_file", key_file),
                        ("username", username), ("password_file", password_file)):
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"{who}.{name}: must be a non-empty string, got {v!r}")
        if (cert_file is None) != (key_file is None):
            raise ValueError(f"{who}.cert_file and {who}.key_file go together (mutual TLS needs both)")
        if cert_file is not None and ca_file is None:
            raise ValueError(f"{who}.cert_file needs {who}.ca_file (a client certificate only travels over TLS)")
        if password_file is not None and username is None:
            raise ValueError(f"{who}.password_file needs {who}.username")
        if username is not None and ca_file is None and host is not None and not is_loopback(host):
            raise ValueError(f"{who}.username: without TLS the login would cross the network to {host} in clear;"
                             f" turn TLS on ({tls_option or who + '.ca_file'}) or use a broker on loopback")

    def apply(self, client) -> None:
        if self.tls is not None:
            client.tls_set_context(self.tls)
        if self.username is not None:
            client.username_pw_set(self.username, self.password.text() if self.password else None)

    def describe(self) -> str:
        parts = ["tls" if self.tls is not None else "plain"]
        if self.username is not None:
            parts.append(f"user {self.username}")
        return "/".join(parts)


def connect_error() -> str:
    """Inside paho's on_connect_fail (called in its ``except OSError``): the reason, in one line."""
    e = sys.exc_info()[1]
    if isinstance(e, ssl.SSLCertVerificationError):
        return f"TLS: broker certificate not trusted ({e.verify_message})"
    if isinstance(e, ssl.SSLError):
        return f"TLS handshake failed ({e.reason or e})"
    return f"{type(e).__name__}: {e}" if e is not None else "connection failed"


def new_client(client_id: str):
    import paho.mqtt.client as mqtt

    return mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=False,
                       protocol=mqtt.MQTTv311)


class MQTTTransport(Transport):
    name = "mqtt"

    def __init__(self, config: MQTTConfig):
        self.config = config.validate()
        self.client_id = config.client_id
        self._acks: collections.deque[str] = collections.deque()
        self._cond = threading.Condition()
        self._client = None
        self._connected = threading.Event()
        c = self.config
        self.security = MQTTSecurity(c.ca_file, c.cert_file, c.key_file, c.username, c.password_file, host=c.host)
        self.refused = ""  # why the broker or TLS turned us away last time (never holds the password)

    def describe(self) -> str:
        return (f"mqtt {self.config.host}:{self.config.port} as {self.client_id or '?'}"
                f" ({self.security.describe()})")

    def bind_vehicle(self, vehicle: str) -> None:
        if self.config.vehicle is None:
            self.config.vehicle = vehicle
        elif self.config.vehicle != vehicle:
            # The ground checks topic against envelope and would never ack: refuse up front.
            raise ValueError(f"mqtt.vehicle {self.config.vehicle!r} differs from outbox.vehicle {vehicle!r};"
                             " leave mqtt.vehicle unset")

    def _make_client(self):
        # One place that builds the client, so TLS and credentials can be added here.
        if self.config.vehicle is None:
            raise ValueError("mqtt: no vehicle id (set mqtt.vehicle or use the transport through an Uplink)")
        self.client_id = self.client_id or f"edge-{self.config.vehicle}-uplink"
        c = new_client(self.client_id)
        self.security.apply(c)
        c.on_connect = self._on_connect
        c.on_connect_fail = self._on_connect_fail
        c.on_disconnect = self._on_disconnect
        c.on_message = self._on_message
        c.reconnect_delay_set(min_delay=1, max_delay=10)
        return c

    def open(self) -> None:
        if self._client is not None:
            return
        self._client = self._make_client()
        try:
            self._client.connect_async(self.config.host, self.config.port, keepalive=self.config.keepalive_s)
        except (OSError, ValueError) as e:
            raise LinkDown(f"mqtt: cannot start connecting to {self.config.host}:{self.config.port}: {e}") from None
        self._client.loop_start()  # paho's thread reconnects on its own after a broker outage
        self._connected.wait(self.config.connect_wait_s)  # a short grace, so the first send usually finds a session

    def _on_connect(self, client, userdata, flags, reason_code, properties=None) -> None:
        if reason_code.is_failure:
            self._refuse(f"broker refused connection: {reason_code}")
            return
        self.refused = ""
        c = self.config
        client.subscribe(f"{c.topic_prefix}/{c.vehicle}/keyframes/+/ack", qos=1)
        self._connected.set()
        log.info("mqtt: connected to %s:%d", c.host, c.port)

    def _on_connect_fail(self, client, userdata) -> None:
        self._refuse(connect_error())

    def _refuse(self, why: str) -> None:
        if why != self.refused:  # paho retries every 1-10 s: say it once per new reason
            log.warning("mqtt: %s:%d: %s", self.config.host, self.config.port, why)
        self.refused = why

    def _on_disconnect(self, client, userdata, flags, reason_code, properties=None) -> None:
        self._connected.clear()

    def _on_message(self, client, userdata, msg) -> None:
        parsed = parse_topic(self.config.topic_prefix, msg.topic)
        if parsed and parsed[2] and parsed[0] == self.config.vehicle:
            with self._cond:
                self._acks.append(parsed[1])
                self._cond.notify_all()

    def link_state(self) -> bool | None:
        return self._client is not None and self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    def send(self, item_id: str, blob: bytes) -> None:
        if self._client is None:
            self.open()
        if not self._connected.is_set():
            why = f" ({self.refused})" if self.refused else ""
            raise LinkDown(f"mqtt: not connected to {self.config.host}:{self.config.port}{why}")
        c = self.config
        info = self._client.publish(keyframe_topic(c.topic_prefix, c.vehicle, item_id), blob, qos=c.qos)
        if info.rc != 0:
            raise LinkDown(f"mqtt: publish of {item_id} failed (rc={info.rc})")

    def poll_acks(self, timeout: float) -> list[str]:
        with self._cond:
            if not self._acks and timeout > 0:
                self._cond.wait(timeout)
            out = list(self._acks)
            self._acks.clear()
        return out

    def close(self) -> None:
        if self._client is not None:
            self._client.disconnect()
            self._client.loop_stop()
            self._client = None
            self._connected.clear()
