"""Fixtures for the emulator tests: every test fails if it leaves a task running.

ptys and threads are checked suite-wide by tests/conftest.py.
"""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest


@pytest.fixture(autouse=True)
async def _no_leaked_tasks(no_leaked_tasks: None) -> AsyncIterator[None]:
    yield
