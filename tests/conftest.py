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
import re
import resource
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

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


# tests/durations.json: {test: [wall seconds, CPU seconds]} of a recorded `make test`
# (`python scripts/test_cpu.py FILE --durations tests/durations.json`: tests of a second or
# more). A slow test missing from it counts MISSING_S of each: redo the record when slow
# tests are added or change much.
DURATIONS = Path(__file__).with_name("durations.json")
MISSING_S = 1.0
BUSY_GROUPS = 2  # groups that take the slow modules that compute (real stacks, training)
GROUPS = 4  # slow groups in all, one per worker of `make test`; the others wait
WAITING = 0.4  # CPU / wall below this: a slow module that mostly waits (real-time robot runs)
_GROUP = re.compile(r"@slow-\w+$")  # the suffix older pytest-xdist adds to a grouped test's id


def test_id(item: pytest.Item) -> str:
    """The test's node id without the group suffix that `--dist loadgroup` may add."""
    return _GROUP.sub("", item.nodeid)


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the xdist_group markers
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Slow tests first, in GROUPS groups of whole modules (a module-scoped fixture is made
    once), by the wall time of each in tests/durations.json. The modules that compute (real
    stacks, training) go in BUSY_GROUPS groups, the longest first to the shortest group;
    then those that mostly wait (real-time robot runs) go, the same way, to the shortest of
    all the groups. Under `make test` (pytest-xdist, `--dist loadgroup`, a worker per group)
    a group runs on one worker, its tests one after another, and the quick tests go to
    whichever worker is free: at most two real stacks compute at once on two cores, and the
    groups come out about as long. Spreading the computing tests over all workers (four
    stacks at once) was no faster and made timing-bound tests fail (false stuck restarts,
    kills landing before their precondition); leaving them to xdist's first chunks put 71
    of the 119 on one worker; the waiting modules all in one group of their own made it the
    suite's longest path (525 s of 544); five workers made the computing tests, beside more
    of the others, take more CPU and the suite longer."""
    record = json.loads(DURATIONS.read_text()) if DURATIONS.is_file() else {}
    slow = [item for item in items if item.get_closest_marker("slow")]
    modules: dict[str, list[float]] = {}  # a slow test's module: [wall, CPU] summed
    for item in slow:
        wall, cpu = record.get(test_id(item), (MISSING_S, MISSING_S))
        totals = modules.setdefault(module_of(item), [0.0, 0.0])
        totals[0] += wall
        totals[1] += cpu
    loads = [0.0] * GROUPS  # the groups past BUSY_GROUPS: waiting modules only
    groups = {}
    waiting = {m for m, (wall, cpu) in modules.items() if cpu < WAITING * wall}
    for mostly_waits in (False, True):  # the computing modules first, then the waiting ones
        open_groups = range(len(loads) if mostly_waits else BUSY_GROUPS)
        chosen = [(m, t) for m, t in modules.items() if (m in waiting) == mostly_waits]
        for module, (wall, _) in sorted(chosen, key=lambda kv: (-kv[1][0], kv[0])):
            shortest = min(open_groups, key=lambda g: loads[g])
            loads[shortest] += wall
            groups[module] = f"slow-{shortest}"
    for item in slow:
        item.add_marker(pytest.mark.xdist_group(groups[module_of(item)]))
    items[:] = slow + [item for item in items if not item.get_closest_marker("slow")]


def module_of(item: pytest.Item) -> str:
    return item.nodeid.split("::")[0]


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
        row = {"test": test_id(item), "wall_s": time.monotonic() - wall, "cpu_s": _cpu_s() - cpu}
        with open(_CPU_FILE, "a") as f:
            f.write(json.dumps(row) + "\n")
