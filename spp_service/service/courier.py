"""The line's courier: one task carries out the line actions; the e-stop never waits on it.

A tick hands its line action (a waypoint, a reading, at most one a tick) to
:meth:`LineCourier.submit`, which never waits: the action is started at once
when the line is free, else it waits in the courier's one slot. One task
(:meth:`LineCourier.run`) takes the slot's action and carries it out with
``carry`` (the executor's serial exchange and what follows it), then the next.

At most one action waits: a newer one never takes the place of a waypoint in
the slot (the newer one was planned from it: sending the newer one alone would
step twice Δ from the last waypoint that went out). What comes while the slot
holds a waypoint is given to ``drop`` with why (a waypoint: reported unsent, a
restart point; a reading: reported as no reading). A reading in the slot
gives way to whatever comes next. The controller plans nothing while the
courier is occupied (:attr:`LineCourier.occupied`, the tick's ``line_busy``).

The e-stop never passes through here: the abort goes to the arm link at once
(:meth:`~spp_service.service.arm_link.ArmLink.abort_soon` abandons the
courier's exchange in flight), and a waypoint still waiting is never sent once
the robot may not move (``RobotController.may_send``).

What the line's lateness is, as counted in :class:`LineStats`: ``waited``
(line actions that found the line busy and waited in the slot), ``dropped``
(line actions that were never carried out because a newer one came or the slot
was full), ``wait_s_max`` (the longest wait in the slot, s).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from spp_service.service import actions as act

LineAction = act.SendWaypoint | act.ReadArm | act.Grip


@dataclass
class LineStats:
    """The line's lateness, counted by the courier (see the module docstring)."""

    submitted: int = 0
    waited: int = 0
    waypoints_waited: int = 0
    dropped: int = 0
    wait_s_max: float = 0.0
    wait_s_last: float = 0.0


class LineCourier:
    """Carries out line actions one at a time with ``carry``; ``drop(action, why)``
    reports one that will never be carried out. ``time`` is the loop's clock (s)."""

    def __init__(
        self,
        carry: Callable[[LineAction], Awaitable[None]],
        drop: Callable[[LineAction, str], None],
        time: Callable[[], float],
    ) -> None:
        self._carry = carry
        self._drop = drop
        self._time = time
        self._slot: tuple[LineAction, float] | None = None
        self._busy = False
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self.stats = LineStats()

    @property
    def busy(self) -> bool:
        """Whether an action is being carried out now."""
        return self._busy

    @property
    def waiting(self) -> LineAction | None:
        """The action in the slot (not started yet), or None."""
        return self._slot[0] if self._slot is not None else None

    @property
    def occupied(self) -> bool:
        """Whether an action is being carried out or waits in the slot (the tick's
        ``line_busy``)."""
        return self._busy or self._slot is not None

    def submit(self, action: LineAction) -> None:
        """Hand ``action`` to the line; returns at once (see the module docstring)."""
        self.stats.submitted += 1
        held = self._slot
        if held is not None:
            waiting = held[0]
            if isinstance(waiting, act.SendWaypoint | act.Grip):
                self.stats.dropped += 1
                self._drop(action, "the line still had a waypoint or a grip queued")
                return
            self._slot = None
            self.stats.dropped += 1
            self._drop(waiting, "a newer line action came")
        if self._busy:
            self.stats.waited += 1
            if isinstance(action, act.SendWaypoint):
                self.stats.waypoints_waited += 1
        self._slot = (action, self._time())
        self._idle.clear()
        self._wake.set()

    async def idle(self) -> None:
        """Return once nothing is on the line or waiting for it (what was handed over
        is carried out, or dropped)."""
        await self._idle.wait()

    def clear(self, why: str) -> None:
        """Drop the action in the slot (reported with ``drop``)."""
        held, self._slot = self._slot, None
        if not self._busy:
            self._idle.set()
        if held is not None:
            self.stats.dropped += 1
            self._drop(held[0], why)

    async def run(self) -> None:
        """The courier task: carry out each action handed over, in order, for ever.
        On cancellation the slot's action is dropped."""
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                while self._slot is not None:
                    action, since = self._slot
                    self._slot = None
                    waited = max(0.0, self._time() - since)
                    self.stats.wait_s_last = waited
                    self.stats.wait_s_max = max(self.stats.wait_s_max, waited)
                    self._busy = True
                    try:
                        await self._carry(action)
                    finally:
                        self._busy = False
                self._idle.set()
        finally:
            self.clear("the line's courier stopped")
            self._idle.set()
