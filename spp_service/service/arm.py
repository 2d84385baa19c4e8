"""What the service needs from an arm driver, and the errors that mean "driver fault".

The service talks to the arm only through :class:`Arm` (few methods, all
async, joints in radians, DESIGN.md §2). :mod:`spp_service.service.acl_arm`
implements it over the Scorbot ACL driver (``scorbot_acl``) on any pyserial
URL. Every method may raise :class:`ArmFaultError` (or a subclass of the
driver's own error base, which :func:`is_fault` recognises); the service
then holds the robot, fails the active job with the error text, and
reconnects.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ServiceError

Array = NDArray[np.float64]


class ArmFaultError(ServiceError):
    """The arm or its link failed (port gone, timeout, controller error)."""


class Arm(Protocol):
    """An arm under the service's control (one controller, one serial line)."""

    async def open(self, home: bool) -> Array:
        """Connect, drop moves the controller still has queued, servo on, home if
        ``home``, and return the joints (rad)."""
        ...

    async def close(self) -> None:
        """Release the line; idempotent, never raises for a line already gone."""
        ...

    async def read(self) -> Array:
        """The measured joints (5, rad)."""
        ...

    async def move(self, q: Array, duration_s: float) -> Array:
        """Command a joint move to ``q`` (rad) taking ``duration_s``; returns the
        best known measured joints (the driver may read back only every few ticks)."""
        ...

    async def grip(self, closed: bool) -> None:
        """Close (True) or open (False) the gripper; returns when done."""
        ...

    async def stop(self) -> None:
        """Abort all motion now and drop queued moves."""
        ...

    def take_usage(self) -> tuple[int, float]:
        """Bytes (both ways) and seconds used on the line since the last call."""
        ...
