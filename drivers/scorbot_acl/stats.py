"""Per-tick use of the serial line: bytes each way and seconds, against the tick's budget.

At ``baud`` (8N1) the line carries ``baud / 10`` bytes per second each way:
192 bytes per 0.2 s tick at 9600 baud (docs/design.md §7). A streamed tick is
within budget when both directions use at most ``budget_fraction`` (80 %) of
that.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class TickStats:
    """One streamed tick.

    ``bytes_out``: written by the tick's call; ``bytes_in``: received from the
    end of the previous tick to the last reply of this one (its background
    LISTPV included); ``seconds``: how long the call took (what the caller
    waited, from when it held the driver); ``line_s``: how long the line was
    busy with the tick, the larger direction at ``baud/10`` bytes per second;
    ``waited_s``: how long the call waited before it held the driver (for the
    rest of the tick before: a line that cannot carry a tick in a tick's time).
    """

    tick: int
    bytes_out: int
    bytes_in: int
    seconds: float
    line_s: float
    commands: int
    read: bool
    waited_s: float = 0.0


@dataclass(frozen=True)
class LinkStats:
    """A snapshot of the driver's line statistics (``as_dict`` for publishing).

    ``over_budget_ticks``: ticks that used more than the budget (80 % of the
    line's capacity) in either direction; ``slow_ticks``: ticks whose call
    (waiting for the tick before included) took longer than the tick period;
    means are over the last 250 ticks.
    ``readbacks``: slot read-backs sent; ``resent_axes``: SETPVs sent again
    because a read-back showed another value; ``unverified``: waypoints given
    up without a MOVE (the slot could not be shown to hold them);
    ``unconfirmed_moves``: MOVEs whose fate is unknown (the reply lost, merged
    or unreadable); ``gaps``: waypoint calls refused because a waypoint before
    them did not reach the arm (``WaypointGap``); ``resent_moves``: MOVEs the
    controller refused as garbled and that were sent again; ``aborts_sent``:
    ``A`` commands written (urgent and confirming ones); ``nudges``: lone CRs
    sent when no byte of a reply came back (a command's line end lost).
    """

    baud: int
    tick_period_s: float
    capacity_bytes_per_tick: float
    budget_bytes_per_tick: float
    ticks: int
    last: TickStats | None
    mean_bytes_out: float
    mean_bytes_in: float
    max_bytes_out: int
    max_bytes_in: int
    mean_seconds: float
    max_seconds: float
    max_line_s: float
    over_budget_ticks: int
    slow_ticks: int
    total_bytes_out: int
    total_bytes_in: int
    timeouts: int
    retries: int
    resyncs: int
    reconnects: int
    readings: int
    read_errors: int
    garbled: int
    pauses: int
    readbacks: int = 0
    resent_axes: int = 0
    unverified: int = 0
    unconfirmed_moves: int = 0
    gaps: int = 0
    resent_moves: int = 0
    aborts_sent: int = 0
    nudges: int = 0

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return asdict(self)


class StatsRecorder:
    """Accumulates :class:`TickStats` (keeps the last ``window`` ticks for the means)."""

    def __init__(
        self, baud: int, tick_period_s: float, budget_fraction: float, window: int = 250
    ) -> None:
        self.baud = baud
        self.tick_period_s = tick_period_s
        self.capacity = tick_period_s * baud / 10.0
        self.budget = budget_fraction * self.capacity
        self._recent: deque[TickStats] = deque(maxlen=window)
        self.ticks = 0
        self.max_out = 0
        self.max_in = 0
        self.max_seconds = 0.0
        self.max_line_s = 0.0
        self.over_budget = 0
        self.slow = 0
        self.total_out = 0
        self.total_in = 0
        self.timeouts = 0
        self.retries = 0
        self.resyncs = 0
        self.reconnects = 0
        self.readings = 0  # streamed LISTPV replies read (read_errors: those that were not)
        self.read_errors = 0
        self.garbled = 0
        self.pauses = 0
        self.readbacks = 0
        self.resent_axes = 0
        self.unverified = 0
        self.unconfirmed_moves = 0
        self.gaps = 0
        self.resent_moves = 0
        self.aborts_sent = 0
        self.nudges = 0

    def record(self, tick: TickStats) -> None:
        """Add one streamed tick."""
        self._recent.append(tick)
        self.ticks += 1
        self.max_out = max(self.max_out, tick.bytes_out)
        self.max_in = max(self.max_in, tick.bytes_in)
        self.max_seconds = max(self.max_seconds, tick.seconds)
        self.max_line_s = max(self.max_line_s, tick.line_s)
        if max(tick.bytes_out, tick.bytes_in) > self.budget:
            self.over_budget += 1
        if tick.seconds + tick.waited_s > self.tick_period_s:
            self.slow += 1

    def recent(self) -> tuple[TickStats, ...]:
        """The last ``window`` ticks, oldest first."""
        return tuple(self._recent)

    def count_bytes(self, out: int = 0, into: int = 0) -> None:
        """Add to the link totals (every exchange, streamed or not)."""
        self.total_out += out
        self.total_in += into

    def snapshot(self) -> LinkStats:
        """The current statistics."""
        recent = self._recent
        n = len(recent)
        return LinkStats(
            baud=self.baud,
            tick_period_s=self.tick_period_s,
            capacity_bytes_per_tick=self.capacity,
            budget_bytes_per_tick=self.budget,
            ticks=self.ticks,
            last=recent[-1] if recent else None,
            mean_bytes_out=sum(t.bytes_out for t in recent) / n if n else 0.0,
            mean_bytes_in=sum(t.bytes_in for t in recent) / n if n else 0.0,
            max_bytes_out=self.max_out,
            max_bytes_in=self.max_in,
            mean_seconds=sum(t.seconds for t in recent) / n if n else 0.0,
            max_seconds=self.max_seconds,
            max_line_s=self.max_line_s,
            over_budget_ticks=self.over_budget,
            slow_ticks=self.slow,
            total_bytes_out=self.total_out,
            total_bytes_in=self.total_in,
            timeouts=self.timeouts,
            retries=self.retries,
            resyncs=self.resyncs,
            reconnects=self.reconnects,
            readings=self.readings,
            read_errors=self.read_errors,
            garbled=self.garbled,
            pauses=self.pauses,
            readbacks=self.readbacks,
            resent_axes=self.resent_axes,
            unverified=self.unverified,
            unconfirmed_moves=self.unconfirmed_moves,
            gaps=self.gaps,
            resent_moves=self.resent_moves,
            aborts_sent=self.aborts_sent,
            nudges=self.nudges,
        )
