"""Fixtures for the emulator tests: leak checks for ptys and tasks.

Every test here fails if it leaves a pty file descriptor open or an asyncio
task running (threads are checked suite-wide by tests/conftest.py).
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator, Iterator

import pytest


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
