"""What the service needs from an arm driver, and the errors that mean "driver fault".

The service talks to the arm only through :class:`Arm` (few methods, all
async, joints in radians, docs/design.md §2). :mod:`spp_service.service.acl_arm`
implements it over the Scorbot ACL driver (``scorbot_acl``) on any pyserial
URL. Every method may raise :class:`ArmFaultError`; the service then holds
the robot and fails the active job with the error text. A fault whose
:attr:`ArmFaultError.latched` is true (impact protection, servo off, a
controller restart, repeated garbling, anything unknown) stays until an
operator resets the robot; the others (the link went away, no answer) clear
once the line is back. The servo never turns on by itself: only at start and
on an operator's reset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ServiceError

Array = NDArray[np.float64]

#: Fault kinds that clear by themselves once the line works again (no servo change).
TRANSIENT_KINDS = frozenset({"link_lost", "no_answer", "dead_line", None})
#: Fault kinds after which the arm must be homed before it moves again. A servo that
#: went off by itself (``control_disabled``, no impact reported) is taken as a
#: controller restart: the banner that says so can be lost in the same exchange.
NEEDS_HOME_KINDS = frozenset({"controller_restarted", "not_homed", "control_disabled"})
#: Latched fault kinds that say the line itself cannot be trusted: the robot holds
#: without reconnecting (a new link over the same line would fail the same way) until
#: an operator's reset opens it again.
LINE_FAULT_KINDS = frozenset({"garbled", "line_unusable"})


class ArmFaultError(ServiceError):
    """The arm or its link failed (port gone, timeout, controller error).

    ``kind`` names the fault (the driver's fault kind, e.g. ``impact``,
    ``controller_restarted``, or None for a plain link error). ``needs_home``
    (None: from the kind) says the arm must be homed before it moves again,
    whatever the kind: the driver knows the controller is not homed.
    """

    def __init__(
        self,
        message: str,
        kind: str | None = None,
        latched: bool = False,
        *,
        needs_home: bool | None = None,
    ) -> None:
        super().__init__(message)
        self.kind = kind
        self._latched = latched
        self._needs_home = needs_home

    @property
    def latched(self) -> bool:
        """Whether only an operator's reset clears this fault: the driver latched it, or
        its kind is not one that clears by itself."""
        return self._latched or self.kind not in TRANSIENT_KINDS

    @property
    def needs_home(self) -> bool:
        """Whether the arm must be homed before it moves again."""
        if self._needs_home is not None:
            return self._needs_home
        return self.kind in NEEDS_HOME_KINDS


class WaypointSkippedError(ServiceError):
    """A waypoint did not reach the arm (this one or one before it); nothing of this
    one was sent. No fault: the arm stands at, or goes on to, the last waypoint it
    took, so the next target must come from where it is confirmed to stand."""


@dataclass(frozen=True)
class Reading:
    """Measured joints ``q`` (5, rad) and the loop time they were read (s)."""

    q: Array
    stamp: float


@dataclass(frozen=True)
class Opened:
    """What :meth:`Arm.open` found.

    ``reading``: the joints. ``restarted``: the controller shows that it
    restarted or lost its memory since a driver last used it -- its power-up
    banner, or the driver's points missing (also true for a controller no
    driver has used yet: at a service's start it cannot be told apart).
    ``needs_home``: the controller is known not to be homed (its banner seen,
    its points lost while a driver held them, it said so): the arm refuses to
    move until a home, whatever the servo state -- the service latches a fault
    that only a reset with home clears. ``evidence``: what showed it, for the
    fault's text (e.g. ``("banner", "points_created")``).
    """

    reading: Reading
    restarted: bool = False
    needs_home: bool = False
    evidence: tuple[str, ...] = ()


class Arm(Protocol):
    """An arm under the service's control (one controller, one serial line)."""

    async def open(self, servo_on: bool, home: bool) -> Opened:
        """Connect, drop moves the controller still has queued, turn the servo on if
        ``servo_on``, home if ``home``, and read the joints."""
        ...

    async def close(self) -> None:
        """Release the line; idempotent, never raises for a line already gone."""
        ...

    async def read(self) -> Reading:
        """The measured joints."""
        ...

    async def move(self, q: Array, duration_s: float) -> Reading | None:
        """Command a joint move to ``q`` (rad) taking ``duration_s``; returns a reading
        taken with it, or None (the driver reads back only every few ticks). Raises
        :class:`WaypointSkippedError` when this waypoint or an earlier one did not reach
        the arm (nothing of this one was sent)."""
        ...

    async def grip(self, closed: bool) -> None:
        """Close (True) or open (False) the gripper; returns when done."""
        ...

    async def stop(self) -> None:
        """Abort all motion now and drop queued moves. Never waits behind an exchange in
        flight (that exchange is abandoned); raises ArmFaultError on a dead line (the
        abort is then owed: it is the first thing written when the line opens again)."""
        ...

    def take_usage(self) -> tuple[int, float]:
        """Bytes (both ways) and seconds used on the line since the last call."""
        ...


@runtime_checkable
class StopsAtOnce(Protocol):
    """An arm that can write its abort from the caller at once (before the task that
    runs :meth:`Arm.stop` starts): :meth:`stop_now`, then :meth:`Arm.stop` confirms."""

    def stop_now(self) -> None:
        """Write the abort now if the line takes it without waiting; never raises."""
        ...
