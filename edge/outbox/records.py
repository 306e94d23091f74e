"""What the outbox is configured with and what it returns: its config, item records, statistics, errors."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from . import envelope as env_mod
from .config_dict import from_dict

__all__ = ["OutboxConfig", "StoredItem", "Enqueued", "OutboxStats", "OutboxError", "OutboxCorrupt",
           "OutboxDiskFull", "MiB"]

MiB = 1 << 20


class OutboxError(RuntimeError):
    """An outbox operation failed; the message is one line meant for a person."""


class OutboxCorrupt(OutboxError):
    """The SQLite index is unreadable; the item files are left untouched for ``Outbox.rebuild``."""


class OutboxDiskFull(OutboxError):
    """No space for the item even after evicting what the policy allows; nothing was changed."""


@dataclass
class OutboxConfig:
    root: str = "/var/lib/mininet-edge/outbox"  # directory holding the index and item files
    vehicle: str = "drone"  # vehicle id: written into every item, used in MQTT topics
    max_bytes: int = 512 * MiB  # cap on the sum of item sizes
    max_items: int = 10_000  # cap on the number of items
    ttl_s: float | None = None  # items older than this are dropped unsent; None = keep until sent or evicted
    jpeg_quality: int = 90  # used when enqueue() is given a BGR array
    min_free_bytes: int = 64 * MiB  # disk guard: evict rather than leave less than this free on the filesystem

    def validate(self) -> "OutboxConfig":
        if not str(self.root):
            raise ValueError("outbox.root: must be a directory path")
        if not env_mod.valid_name(self.vehicle):
            raise ValueError(f"outbox.vehicle: must be 1-64 of [A-Za-z0-9_.-], got {self.vehicle!r}")
        if not isinstance(self.max_bytes, int) or self.max_bytes <= 0:
            raise ValueError(f"outbox.max_bytes: must be a positive integer, got {self.max_bytes!r}")
        if not isinstance(self.max_items, int) or self.max_items <= 0:
            raise ValueError(f"outbox.max_items: must be a positive integer, got {self.max_items!r}")
        if self.ttl_s is not None and not (self.ttl_s > 0):
            raise ValueError(f"outbox.ttl_s: must be > 0 or None, got {self.ttl_s!r}")
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"outbox.jpeg_quality: must be an integer in 1..100, got {self.jpeg_quality!r}")
        if not isinstance(self.min_free_bytes, int) or self.min_free_bytes < 0:
            raise ValueError(f"outbox.min_free_bytes: must be an integer >= 0, got {self.min_free_bytes!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OutboxConfig":
        return from_dict(cls, "outbox", d)


@dataclass(frozen=True)
class StoredItem:
    id: str
    priority: float
    created: float
    nbytes: int
    attempts: int
    next_attempt: float
    expires: float | None
    last_error: str | None
    meta: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class Enqueued:
    id: str
    stored: bool  # False: the item itself was the lowest priority when full (see reason)
    evicted: tuple[str, ...] = ()
    reason: str = ""


@dataclass(frozen=True)
class OutboxStats:
    items: int
    bytes: int
    max_items: int
    max_bytes: int
    retrying: int  # items that failed at least once
    oldest_created: float | None
    top_priority: float | None
    counters: dict[str, int]

    def line(self) -> str:
        """One line for a daemon's status (sd_notify STATUS=, logs)."""
        return (
            f"outbox {self.items}/{self.max_items} items {self.bytes / MiB:.1f}/{self.max_bytes / MiB:.0f} MiB"
            f" retrying {self.retrying} acked {self.counters.get('acked', 0)}"
            f" evicted {self.counters.get('evicted', 0)} expired {self.counters.get('expired', 0)}"
        )
