"""Handing work from other threads (Zenoh's callbacks) to an asyncio loop, one wake-up at a time.

``loop.call_soon_threadsafe`` writes a byte to the loop's self-pipe for
every call, and that pipe is also where a signal's number goes
(``signal.set_wakeup_fd``, which ``loop.add_signal_handler`` sets). One call
per message, at a cell's message rate behind a loop that is busy for a
moment, fills the pipe; a SIGINT or SIGTERM arriving then is lost and the
program does not stop. Here at most one wake-up is on its way at a time:

- :class:`OneWake` runs a callback on the loop once after any number of
  :meth:`OneWake.poke` calls made before it ran.
- :class:`LoopHandOver` runs calls made on any thread on the loop, in the
  order they came, every one of them.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class OneWake:
    """``callback`` on ``loop`` after :meth:`poke`, at most one scheduled at a time.

    A poke made while a wake-up is on its way is covered by it: the callback
    runs after every poke before it, so whatever the pokes announced is
    there when it runs.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        self._loop = loop
        self._callback = callback
        self._lock = threading.Lock()
        self._waking = False

    def poke(self) -> None:
        """From any thread: make sure the callback runs on the loop (soon, once)."""
        with self._lock:
            if self._waking:
                return
            self._waking = True
        try:
            self._loop.call_soon_threadsafe(self._run)
        except RuntimeError:  # the loop closed: nobody is left to wake
            with self._lock:
                self._waking = False

    def _run(self) -> None:
        with self._lock:
            self._waking = False  # a poke from now on schedules the next run
        self._callback()


class LoopHandOver:
    """``put(fn, *args)`` from any thread; ``fn(*args)`` runs on ``loop`` in order.

    Nothing is dropped (the callers' rate bounds the backlog: a few robots'
    states and events). An exception of one call goes to the loop's
    exception handler and the calls after it still run.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._calls: deque[tuple[Callable[..., None], tuple[Any, ...]]] = deque()
        self._wake = OneWake(loop, self._run)

    def put(self, fn: Callable[..., None], *args: Any) -> None:
        self._calls.append((fn, args))
        self._wake.poke()

    def _run(self) -> None:
        while self._calls:
            fn, args = self._calls.popleft()
            try:
                fn(*args)
            except Exception as exc:  # as call_soon would: reported, the others still run
                self._loop.call_exception_handler(
                    {"message": f"exception in {fn!r} handed over to the loop", "exception": exc}
                )
