"""The MQTT subscriber: keyframes on ``<prefix>/+/keyframes/+``, the ack published to ``.../<id>/ack``."""

from __future__ import annotations

import json
import logging
import threading

from edge.outbox import envelope as env_mod
from edge.outbox.transports.mqtt import MQTTSecurity, ack_topic, connect_error, new_client, parse_topic

from .store import GroundRefused, GroundStore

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

    def start(self) -> None:
        self.client.connect_async(self.host, self.port, keepalive=30)
        self.client.loop_start()

    def stop(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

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
        parsed = parse_topic(self.prefix, msg.topic)
        if parsed is None or parsed[2]:
            return
        vehicle, item_id, _ = parsed
        try:
            # The topic's vehicle is who the broker's ACL let publish there: the envelope must agree.
            env, dup = self.store.store(msg.payload, "mqtt", vehicle=vehicle, item_id=item_id)
        except env_mod.EnvelopeError as e:
            log.error("ground mqtt: dropped garbage on %s: %s", msg.topic, e)
            return
        except GroundRefused as e:
            log.error("ground mqtt: refused %s: %s", msg.topic, e)
            return
        except OSError as e:
            log.error("ground mqtt: cannot store %s (%s); not acking, the drone will retry", item_id, e)
            return
        client.publish(ack_topic(self.prefix, vehicle, item_id), json.dumps({"id": item_id, "duplicate": dup}),
                       qos=1)
