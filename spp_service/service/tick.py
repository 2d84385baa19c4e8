"""The tick clock: absolute deadlines on the loop's monotonic clock (docs/design.md §9).

Deadline k is ``t0 + k * period`` with ``t0`` the loop time (``loop.time()``)
of the first tick, so the loop never drifts however long each tick's work
takes. A tick whose work ends after the next deadline is an *overrun*: it is
counted and logged, the next tick starts at once, and when more than a whole
period was lost the missed deadlines are skipped (never a burst of
catch-up ticks: each tick moves the arm by at most one step).

A tick's work is deciding, publishing, handing the line action over to
the line's courier (:mod:`spp_service.service.courier`) and waiting until
the courier has carried it out, so the next tick plans with its outcome
known: a line slower than the tick makes the tick an overrun. The line's
lateness is also counted apart
(:class:`~spp_service.service.courier.LineStats`, the controller's
``line_holds``).

Per tick the clock records the compute time (work, s) and the wake-up
jitter (wake time minus deadline, s); :meth:`TickClock.stats` summarises the
last :data:`WINDOW` ticks in microseconds for the status reply.

The time source and the sleep are the running loop's unless given: a test
passes a fake pair and checks the grid, the overruns and the skips exactly,
without waiting for real ticks.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Awaitable, Callable

import numpy as np
import structlog

from spp_service.wire.messages import TickStats

log = structlog.get_logger(__name__)

#: Number of recent ticks the statistics cover (about 3.4 min at 0.2 s).
WINDOW = 1024


class TickClock:
    """Absolute-deadline ticks of ``period_s`` seconds on the running loop."""

    def __init__(
        self,
        period_s: float,
        *,
        time: Callable[[], float] | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
    ) -> None:
        """``time`` (s, monotonic) and ``sleep``: the running loop's by default."""
        if not period_s > 0:
            raise ValueError(f"tick period_s = {period_s!r}: must be > 0")
        self.period_s = period_s
        self._time = time if time is not None else asyncio.get_running_loop().time
        self._sleep = sleep if sleep is not None else asyncio.sleep
        self._t0: float | None = None
        self._k = 0  # index of the next deadline
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self._compute: deque[float] = deque(maxlen=WINDOW)
        self._jitter: deque[float] = deque(maxlen=WINDOW)
        self._compute_all_max = 0.0

    @property
    def deadline(self) -> float:
        """Loop time of the next deadline."""
        if self._t0 is None:
            return self._time()
        return self._t0 + self._k * self.period_s

    async def wait(self) -> float:
        """Sleep until the next deadline; returns the deadline (loop time, s)."""
        now = self._time()
        if self._t0 is None:
            self._t0 = now
            self._k = 0
        deadline = self._t0 + self._k * self.period_s
        if now > deadline and self.ticks > 0:
            late = now - deadline
            self.overruns += 1
            if late >= self.period_s:
                missed = int(late // self.period_s)
                self.skipped += missed
                self._k += missed
                deadline = self._t0 + self._k * self.period_s
            log.warning(
                "tick.overrun",
                late_ms=round(late * 1e3, 2),
                overruns=self.overruns,
                skipped=self.skipped,
            )
        else:
            await self._sleep(max(0.0, deadline - now))
        self._jitter.append(max(0.0, self._time() - deadline))
        self._k += 1
        self.ticks += 1
        return deadline

    def record_compute(self, seconds: float) -> None:
        """The work time of the tick just done, s."""
        self._compute.append(seconds)
        self._compute_all_max = max(self._compute_all_max, seconds)

    @property
    def last_compute_s(self) -> float | None:
        return self._compute[-1] if self._compute else None

    def stats(self) -> TickStats:
        """Summary of the last WINDOW ticks (µs)."""
        compute = np.asarray(self._compute, dtype=np.float64) * 1e6
        jitter = np.asarray(self._jitter, dtype=np.float64) * 1e6

        def pct(values: np.ndarray, q: float) -> float:
            return float(np.percentile(values, q)) if values.size else 0.0

        return TickStats(
            period_s=self.period_s,
            ticks=self.ticks,
            overruns=self.overruns,
            compute_us_last=float(compute[-1]) if compute.size else 0.0,
            compute_us_p50=pct(compute, 50),
            compute_us_p99=pct(compute, 99),
            compute_us_max=self._compute_all_max * 1e6,
            jitter_us_p50=pct(jitter, 50),
            jitter_us_p99=pct(jitter, 99),
        )
