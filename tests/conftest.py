from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the repository (read-only); absent on a user's fresh machine.
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA} (only on the project's machines)")
    return SHARED_DATA


@pytest.fixture()
def udpin_link():
    """A MavlinkLink listening on a free loopback UDP port (``.port``), as system 1 component 100
    (the daemon's camera); not started: the test starts it, the fixture stops it."""
    from edge.mavlink import MavlinkLink
    from helpers import free_udp_port

    port = free_udp_port()
    lk = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=1, source_component=100)
    lk.port = port
    yield lk
    lk.stop()
