"""Shared fixtures: free loopback ports and a real Zenoh router on 127.0.0.1 (the plain
helpers, free_port and the rest, are in helpers.py).

- ``free_port``: an int, a TCP port on 127.0.0.1 free a moment ago.
- ``free_port_factory``: a callable returning another free port each call.
- ``zenoh_router``: a Zenoh router opened in this process, listening on
  ``tcp/127.0.0.1:<free port>``, multicast scouting off; ``.endpoint``, ``.port``,
  ``.bus_config(**overrides)`` (a client BusConfig connected to it, a unique run id,
  a 5 s connect timeout so nothing waits forever). Closed after the test.
- ``bus_config``: ``zenoh_router.bus_config()``.
- ``zenoh_session``: an open client session on that router, closed after the test.
"""

from __future__ import annotations

import dataclasses
import uuid
from collections.abc import Callable, Iterator

import pytest
import torch
from helpers import free_port as _free_port

# Tests run beside each other on a 2-core machine: one intra-op thread each is faster.
torch.set_num_threads(1)


@pytest.fixture
def free_port() -> int:
    return _free_port()


@pytest.fixture
def free_port_factory() -> Callable[[], int]:
    return _free_port


@dataclasses.dataclass
class ZenohRouter:
    port: int
    session: object  # zenoh.Session of the router

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def bus_config(self, **overrides: object):
        from sguide.common.config import BusConfig

        fields: dict[str, object] = {
            "run_id": f"test-{uuid.uuid4().hex[:8]}",
            "mode": "client",
            "connect": [self.endpoint],
            "listen": [],
            "multicast_scouting": False,
            "connect_timeout_ms": 5000,
        }
        fields.update(overrides)
        return BusConfig(**fields)


@pytest.fixture
def zenoh_router(free_port: int) -> Iterator[ZenohRouter]:
    import zenoh

    from sguide.common.transport.bus import zenoh_config

    session = zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{free_port}"]))
    try:
        yield ZenohRouter(port=free_port, session=session)
    finally:
        session.close()


@pytest.fixture
def bus_config(zenoh_router: ZenohRouter):
    return zenoh_router.bus_config()


@pytest.fixture
def zenoh_session(bus_config) -> Iterator[object]:
    from sguide.common.transport.bus import open_session

    with open_session(bus_config) as session:
        yield session


# The modules whose slow tests run longest (minutes each, measured by `--durations`): they
# start first in their lane, so that no lane is left with one of them at the end.
LONGEST_FIRST = (
    "test_faults.py",
    "test_viewer_browser.py",
    "test_soak.py",
    "test_robot_e2e.py",
    "test_two_machines.py",
    "test_train.py",
    "test_rundir.py",
)
# Under `make test` (pytest-xdist, --dist loadgroup) the slow tests run in this many lanes,
# each lane's tests one after another on one worker, while the other workers take the quick
# tests one by one: more stacks at once on 2 cores only slow each other down (a healthy loop
# then stalls for seconds, and stuck guards and deadlines fire).
SLOW_LANES = 2


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Slow tests first, the longest modules' before the others (each in file order), dealt
    in turn into SLOW_LANES xdist groups; the quick ones after them."""

    def order(item: pytest.Item) -> tuple[bool, int]:
        slow = item.get_closest_marker("slow") is not None
        name = item.path.name
        rank = LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)
        return (not slow, rank if slow else 0)

    items.sort(key=order)
    slow = [item for item in items if item.get_closest_marker("slow") is not None]
    for i, item in enumerate(slow):
        item.add_marker(pytest.mark.xdist_group(f"slow-lane-{i % SLOW_LANES}"))
