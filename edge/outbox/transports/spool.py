"""Directory spool: write each keyframe as <id>.jpg + <id>.json for an external sync tool.

Writing both files durably is the ack. The JSON (metadata) is renamed into place last, so a
sync tool that takes only ids with a .json never picks up a half-written pair; a repeated id
overwrites the same two files, so the spool de-duplicates by construction.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import envelope as env_mod
from ...durable import is_disk_full, write_atomic
from . import ItemRejected, LinkDown, Transport
from ..config_dict import from_dict

__all__ = ["SpoolConfig", "SpoolTransport"]


@dataclass
class SpoolConfig:
    directory: str = "/var/spool/mininet-edge"  # where <id>.jpg and <id>.json appear

    def validate(self) -> "SpoolConfig":
        if not str(self.directory):
            raise ValueError("spool.directory: must be a directory path")
        return self

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SpoolConfig":
        return from_dict(cls, "spool", d)


class SpoolTransport(Transport):
    name = "spool"

    def __init__(self, config: SpoolConfig):
        self.config = config.validate()
        self.dir = Path(config.directory)
        self._acks: list[str] = []

    def describe(self) -> str:
        return f"spool {self.dir}"

    def send(self, item_id: str, blob: bytes) -> None:
        try:
            env = env_mod.decode(blob)
        except env_mod.EnvelopeError as e:
            raise ItemRejected(f"spool: {e}") from None
        header = env.header()
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            write_atomic(self.dir / f"{item_id}.jpg", env.payload)
            write_atomic(self.dir / f"{item_id}.json", json.dumps(header, indent=1).encode())
        except OSError as e:
            what = "disk full" if is_disk_full(e) else e.strerror
            raise LinkDown(f"spool: cannot write to {self.dir}: {what}") from None
        self._acks.append(item_id)

    def poll_acks(self, timeout: float) -> list[str]:
        if not self._acks and timeout > 0:
            import time

            time.sleep(timeout)
        out, self._acks = self._acks, []
        return out
