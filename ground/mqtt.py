"""The MQTT subscriber: keyframes on ``<prefix>/+/keyframes/+``, the ack published to ``.../<id>/ack``.

One message can never stop reception (docs/reliability.md): its handling is guarded, a failure
is counted and logged and the message is not acked (the drone resends it), and after
``GroundStore.max_attempts`` failures it is quarantined and acked. paho's network loop runs in a
thread of ours, so :attr:`alive` can tell a supervisor (edge-ground's CLI) when it has died.
"""

from __future__ import annotations

import json
import logging
import threading

from edge.outbox import envelope as env_mod
from edge.outbox.transports.mqtt import MQTTSecurity, ack_topic, connect_error, new_client, parse_topic

from .store import GroundDiskFull, GroundFailed, GroundRefused, GroundStore

__all__ = ["GroundMQTTSubscriber"]

log = logging.getLogger(__name__)


class GroundMQTTSubscriber:
    def __init__(self, store: GroundStore, host: str = "127.0.0.1", port: int = 1883,
                 topic_prefix: str = "edge", client_id: str = "edge-ground", security: MQTTSecurity | None = None):
        self.store, self.host, self.port, self.prefix = store, host, port, topic_prefix
        self.connected = threading.Event()
        self.client = new_client(client_id)
        if security is not None:
            security.apply(self.client)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = lambda *a: self.connected.clear()
        self.client.on_connect_fail = self._on_connect_fail
        self.refused = ""
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(min_delay=1, max_delay=10)
        self._thread: threading.Thread | None = None
        self.died = ""  # why the network loop ended on its own ("" while it runs or after stop())
        self._stopping = False

    def start(self) -> None:
        self.client.connect_async(self.host, self.port, keepalive=30)
        self._thread = threading.Thread(target=self._loop, name="ground-mqtt", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            self.client.loop_forever(retry_first_connection=True)
            if not self._stopping:
                self.died = "the network loop returned"
        except BaseException as e:  # noqa: BLE001 - whatever ends the loop, the supervisor must hear of it
            self.died = f"{type(e).__name__}: {e}"
            log.critical("ground mqtt: receiver thread died: %s", self.died, exc_info=True)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self._stopping = True
        self.client.disconnect()
        if self._thread is not None:
            self._thread.join(5)

    def _on_connect(self, client, userdata, flags, reason_code, properties=None) -> None:
        if reason_code.is_failure:
            log.warning("ground mqtt: broker refused: %s", reason_code)
            return
        self.refused = ""
        client.subscribe(f"{self.prefix}/+/keyframes/+", qos=1)
        self.connected.set()
        log.info("ground mqtt: subscribed on %s:%d", self.host, self.port)

    def _on_connect_fail(self, client, userdata) -> None:
        why = connect_error()
        if why != self.refused:
            log.warning("ground mqtt: %s:%d: %s", self.host, self.port, why)
        self.refused = why

    def _on_message(self, client, userdata, msg) -> None:
        try:
            self._handle(client, msg)
        except Exception:  # a bug costs this one message (not acked: the drone resends), never the thread
            self.store.failures += 1
            log.exception("ground mqtt: handling a message on %r failed; not acked", msg.topic[:200])

    def _handle(self, client, msg) -> None:
        parsed = parse_topic(self.prefix, msg.topic)
        if parsed is None or parsed[2]:
            return
        vehicle, item_id, _ = parsed
        try:
            # The topic's vehicle is who the broker's ACL let publish there: the envelope must agree.
            got = self.store.receive(msg.payload, "mqtt", vehicle=vehicle, item_id=item_id)
        except env_mod.EnvelopeError as e:
            log.error("ground mqtt: dropped garbage on %s: %s", msg.topic, e)
            return
        except GroundRefused as e:
            log.error("ground mqtt: refused %s: %s", msg.topic, e)
            return
        except (GroundDiskFull, GroundFailed, OSError) as e:
            log.error("ground mqtt: cannot store %s (%s); not acking, the drone will retry", item_id, e)
            return
        ack = {"id": item_id, "duplicate": got.duplicate, **({"quarantined": True} if got.quarantined else {})}
        client.publish(ack_topic(self.prefix, vehicle, item_id), json.dumps(ack), qos=1)
