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


@pytest.fixture()
def serve(tmp_path):
    """Start edge-ground's HTTP receiver in this process on a free loopback port:
    ``serve(store=None, **GroundHTTPServer options)``; each gets its own store unless one is given.
    Every server (and the stores it made) is shut down after the test."""
    import threading

    from ground.http import GroundHTTPServer
    from ground.store import GroundStore

    servers = []

    def start(store=None, **kw):
        own = store is None
        srv = GroundHTTPServer(store or GroundStore(tmp_path / f"ground{len(servers)}"), "127.0.0.1", 0, **kw)
        srv.own_store = own
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        servers.append(srv)
        return srv

    yield start
    for s in servers:
        s.shutdown()
        s.server_close()
        if s.own_store:
            s.store.close()
