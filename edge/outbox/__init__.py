"""The outbound queue: a durable keyframe outbox drained to the ground under a bandwidth budget.

Typical use on the drone (the daemon does this)::

    from edge.outbox import Outbox, OutboxConfig, Uplink, UplinkConfig, make_transport

    box = Outbox(OutboxConfig(root="/var/lib/mininet-edge/outbox", vehicle="uav1"))
    box.enqueue(bgr_frame, {"score": 0.83, "pose": [...], "model": "sha256:..."})
    up = Uplink(box, make_transport("mqtt", {"host": "10.0.0.1", "vehicle": "uav1"}),
                UplinkConfig(rate_bytes_s=50_000, burst_bytes=20_000))
    up.start()
    print(box.stats().line(), up.stats.line())
"""

from .budget import RadioConfig, RadioStatusAdapter
from .envelope import Envelope, EnvelopeError
from .queue import Outbox
from .records import Enqueued, OutboxConfig, OutboxCorrupt, OutboxDiskFull, OutboxError, OutboxStats, StoredItem
from .transports import ItemRejected, LinkDown, Transport, TransportError, make_transport
from .uplink import Uplink, UplinkConfig, UplinkStats

__all__ = [
    "Outbox", "OutboxConfig", "OutboxStats", "StoredItem", "Enqueued",
    "OutboxError", "OutboxCorrupt", "OutboxDiskFull",
    "Uplink", "UplinkConfig", "UplinkStats",
    "RadioStatusAdapter", "RadioConfig",
    "Transport", "TransportError", "LinkDown", "ItemRejected", "make_transport",
    "Envelope", "EnvelopeError",
]
