"""The errors of ``scorbot_acl``: one base, subclasses by phase.

Every error carries ``lines``: the last raw ACL lines seen on the link
(``"> "`` prefix: sent by us, ``"< "`` prefix: received), so a log of the
failure shows what the controller actually said (compare python-can's
``can/exceptions.py`` and pymodbus's last-frames log). Errors are re-raised
``from`` the foreign exception (pyserial, OS) when there is one.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from scorbot_acl.base import Fault


class ErrorKind(enum.Enum):
    """What a controller's ``***`` line means (see :func:`scorbot_acl.dialect.classify_error`)."""

    IMPACT = "impact"  # IMPACT PROTECTION AXIS n: the servo went off
    CONTROL_DISABLED = "control_disabled"  # a move refused with the servo off
    NOT_HOMED = "not_homed"  # a move refused because the controller is not homed
    NOT_DEFINED = "not_defined"  # POSITION NOT DEFINED
    OUT_OF_RANGE = "out_of_range"  # OUT OF RANGE AXIS n
    UNKNOWN_COMMAND = "unknown_command"
    BAD_PARAMETER = "bad_parameter"
    BUFFER_FULL = "buffer_full"
    OTHER = "other"


class AclError(Exception):
    """Base of every error raised on purpose by scorbot_acl.

    Attributes:
        lines: the last raw lines exchanged on the link, oldest first.
    """

    def __init__(self, message: str, lines: Iterable[str] = ()) -> None:
        super().__init__(message)
        self.message = message
        self.lines: tuple[str, ...] = tuple(lines)

    def __str__(self) -> str:
        if not self.lines:
            return self.message
        tail = " | ".join(self.lines[-6:])
        return f"{self.message} (last lines: {tail})"


class AclValueError(AclError, ValueError):
    """A parameter (command argument, calibration, driver option) is invalid."""


class DriverUnavailable(AclError):  # noqa: N818 (name fixed by the driver contract)
    """The serial port cannot be opened, or the link was lost and not re-established."""


class AclIOError(AclError):
    """Reading or writing the link failed, or the reply could not be understood."""


class AclTimeout(AclError, TimeoutError):  # noqa: N818 (name fixed by the driver contract)
    """An exchange did not complete (no prompt) within its timeout."""


class ControllerError(AclError):
    """The controller answered with an error line (``*** ...``).

    Attributes:
        line: the controller's ``***`` line, verbatim.
        command: the ACL command it answered.
        axis: the axis number named by the error (``OUT OF RANGE AXIS n``,
            ``IMPACT PROTECTION AXIS n``), or None.
        kind: what the line means (:class:`ErrorKind`).
    """

    def __init__(
        self,
        line: str,
        command: str,
        lines: Iterable[str] = (),
        axis: int | None = None,
        kind: ErrorKind = ErrorKind.OTHER,
    ) -> None:
        super().__init__(f"controller error on {command!r}: {line}", lines)
        self.line = line
        self.command = command
        self.axis = axis
        self.kind = kind


class ArmFaulted(AclError):  # noqa: N818 (reads as a state, like DriverUnavailable)
    """Motion, servo-on or the gripper was refused: a fault is latched, or the
    controller is known not to be homed.

    Nothing was sent. A latched fault stays until ``clear_fault()`` (an
    operator's reset); "not homed" until ``home()`` succeeds.

    Attributes:
        fault: the fault that refused the call.
    """

    def __init__(self, message: str, fault: Fault, lines: Iterable[str] = ()) -> None:
        super().__init__(message, lines)
        self.fault = fault


class WaypointGap(AclError):  # noqa: N818 (reads as what the call found)
    """Nothing was sent: a waypoint before this one did not reach the arm.

    That waypoint (or this one) could not be verified in its slot, its MOVE
    was refused as garbled, or its MOVE's fate is unknown (the reply was
    lost). The arm stands at, or goes on to, the last waypoint it took, so a
    target planned as one step from the skipped one may be two steps from
    the arm: the caller must confirm where the arm is and plan from there.
    Raised once, by the next :meth:`~scorbot_acl.driver.ScorbotDriver.send_waypoint`
    (or by the call whose own waypoint was not sent); an abort, a connect or
    homing clears it (the queue is gone and the position is read afresh).
    """


class AclAborted(AclError):  # noqa: N818 (reads as what happened to the call)
    """The exchange in flight was abandoned because ``abort()`` was called.

    The commands may or may not have reached the controller; the driver
    re-synchronises before its next exchange and forgets what its waypoint
    slots held.
    """
