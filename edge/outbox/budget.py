"""The uplink's bandwidth budget under link adaptation: RADIO_STATUS slows it as ArduPilot does.

The budget itself is a byte :class:`edge.token_bucket.TokenBucket` with deficit accounting
(an item of any size is paced, never starved); this module says how fast it may refill.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

from .config_dict import from_dict

__all__ = ["RadioStatusAdapter", "RadioConfig", "scaled_rate"]


def scaled_rate(base_rate: float, factor: float) -> float:
    """The budget's rate under link adaptation: ``factor`` clamped to [0, 1], never quite zero."""
    return base_rate * max(0.0, min(1.0, factor)) or base_rate * 1e-3


@dataclass
class RadioConfig:
    enabled: bool = True  # the daemon feeds its link's RADIO_STATUS to the uplink (false: a fixed budget)
    stale_s: float = 5.0  # a RADIO_STATUS older than this is ignored, as ArduPilot does
    rssi_min: int | None = None  # below this local RSSI (0..254, SiK scale) slow down as for a half-full buffer
    max_slowdown_ms: int = 2000  # ArduPilot's cap on stream_slowdown_ms

    def validate(self) -> "RadioConfig":
        if not self.stale_s > 0:
            raise ValueError(f"radio.stale_s: must be > 0, got {self.stale_s!r}")
        if self.rssi_min is not None and not 0 <= self.rssi_min <= 255:
            raise ValueError(f"radio.rssi_min: must be in 0..255 or None, got {self.rssi_min!r}")
        if self.max_slowdown_ms <= 0:
            raise ValueError(f"radio.max_slowdown_ms: must be > 0, got {self.max_slowdown_ms!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RadioConfig":
        return from_dict(cls, "uplink.radio", d)


class RadioStatusAdapter:
    """ArduPilot's software flow control from RADIO_STATUS.txbuf (GCS_MAVLINK::handle_radio_status),
    applied to a byte rate.

    ArduPilot keeps ``stream_slowdown_ms``: +60 when the radio's free transmit buffer is < 20 %,
    +20 when < 50 %, -40 when > 95 % (while above 200), -20 when > 90 %, capped at 2000 ms. We
    keep the same state and scale the budget by 1000 / (1000 + slowdown_ms), i.e. as if the
    slowdown were added to a 1 s send interval.
    """

    def __init__(self, config: RadioConfig | None = None, clock: Callable[[], float] = time.monotonic):
        self.config = (config or RadioConfig()).validate()
        self._clock = clock
        self.slowdown_ms = 0
        self.last_update: float | None = None
        self.txbuf: int | None = None
        self.rssi: int | None = None
        self.updates = 0  # RADIO_STATUS messages taken

    def update(self, txbuf: int, rssi: int | None = None, now: float | None = None) -> None:
        c = self.config
        self.last_update = self._clock() if now is None else now
        self.txbuf, self.rssi = int(txbuf), rssi
        self.updates += 1
        weak = c.rssi_min is not None and rssi is not None and rssi < c.rssi_min
        if txbuf < 20 and self.slowdown_ms < c.max_slowdown_ms:
            self.slowdown_ms += 60
        elif (txbuf < 50 or weak) and self.slowdown_ms < c.max_slowdown_ms:
            self.slowdown_ms += 20
        elif txbuf > 95 and self.slowdown_ms > 200:
            self.slowdown_ms -= 40
        elif txbuf > 90 and self.slowdown_ms > 0:
            self.slowdown_ms = max(0, self.slowdown_ms - 20)
        self.slowdown_ms = min(self.slowdown_ms, c.max_slowdown_ms)

    def update_from_mavlink(self, msg: Any, now: float | None = None) -> None:
        """Feed a pymavlink RADIO_STATUS message (fields txbuf, rssi)."""
        self.update(int(msg.txbuf), int(msg.rssi), now)

    def factor(self, now: float | None = None) -> float:
        now = self._clock() if now is None else now
        if self.last_update is None or now - self.last_update > self.config.stale_s:
            return 1.0
        return 1000.0 / (1000.0 + self.slowdown_ms)
