"""What the robot controller asks its shell to do (docs/core-api.md).

:class:`~spp_service.service.controller.RobotController` takes events in and
returns these actions; the asyncio shell (:mod:`spp_service.service.app`)
carries them out in the order given and reports the outcome back as an event
(a reading, a journal result, a driver fault). Every action is a frozen value:
nothing here does I/O.

``request`` fields are the shell's own handle of a query (opaque to the
controller); ``ticket`` fields pair an action with the event that reports its
outcome.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from spp_service.service.arm import Array
from spp_service.wire import messages as msg


class Purpose(StrEnum):
    """Why a reading is asked for."""

    TRACK = "track"  #: follow the arm (no waypoint this tick)
    SETTLE = "settle"  #: at a spot: is the arm there yet (then grip)


@dataclass(frozen=True)
class PublishState:
    """Put the state on ``robots/<me>/state`` (before the line is used)."""

    state: msg.RobotState
    payload: bytes


@dataclass(frozen=True)
class PublishEvent:
    """Put an event on ``robots/<me>/events``."""

    event: msg.JobEvent
    payload: bytes


@dataclass(frozen=True)
class RelayEstop:
    """Put an engage on this robot's own fail-safe key ``robots/<me>/estop``."""

    payload: bytes


@dataclass(frozen=True)
class SendWaypoint:
    """Command the arm to ``q`` (rad) in ``duration_s``; report with ``moved``,
    ``skipped`` or ``unsent``. ``epoch``: the controller's restart points when it was
    planned (one queued across a restart point is stale and never sent)."""

    q: Array
    duration_s: float
    epoch: int = 0


@dataclass(frozen=True)
class ReadArm:
    """Read the joints; report with ``read``."""

    purpose: Purpose


@dataclass(frozen=True)
class Grip:
    """Close (``closes``) or open the gripper for ``job_id``; report with ``gripped``."""

    job_id: str
    closes: bool


@dataclass(frozen=True)
class Abort:
    """Stop all motion and drop queued moves at once (never behind the arm's lock);
    report with ``aborted`` (where the arm stands) or ``driver_fault``."""

    why: str
    generation: int = 0  #: which opened arm it is for (a stale outcome is ignored)


@dataclass(frozen=True)
class Reconnect:
    """Open a new arm (servo on only if ``servo_on``, home if ``home``); report with
    ``connected``. ``for_reset``: a reset waits for it (else a reconnect after a
    link fault: retried until it answers)."""

    ticket: int
    servo_on: bool
    home: bool
    for_reset: bool


@dataclass(frozen=True)
class JournalCall:
    """Call ``Journal.<method>(*args)`` on the journal's own thread; report with
    ``journal_done``. Only that thread touches SQLite."""

    ticket: int
    method: str
    args: tuple[object, ...]


@dataclass(frozen=True)
class TakeJob:
    """Run job intake (:func:`~spp_service.service.intake.take_job`) on the journal
    thread for requester ``identity`` (the request key's last chunk, ``anonymous``
    on a bare key); report with ``job_taken``."""

    ticket: int
    payload: bytes
    identity: str = msg.ANONYMOUS


@dataclass(frozen=True)
class Reply:
    """Answer a query: a data reply (``ok``) or an error reply."""

    request: object
    payload: bytes
    ok: bool


Action = (
    PublishState
    | PublishEvent
    | RelayEstop
    | SendWaypoint
    | ReadArm
    | Grip
    | Abort
    | Reconnect
    | JournalCall
    | TakeJob
    | Reply
)
