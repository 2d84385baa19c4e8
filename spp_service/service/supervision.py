"""What systemd sees of a running service: start-time extensions, the watchdog, the
status line (sd_notify(3) through :class:`~spp_service.service.sdnotify.Notifier`).

- :func:`extending`: while a long start-up step runs (the driver's connect,
  homing), ask for :data:`EXTEND_S` more start time every :data:`EXTEND_EVERY_S`.
- :class:`Watchdog`: ``WATCHDOG=1`` at most every half ``WatchdogSec``
  (``$WATCHDOG_USEC``), called from the tick so a stalled tick stops the pings.
- :func:`report_status`: ``READY=1`` once, then the controller's status line
  (``systemctl status``) whenever it changes, checked every :data:`STATUS_EVERY_S`.

Nothing here decides anything: the lines come from the controller.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable

from spp_service.service.sdnotify import Notifier, watchdog_interval_s

#: During a long start-up step the shell asks systemd for this much more start time
#: (``EXTEND_TIMEOUT_USEC``), s, every EXTEND_EVERY_S.
EXTEND_S = 30.0
EXTEND_EVERY_S = 5.0
#: How often the status line is compared with the last one sent, s.
STATUS_EVERY_S = 1.0


@contextlib.asynccontextmanager
async def extending(notifier: Notifier, what: str) -> AsyncIterator[None]:
    """While the block runs, tell systemd every :data:`EXTEND_EVERY_S` that the start-up
    is still busy with ``what`` (start time extended by :data:`EXTEND_S`)."""

    async def keep_extending() -> None:
        while True:
            notifier.extend_timeout(EXTEND_S, what)
            await asyncio.sleep(EXTEND_EVERY_S)

    task = asyncio.create_task(keep_extending(), name="extend-timeout")
    try:
        yield
    finally:
        task.cancel()
        await asyncio.wait([task])  # ended; a cancellation of our own still reaches us


class Watchdog:
    """Pings systemd's watchdog from the tick, at most every half its timeout (none
    when systemd set no watchdog for this process)."""

    def __init__(self, notifier: Notifier) -> None:
        self._notifier = notifier
        self._every_s = watchdog_interval_s()
        self._last = -math.inf

    def alive(self, now: float) -> None:
        """The tick ran at loop time ``now`` (s): ping if the interval has passed."""
        if self._every_s is not None and now - self._last >= self._every_s:
            self._notifier.watchdog()
            self._last = now


async def report_status(notifier: Notifier, status_line: Callable[[], str]) -> None:
    """``READY=1`` with the first status line, then ``status_line()`` after
    :data:`STATUS_EVERY_S` and at every change; runs until cancelled."""
    notifier.ready(status_line())
    last = ""
    while True:
        await asyncio.sleep(STATUS_EVERY_S)
        line = status_line()
        if line != last:
            notifier.status(line)
            last = line
