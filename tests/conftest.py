"""Suite-wide fixtures: every test must leave no threads behind."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

# Threads that libraries start once per process and keep (not leaks of a test).
_LONG_LIVED_PREFIXES = ("asyncio_", "ThreadPoolExecutor", "Dask", "Profile", "AsyncProcess")


def _own_threads() -> set[threading.Thread]:
    return {
        t
        for t in threading.enumerate()
        if t is not threading.main_thread() and not t.name.startswith(_LONG_LIVED_PREFIXES)
    }


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a thread of its own running (after a grace period)."""
    before = _own_threads()
    yield
    deadline = time.monotonic() + 5.0
    leaked = _own_threads() - before
    while leaked and time.monotonic() < deadline:
        time.sleep(0.05)
        leaked = {t for t in leaked if t.is_alive()}
    assert not leaked, f"test leaked threads: {sorted(t.name for t in leaked)}"
