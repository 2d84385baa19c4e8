"""The serial transport's write timeout on a real pty: the line's time, not the process's.

A write times out when the line takes nothing for the timeout (nobody reads
the other end, as when XOFF holds it), and a stretch in which the process
stood still (SIGSTOP) is not counted: the clock is made to jump here the way
it does across a pause. Ordering and outcomes are asserted, not durations.
"""

from __future__ import annotations

import asyncio
import os
import pty
import select
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from scorbot_acl import transport as transport_module
from scorbot_acl.errors import AclIOError
from scorbot_acl.transport import SerialTransport

# Far more than a pty's buffer holds: the write must wait for the other end.
BIG = b"x" * (256 * 1024)


@pytest.fixture
def line() -> Iterator[tuple[int, str]]:
    """A pty: the master's fd (the far end of the line) and the slave's path."""
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    yield master, path
    os.close(master)
    os.close(slave)


async def _open(path: str, timeout_s: float) -> SerialTransport:
    return await SerialTransport.open(
        path,
        baud=1_000_000_000,  # no pacing: everything is handed to the OS at once
        xonxoff=False,
        write_timeout_s=timeout_s,
        on_data=lambda data: None,
        on_error=lambda exc: None,
        write_ahead_bytes=len(BIG),
    )


def _drain(master: int, wanted: int, start: threading.Event) -> None:
    start.wait()
    got = 0
    while got < wanted:
        got += len(os.read(master, 65536))


async def test_a_line_that_takes_nothing_times_out(line: tuple[int, str]) -> None:
    _master, path = line
    port = await _open(path, timeout_s=0.3)
    try:
        with pytest.raises(AclIOError, match="serial write failed: Write timeout"):
            await port.write(BIG)
    finally:
        await port.close()


async def test_a_pause_longer_than_the_timeout_is_not_the_lines_time(
    line: tuple[int, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    master, path = line
    port = await _open(path, timeout_s=5.0)
    start = threading.Event()
    reader = threading.Thread(target=_drain, args=(master, len(BIG), start), daemon=True)
    reader.start()
    real_clock, real_select = time.monotonic, select.select
    offset = {"s": 0.0}

    def paused_select(*args: Any) -> Any:
        # The process stands still for 60 s during its first wait for room on the line;
        # the far end starts reading meanwhile.
        if not start.is_set():
            offset["s"] = 60.0
            start.set()
        return real_select(*args)

    monkeypatch.setattr(transport_module.time, "monotonic", lambda: real_clock() + offset["s"])
    monkeypatch.setattr(transport_module.select, "select", paused_select)
    try:
        assert await port.write(BIG) is True
        await asyncio.to_thread(reader.join, 30)
        assert not reader.is_alive()  # every byte reached the far end
        assert start.is_set()  # the write did wait for room, across the pause
    finally:
        monkeypatch.undo()
        await port.close()
