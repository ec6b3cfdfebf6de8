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
import json
import os
import resource
import time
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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Slow tests first (in their file order). Under `make test` (pytest-xdist, --dist load)
    the first worker's opening share is then the slow tests, one after another, while the
    other workers take the quick ones: clean-clone runs with the slow tests spread over all
    four workers (four stacks at once on 2 cores) were no faster and failed timing-bound
    tests (false stuck restarts, kills landing before their precondition)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


# `SGUIDE_TEST_CPU=FILE make test`: each test's wall and CPU seconds (its process and the
# children it reaped) appended to FILE as JSON lines; `scripts/test_cpu.py FILE` sums them.
_CPU_FILE = os.environ.get("SGUIDE_TEST_CPU")


def _cpu_s() -> float:
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    if not _CPU_FILE:
        return (yield)
    wall, cpu = time.monotonic(), _cpu_s()
    try:
        return (yield)
    finally:
        row = {"test": item.nodeid, "wall_s": time.monotonic() - wall, "cpu_s": _cpu_s() - cpu}
        with open(_CPU_FILE, "a") as f:
            f.write(json.dumps(row) + "\n")
