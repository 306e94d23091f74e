"""A token bucket with deficit accounting: the uplink's byte budget and the ground's request limits.

Tokens refill at ``rate`` per second up to ``burst``. A taker asks how long until the balance
covers what it ``need``s before it may go (:meth:`TokenBucket.wait_time`), then pays
(:meth:`TokenBucket.consume`), which may drive the balance negative; refill pays the deficit
back first.

* Uplink (``need=0``): token-bucket libraries are all-or-nothing per request, so an item larger
  than the bucket would never go. Here a send is allowed whenever the balance is >= 0, so over
  any window W the bytes sent are at most ``burst + rate*W + one item``, and an item of any size
  is paced, never starved.
* Ground rate limit (``need=1``): one token per request, refused while less than one is left.
"""

from __future__ import annotations

import time
from typing import Callable

__all__ = ["TokenBucket"]


class TokenBucket:
    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic,
                 now: float | None = None):
        if not rate > 0:
            raise ValueError(f"budget: rate must be > 0 per second, got {rate!r}")
        if burst < 0:
            raise ValueError(f"budget: burst must be >= 0, got {burst!r}")
        self.rate = float(rate)
        self.burst = float(burst)
        self._clock = clock
        self._t = clock() if now is None else now
        self.tokens = float(burst)  # start full: a fresh link may send one burst at once

    def _now(self, now: float | None) -> float:
        return self._clock() if now is None else now

    def refill(self, now: float | None = None) -> float:
        """Bring the balance up to ``now``; returns it."""
        now = self._now(now)
        if now > self._t:
            self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
            self._t = now
        return self.tokens

    def set_rate(self, rate: float, now: float | None = None) -> None:
        """Change the refill rate; tokens earned so far keep the old rate."""
        self.refill(now)
        self.rate = float(rate)

    def wait_time(self, now: float | None = None, need: float = 0.0) -> float:
        """Seconds until the balance covers ``need`` (0: go now)."""
        tokens = self.refill(now)
        return 0.0 if tokens >= need else (need - tokens) / self.rate

    def consume(self, n: float, now: float | None = None) -> None:
        self.refill(now)
        self.tokens -= n
