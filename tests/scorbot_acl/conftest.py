"""Fixtures for the driver tests: the emulator on a real pty, and leak checks.

Every test here fails if it leaves a pty file descriptor open or an asyncio
task running (threads are checked suite-wide by tests/conftest.py).
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from scorbot_acl import DriverConfig, ScorbotDriver

from sim_backend import SimConfig, SimController


def _pty_fds() -> set[int]:
    fds = set()
    for name in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue
        if target.startswith(("/dev/pts/", "/dev/ptmx")):
            fds.add(int(name))
    return fds


@pytest.fixture(autouse=True)
def no_leaked_ptys() -> Iterator[None]:
    """Fail a test that leaves a pty (master or slave) open."""
    before = _pty_fds()
    yield
    leaked = _pty_fds() - before
    assert not leaked, f"test leaked pty file descriptors: {sorted(leaked)}"


@pytest.fixture(autouse=True)
async def no_leaked_tasks() -> AsyncIterator[None]:
    """Fail a test that leaves an asyncio task running."""
    before = asyncio.all_tasks()
    yield
    await asyncio.sleep(0)
    me = asyncio.current_task()  # teardown may run in another task than set-up
    leaked = [t for t in asyncio.all_tasks() - before - {me} if not t.done()]
    for task in leaked:
        task.cancel()
    assert not leaked, f"test leaked tasks: {[t.get_name() for t in leaked]}"


FAST = SimConfig(homing_s=0.2)


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[SimController]:
    """The emulated controller (9600 baud, paced) with a symlink in tmp_path."""
    with SimController(FAST, link=tmp_path / "scorbot") as controller:
        yield controller


@pytest.fixture
def config() -> DriverConfig:
    """Driver options with short timeouts and backoff, so fault tests stay quick."""
    return DriverConfig(
        timeout_s=0.4,
        connect_timeout_s=3.0,
        backoff_initial_s=0.05,
        backoff_max_s=0.2,
        reconnect_attempts=3,
    )


@pytest.fixture
async def arm(sim: SimController, config: DriverConfig) -> AsyncIterator[ScorbotDriver]:
    """A connected driver on the emulator."""
    async with ScorbotDriver(sim.port, config=config) as driver:
        await driver.connect()
        yield driver
