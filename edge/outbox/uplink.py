"""The uplink: drains the outbox through one transport under a bandwidth budget.

Order: highest priority first, FIFO among equals (the outbox's order). Delivery is
at-least-once: an item is pinned (never evicted) while in flight and leaves the outbox only
when the transport reports the receiver's ack; the id never changes, so the receiver
de-duplicates retries. Failures back off at two levels: a link that is down backs off as a
whole (items keep their place, so the backlog drains in priority order when it returns), an
item the receiver refused or never acked backs off on its own.
"""

from __future__ import annotations

import logging
import math
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from ..token_bucket import TokenBucket
from ..worker import Worker
from .budget import RadioStatusAdapter, scaled_rate
from .imaging import ReencodeError, fit_to_cap
from .queue import Outbox
from .records import OutboxError
from .transports import ItemRejected, LinkDown, Transport
from .config_dict import from_dict

__all__ = ["UplinkConfig", "Uplink", "UplinkStats"]

log = logging.getLogger(__name__)


@dataclass
class UplinkConfig:
    rate_bytes_s: float = 64_000  # the bandwidth budget, bytes/s of envelopes handed to the link
    burst_bytes: int = 64_000  # how far the budget may run ahead; items larger than this are paced, not starved
    max_inflight: int = 4  # items sent but not yet acked
    ack_timeout_s: float = 20.0  # an item not acked within this is retried
    retry_base_s: float = 1.0  # per-item backoff: base * 2^(attempts-1), +-20 % jitter ...
    retry_max_s: float = 60.0  # ... capped here
    link_retry_max_s: float = 10.0  # link-down backoff cap (starts at 0.25 s, doubles)
    item_byte_cap: int | None = None  # re-encode/downscale items bigger than this before sending ...
    reencode_backlog_s: float | None = None  # ... only while the backlog needs longer than this at the current
    #                                          budget (None: always); radio adaptation makes the budget tighter
    expire_every_s: float = 10.0  # how often TTL expiry runs

    def validate(self) -> "UplinkConfig":
        # Finite: an infinite (or NaN) rate would switch the bandwidth budget off without a word.
        if not (math.isfinite(self.rate_bytes_s) and self.rate_bytes_s > 0):
            raise ValueError(f"uplink.rate_bytes_s: must be a finite number > 0, got {self.rate_bytes_s!r}")
        if not (math.isfinite(self.burst_bytes) and self.burst_bytes >= 0):
            raise ValueError(f"uplink.burst_bytes: must be a finite number >= 0, got {self.burst_bytes!r}")
        if not isinstance(self.max_inflight, int) or self.max_inflight < 1:
            raise ValueError(f"uplink.max_inflight: must be an integer >= 1, got {self.max_inflight!r}")
        for name in ("ack_timeout_s", "retry_base_s", "retry_max_s", "link_retry_max_s", "expire_every_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"uplink.{name}: must be > 0, got {getattr(self, name)!r}")
        if self.reencode_backlog_s is not None and not self.reencode_backlog_s > 0:
            raise ValueError(f"uplink.reencode_backlog_s: must be > 0 or None, got {self.reencode_backlog_s!r}")
        if self.item_byte_cap is not None and self.item_byte_cap < 1024:
            raise ValueError(f"uplink.item_byte_cap: must be >= 1024 bytes or None, got {self.item_byte_cap!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "UplinkConfig":
        return from_dict(cls, "uplink", d)


@dataclass
class UplinkStats:
    sent_items: int = 0
    sent_bytes: int = 0
    acked: int = 0
    item_failures: int = 0
    link_failures: int = 0
    reencoded: int = 0
    inflight: int = 0
    link_up: bool | None = None  # None: nothing tried yet
    rate_bytes_s: float = 0.0  # the budget now (after link adaptation)
    last_error: str = ""

    def line(self) -> str:
        link = {None: "idle", True: "up", False: "DOWN"}[self.link_up]
        return (f"uplink {link} {self.rate_bytes_s / 1000:.1f} kB/s sent {self.sent_items}"
                f" ({self.sent_bytes / 1e6:.2f} MB) acked {self.acked} inflight {self.inflight}")


class Uplink(Worker):
    """Drains the outbox in its own thread (edge.worker lifecycle), or step by step (``step``, ``drain``)."""

    thread_name = "uplink"
    stop_timeout_s = 5.0

    def __init__(
        self,
        outbox: Outbox,
        transport: Transport,
        config: UplinkConfig | None = None,
        radio: RadioStatusAdapter | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.outbox = outbox
        self.transport = transport
        self.config = (config or UplinkConfig()).validate()
        self.radio = radio
        self._clock = clock
        transport.bind_vehicle(outbox.config.vehicle)
        self.bucket = TokenBucket(self.config.rate_bytes_s, self.config.burst_bytes, clock)
        self._inflight: dict[str, float] = {}  # id -> monotonic send time
        self._link_failures = 0
        self._link_retry_at = 0.0
        self._next_expire = 0.0
        self._stats = UplinkStats(rate_bytes_s=self.config.rate_bytes_s)
        self._stats_lock = threading.Lock()
        Worker.__init__(self)
        self._opened = False

    # ------------------------------------------------------------------ public
    @property
    def stats(self) -> UplinkStats:
        with self._stats_lock:
            s = UplinkStats(**vars(self._stats))
        s.inflight = len(self._inflight)
        state = self.transport.link_state() if self._opened else None
        if state is not None:
            s.link_up = state
        return s

    def step(self, max_wait: float = 0.2) -> None:
        """One round: collect acks, retry timed-out items, send at most one item if the budget allows."""
        if not self._opened:
            self.transport.open()
            self._opened = True
        now = self._clock()
        self._handle_acks(self.transport.poll_acks(0))
        self._expire_timeouts(now)
        if now >= self._next_expire:
            self.outbox.expire()
            self._next_expire = now + self.config.expire_every_s
        if self.radio is not None:
            self.bucket.set_rate(scaled_rate(self.config.rate_bytes_s, self.radio.factor(now)), now)
        with self._stats_lock:
            self._stats.rate_bytes_s = self.bucket.rate
        if now < self._link_retry_at:
            return self._wait(min(self._link_retry_at - now, max_wait))
        if len(self._inflight) >= self.config.max_inflight:
            return self._wait(max_wait)
        wait = self.bucket.wait_time(now)
        if wait > 0:
            return self._wait(min(wait, max_wait))
        item = self.outbox.next_ready(exclude=self._inflight)
        if item is None:
            return self._wait(max_wait)
        self._send(item.id, item.attempts)

    def idle(self) -> bool:
        """Nothing in flight and nothing stored."""
        return not self._inflight and self.outbox.stats().items == 0

    def drain(self, timeout_s: float) -> bool:
        """Run until the outbox is empty and every send is acked, or ``timeout_s``; True if emptied."""
        end = self._clock() + timeout_s
        while self._clock() < end:
            self.step(max_wait=0.05)
            if not self._inflight and self.outbox.stats().items == 0:
                return True
        return False

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                self.step()
            except OutboxError as e:
                # A store error (e.g. the disk went away) must not kill the thread: report and retry.
                self._note_error(str(e))
                stop.wait(1.0)
            except Exception as e:  # noqa: BLE001 - a service thread must outlive a bug in one send
                log.exception("uplink: unexpected error; retrying in 1 s")
                self._note_error(f"{type(e).__name__}: {e}")
                stop.wait(1.0)

    def _run(self) -> None:
        self.run(self._stop)

    def _close(self) -> None:
        for i in list(self._inflight):
            self.outbox.unpin(i)
        self._inflight.clear()
        self.transport.close()
        self._opened = False

    # ------------------------------------------------------------------ internals
    def _wait(self, timeout: float) -> None:
        self._handle_acks(self.transport.poll_acks(max(0.0, timeout)))

    def _handle_acks(self, ids: list[str]) -> None:
        if not ids:
            return
        n = self.outbox.ack(ids)
        for i in ids:
            self._inflight.pop(i, None)
        with self._stats_lock:
            self._stats.acked += n

    def _expire_timeouts(self, now: float) -> None:
        for item_id, sent in list(self._inflight.items()):
            if now - sent > self.config.ack_timeout_s:
                del self._inflight[item_id]
                self.outbox.unpin(item_id)
                self._item_failed(item_id, f"no ack within {self.config.ack_timeout_s:g} s")

    def _item_failed(self, item_id: str, error: str) -> None:
        item = self.outbox.get(item_id)
        attempts = (item.attempts if item else 0) + 1
        delay = min(self.config.retry_max_s, self.config.retry_base_s * 2 ** (attempts - 1))
        delay *= random.uniform(0.8, 1.2)  # jitter: a fleet does not retry in lockstep
        self.outbox.mark_failed(item_id, error, time.time() + delay)
        log.warning("uplink: item %s attempt %d failed (%s); retry in %.1f s", item_id, attempts, error, delay)
        with self._stats_lock:
            self._stats.item_failures += 1
        self._note_error(error)

    def _note_error(self, error: str) -> None:
        with self._stats_lock:
            self._stats.last_error = error

    def _budget_tight(self) -> bool:
        limit = self.config.reencode_backlog_s
        return limit is None or self.outbox.stats().bytes / self.bucket.rate > limit

    def _send(self, item_id: str, attempts: int) -> None:
        try:
            blob = self.outbox.read(item_id)
        except OutboxError:
            return  # acked, evicted or purged since we picked it
        cap = self.config.item_byte_cap
        if cap is not None and len(blob) > cap and self._budget_tight():
            try:
                blob = fit_to_cap(blob, cap)
                with self._stats_lock:
                    self._stats.reencoded += 1
            except (ReencodeError, ValueError) as e:
                log.warning("uplink: %s; sending it as stored", e)
        self.outbox.pin(item_id)
        self._inflight[item_id] = self._clock()
        try:
            self.transport.send(item_id, blob)
        except LinkDown as e:
            self._inflight.pop(item_id, None)
            self.outbox.unpin(item_id)
            self._link_failures += 1
            delay = min(self.config.link_retry_max_s, 0.25 * 2 ** (self._link_failures - 1))
            self._link_retry_at = self._clock() + delay
            if self._link_failures == 1 or self._link_failures % 20 == 0:
                log.warning("uplink: link down (%s); retrying every <= %.1f s", e, self.config.link_retry_max_s)
            with self._stats_lock:
                self._stats.link_up = False
                self._stats.link_failures += 1
            self._note_error(str(e))
            return
        except ItemRejected as e:
            self._inflight.pop(item_id, None)
            self.outbox.unpin(item_id)
            self._item_failed(item_id, str(e))
            return
        self.bucket.consume(len(blob))
        if self._link_failures:
            log.info("uplink: link back after %d failed tries", self._link_failures)
        self._link_failures = 0
        with self._stats_lock:
            self._stats.link_up = True
            self._stats.sent_items += 1
            self._stats.sent_bytes += len(blob)
