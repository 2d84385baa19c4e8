"""The robot controller: every decision of the live service, with no I/O (docs/core-api.md).

Events go in as method calls (a tick at loop time ``now``, a reading, a
peer's state, an e-stop, a job request, a cancel, a reset, a journal result,
a driver fault); each returns the actions the shell must carry out, in order
(:mod:`spp_service.service.actions`: publish a state or an event, send a
waypoint, read the arm, grip, abort, reconnect, call the journal, reply).
The controller reads no clock (times come with the events; the Unix clock
that stamps messages is passed in) and opens nothing, so its behaviour is
tested on a fake clock with in-memory I/O; the asyncio shell
(:class:`~spp_service.service.app.Service`) owns Zenoh, the serial driver and
SQLite.

Whether the arm may move is one state machine
(:class:`~spp_service.service.safety.SafetyState`, a transition table that
raises on an illegal move). Every target obeys one rule
(:func:`~spp_service.service.readings.target_refusal`): it lies within Δ of
the last command, inside the joint limits, within reach of a position that
two consistent readings confirmed; every restart point confirms again
(:class:`~spp_service.service.readings.Confirmation`). Every fault aborts the
moves queued on the controller. The loop keeps its own view of the queue (the
journal is written on its own thread; no tick waits on it); a stage change of
the active job is durable before the job moves on.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog
from pydantic import BaseModel

from spp_service.errors import PlanningError
from spp_service.model.cell import Cell
from spp_service.planner.step import Behaviour, StepParams
from spp_service.service import actions as act
from spp_service.service.arm import LINE_FAULT_KINDS, Array, Opened, Reading
from spp_service.service.estop import read_estop
from spp_service.service.intake import MAX_PENDING, Intake, RateLimit
from spp_service.service.jobs import JobMachine, Settle
from spp_service.service.journal import JobRecord, Stage
from spp_service.service.motion import MotionPlanner, StrategyLookup
from spp_service.service.peers import PeerTable, PeerView, Plausibility
from spp_service.service.readings import (
    FRESH_WITHIN_TICKS,
    TOLERANCE_RAD,
    Confirmation,
    ReadingCheck,
    Waypoints,
    target_refusal,
)
from spp_service.service.safety import Condition, SafetyState, Trigger
from spp_service.service.status import STATUS_QUEUE_MAX, bounded_status
from spp_service.wire import messages as msg

log = structlog.get_logger(__name__)

#: A tick that wakes this many periods late was paused (SIGSTOP, a clock jump).
PAUSE_TICKS = 2.0

_Then = Callable[[bool, object, str | None], None]


@dataclass
class _Queued:
    """The loop's own view of one unfinished job."""

    job_id: str
    pick: str
    place: str
    status: msg.JobStatus
    stage: Stage | None = None


@dataclass
class ControllerStats:
    """Counters for tests and the status reply."""

    targets_refused: int = 0
    waypoints_skipped: int = 0
    waypoints_unsent: int = 0  #: handed to the line, never sent (a stop, a fault, a restart)
    line_holds: int = 0  #: ticks of a moving job that planned nothing: the line was still busy
    peer_holds: int = 0  #: ticks a moving job held for a stale or conflicted neighbour
    reads_failed: int = 0
    confirmations: int = 0
    aborts: int = 0
    journal_failures: int = 0
    refused: dict[str, int] = field(default_factory=dict)


class RobotController:
    """The decisions of robot ``robot`` in ``cell``; see the module docstring.

    ``period_s`` is the tick, ``stale_after_s`` when a live peer's state is too
    old, ``wall`` the Unix clock that stamps states and events (s).
    """

    def __init__(
        self,
        cell: Cell,
        robot: str,
        params: StepParams,
        lookup: StrategyLookup,
        *,
        period_s: float,
        stale_after_s: float,
        wall: Callable[[], float],
        planner: MotionPlanner | None = None,
    ) -> None:
        self.cell = cell
        self.robot = robot
        self.period_s = period_s
        self.stale_after_s = stale_after_s
        self._wall = wall
        self._delta = params.delta_rad
        self.planner = planner or MotionPlanner(cell, robot, params, lookup)
        self.tables = tuple(cell.placement(robot).tables)
        arm = cell.robot
        self._lower = np.asarray(arm.lower_rad, dtype=np.float64)
        self._upper = np.asarray(arm.upper_rad, dtype=np.float64)
        self._speed = np.asarray(arm.max_speed_rad_s, dtype=np.float64)
        plausibility = Plausibility.for_robot(arm, period_s, hold_s=stale_after_s)
        conflict: dict[str, Any] = {"on_conflict": self._on_conflicting_peer}
        try:  # a peer table that tells a second source of one robot's state apart
            self.peers = PeerTable(
                robot, plausibility, on_implausible=self._on_implausible_peer, wall=wall, **conflict
            )
        except TypeError:  # one that reports it as implausible
            self.peers = PeerTable(
                robot, plausibility, on_implausible=self._on_implausible_peer, wall=wall
            )
        self.cell_robots = {r.id for r in cell.robots} - {robot}
        self._strangers: set[str] = set()
        self.safety = SafetyState()
        self.check = ReadingCheck(self._lower, self._upper, self._speed, period_s, self._delta)
        self.confirmation = Confirmation(self._lower, self._upper, self._speed)
        self.waypoints = Waypoints(self._delta, np.zeros(5))
        self.rate = RateLimit()
        self.status_rate = RateLimit()
        self.stats = ControllerStats()
        self.queue: list[_Queued] = []
        self.active: JobMachine | None = None
        self._durable_wait = 0  # stage writes of the active job not yet committed
        self._at_table: str | None = None
        self.q: Array = np.zeros(5)
        self.mode = msg.Mode.IDLE
        self._problem: msg.Problem | None = None
        self._strategy: str | None = None
        self._clearance: float | None = None
        self.seq = 0
        self.tick_index = 0
        self._used_tick = 0
        self.last_state: msg.RobotState | None = None
        self.link_up = False
        self.generation = 0  # counts the arms opened: outcomes of a replaced one are stale
        self._aborts: dict[int, int] = {}  # aborts on the line, per arm generation
        self.stopping = False
        self._intake_pending = 0
        self._intake_requests: dict[int, object] = {}
        self._tickets = 0
        self._then: dict[int, _Then] = {}
        self._out: list[act.Action] = []
        self._now = 0.0
        self._line_busy = False  # this tick: the line still carries the last line action
        self.epoch = 0  # restart points so far: a waypoint planned before one is stale
        # the last waypoint handed out since the position was last known (None: unknown,
        # at start-up, after homing or an operator's reset): the arm went nowhere else
        self._bound: Array | None = None

    # --- helpers ----------------------------------------------------------------------

    def _take(self) -> list[act.Action]:
        out, self._out = self._out, []
        return out

    def _ticket(self, then: _Then) -> int:
        self._tickets += 1
        self._then[self._tickets] = then
        return self._tickets

    def _journal(self, method: str, *args: object, then: _Then | None = None) -> None:
        """A journal call on its thread; a failure latches a journal fault."""

        def done(ok: bool, result: object, error: str | None) -> None:
            if not ok:
                self._journal_failed(error or "journal call failed")
            if then is not None:
                then(ok, result, error)

        self._out.append(act.JournalCall(self._ticket(done), method, args))

    def _event(self, job_id: str | None, kind: msg.EventKind, detail: str | None) -> None:
        event = msg.JobEvent(
            robot=self.robot, job_id=job_id, event=kind, stamp=self._wall(), detail=detail
        )
        self._out.append(act.PublishEvent(event, msg.encode(event)))

    def _reply_err(self, request: object, code: msg.ErrorCode, detail: str) -> None:
        self._out.append(act.Reply(request, msg.error_reply(code, detail), ok=False))

    def _reply(self, request: object, message: BaseModel) -> None:
        self._out.append(act.Reply(request, msg.encode(message), ok=True))

    def _audit(self, identity: str, what: str, job_id: str | None, detail: str | None) -> None:
        """Who did what: a row in the journal's audit table."""
        self._journal("record", identity, what, job_id, detail)

    @property
    def fault(self) -> str | None:
        """The latched fault, or the link fault being recovered; None when clear."""
        return self.safety.fault

    @property
    def estopped(self) -> bool:
        return self.safety.estopped

    @property
    def condition(self) -> Condition:
        return self.safety.condition

    def _fire(self, trigger: Trigger) -> None:
        before = self.safety.condition
        after = self.safety.fire(trigger)
        if after is not before:
            log.info("safety.transition", before=str(before), trigger=str(trigger), after=after)

    def _restart_point(self, forget: bool = False, resync: bool = True) -> None:
        """The arm's position must be confirmed again before any move (``forget``: the
        arm was homed; ``resync``: the reading check forgets the previous reading).
        Waypoints planned before it and still queued for the line are stale
        (:meth:`may_send`)."""
        self.epoch += 1
        self.confirmation.restart()
        if forget:  # homed: the previous position says nothing about the new one
            self.confirmation = Confirmation(self._lower, self._upper, self._speed)
            self._bound = None
        if resync:
            self.check.resync()
        self.planner.cancel_leg()
        if self.safety.allowed(Trigger.RESTART):
            self._fire(Trigger.RESTART)

    # --- start-up ---------------------------------------------------------------------

    def restore(
        self,
        *,
        estop: str | None,
        fault: str | None,
        needs_home: bool,
        unfinished: Sequence[JobRecord],
    ) -> None:
        """What the journal kept from before a restart: the e-stop, a latched fault, the
        unfinished jobs (active first)."""
        if estop is not None:
            self._fire(Trigger.ESTOP)
            self.safety.estop_reason = estop
            log.warning("estop.latched_from_journal", reason=estop)
        if fault is not None:
            self._fire(Trigger.LATCH_HOME if needs_home else Trigger.LATCH)
            self.safety.fault = fault
            log.warning("fault.latched_from_journal", reason=fault, needs_home=needs_home)
        self.queue = [
            _Queued(r.job_id, r.pick, r.place, r.status, r.stage)
            for r in unfinished
            if r.status in (msg.JobStatus.QUEUED, msg.JobStatus.ACTIVE)
        ]

    def start_arm(self, home_on_start: bool) -> tuple[bool, bool]:
        """(servo_on, home) for the first connect: no servo while a fault is latched, no
        homing sweep while stopped or faulted (then the arm must be homed by a reset)."""
        servo_on = self.safety.latched is None
        home = home_on_start
        if home and (self.estopped or self.safety.latched is not None):
            home = False
            self._fire(Trigger.LATCH_HOME)
            if self.safety.fault is None:
                self.safety.fault = "not homed at start (stopped or faulted)"
        return servo_on, home

    def started(self, now: float, opened: Opened, wall_seq: int) -> list[act.Action]:
        """The first connect went through at loop time ``now``; ``wall_seq`` is
        ``floor(unix time / period)`` (the state's first ``seq`` follows it)."""
        self._now = now
        self.seq = wall_seq
        self.link_up = True
        self.q = np.asarray(opened.reading.q, dtype=np.float64).copy()
        self.waypoints.restart_at(self.q)
        self._restart_point()
        if opened.needs_home:
            shown = ", ".join(opened.evidence) or "the controller said so"
            self._latch(f"controller not homed ({shown}): reset with home", needs_home=True)
        self._use(opened.reading, now)
        return self._take()

    def peers_answered(
        self, answers: Sequence[tuple[str, bool, str | None]], final: bool
    ) -> tuple[bool, list[act.Action]]:
        """The peers' e-stop at start (robot, estopped, reason per answer): whether the
        question is settled, and the actions. A peer estopped estops this robot; a latch
        from the journal is released only when every other robot answered and none is
        estopped; with ``final`` (time is up) a silent peer keeps the latch."""
        engaged = [(robot, reason) for robot, estop, reason in answers if estop]
        if engaged:
            robot, reason = engaged[0]
            log.warning("estop.adopted_from_peer", peer=robot, reason=reason)
            self._engage(reason or f"estop (reported by {robot})", by=robot, relay=False)
            return True, self._take()
        if not self.estopped:
            return True, self._take()
        answered = {robot for robot, _, _ in answers}
        if self.cell_robots and answered >= self.cell_robots:
            log.warning("estop.released_by_peers", peers=sorted(answered))
            self._release(by="peers")
            return True, self._take()
        if not self.cell_robots or final:
            log.warning("estop.kept_until_released", missing=sorted(self.cell_robots - answered))
            return True, self._take()
        return False, self._take()

    # --- the arm ----------------------------------------------------------------------

    def connected(
        self, ticket: int, now: float, opened: Opened | None, error: str | None
    ) -> list[act.Action]:
        """A :class:`~.actions.Reconnect` ended: ``opened``, or ``error`` (a driver fault)."""
        self._now = now
        then = self._then.pop(ticket, None)
        if then is not None:
            then(opened is not None, opened, error)
        return self._take()

    def _on_open(self, opened: Opened, home: bool) -> None:
        self.generation += 1
        self._aborts = {g: n for g, n in self._aborts.items() if g >= self.generation}
        self.link_up = True
        self.q = np.asarray(opened.reading.q, dtype=np.float64).copy()
        self._restart_point(forget=home)
        if (opened.restarted or opened.needs_home) and not home:
            self._latch("controller restarted (power cycle?): it is not homed", needs_home=True)
        self._use(opened.reading, self._now)

    def _reconnect(self) -> None:
        def done(ok: bool, result: object, error: str | None) -> None:
            if not ok or not isinstance(result, Opened):
                return  # the shell retries
            if self.safety.condition is Condition.LINK_DOWN:
                self._fire(Trigger.LINK_BACK)
            self._on_open(result, home=False)
            log.info("driver.reconnected", q=self.q.round(4).tolist(), latched=self.safety.latched)

        self._out.append(act.Reconnect(self._ticket(done), False, False, for_reset=False))

    def driver_fault(
        self,
        now: float,
        message: str,
        *,
        kind: str | None,
        latched: bool,
        needs_home: bool,
        in_abort: bool = False,
        generation: int | None = None,
    ) -> list[act.Action]:
        """A driver call failed: hold, abort what is queued, fail the active job,
        reconnect; latch if the fault must (``needs_home``: homing first). ``in_abort``:
        it was an abort's, for the arm of ``generation`` (a replaced arm's is ignored)."""
        self._now = now
        if in_abort:
            self._abort_done(generation)
            if generation is not None and generation != self.generation:
                log.info("driver.stale_abort_failed", error=message)
                return self._take()
        reason = f"driver fault: {message}"
        first = self.link_up
        if first:
            log.error("driver.fault", error=message, kind=kind, latched=latched)
        self.link_up = False
        # peers see a robot that goes nowhere (no waypoint is sent until the position is
        # confirmed again, and then the waypoints restart there)
        self.waypoints.restart_at(self.q)
        if in_abort and not first:
            pass  # the abort of a line already down failed: the reconnect is under way
        elif latched or needs_home:
            self._latch(reason, needs_home=needs_home, abort=first and not in_abort)
        else:
            self._fire(Trigger.LINK_FAULT)
            if self.safety.condition is Condition.LINK_DOWN:
                self.safety.fault = reason
            if first and not in_abort:
                self._abort("driver fault")
        self._fail_active(reason)
        if first and not (latched and kind in LINE_FAULT_KINDS):
            self._reconnect()  # a line that garbles is not reopened until a reset
        return self._take()

    @property
    def aborting(self) -> int:
        """Aborts of the current arm still on the line (the robot does not move meanwhile).

        An abort of an arm replaced since does not count: the new arm drops its
        moves on open, and its position is confirmed afresh; the old one's outcome
        may never come (its line is gone)."""
        return self._aborts.get(self.generation, 0)

    def _abort_done(self, generation: int | None) -> None:
        gen = self.generation if generation is None else generation
        left = self._aborts.get(gen, 0) - 1
        if left > 0:
            self._aborts[gen] = left
        else:
            self._aborts.pop(gen, None)

    def _abort(self, why: str) -> None:
        self.planner.cancel_leg()
        self._aborts[self.generation] = self._aborts.get(self.generation, 0) + 1
        self.stats.aborts += 1
        self._out.append(act.Abort(why, self.generation))

    def aborted(
        self, now: float, reading: Reading | None, generation: int | None = None
    ) -> list[act.Action]:
        """The abort went through; the arm stands at ``reading`` (None: no arm to abort).
        ``generation``: the arm it was for (an abort of an arm replaced since changes
        nothing)."""
        self._now = now
        self._abort_done(generation)
        if generation is not None and generation != self.generation:
            return self._take()
        self._restart_point()
        if reading is not None:
            self._use(reading, now)
        return self._take()

    def _latch(self, reason: str, needs_home: bool = False, abort: bool = True) -> None:
        """Latch a fault: the robot holds until an operator resets it."""
        first = self.safety.latched is None
        was_home = self.safety.needs_home
        self._fire(Trigger.LATCH_HOME if needs_home else Trigger.LATCH)
        if first or self.safety.fault is None:
            self.safety.fault = reason
        if first:
            self._journal("set_flag", "fault", self.safety.fault)
        if self.safety.needs_home and not was_home:
            self._journal("set_flag", "needs_home", "yes")
        if not first:
            return
        log.error("fault.latched", reason=reason, needs_home=self.safety.needs_home)
        self._event(None, msg.EventKind.FAULT, reason)
        if abort:
            self._abort("fault")
        self._fail_active(reason)

    def _journal_failed(self, error: str) -> None:
        self.stats.journal_failures += 1
        if self.safety.latched is None or not self.safety.latched.startswith("journal"):
            log.error("journal.failed", error=error)
        if self.safety.latched is None:
            self._latch(f"journal: {error}")

    # --- readings ---------------------------------------------------------------------

    def moved(self, now: float, reading: Reading | None) -> list[act.Action]:
        """A waypoint was sent; ``reading`` came with it (or None)."""
        self._now = now
        self._use(reading, now)
        return self._take()

    def skipped(self, now: float, why: str) -> list[act.Action]:
        """A waypoint did not reach the arm, so the last command is not where the arm
        goes: hold, confirm where it stands, and restart the waypoints there (the job
        goes on)."""
        self._now = now
        self.stats.waypoints_skipped += 1
        log.warning("tick.waypoint_skipped", reason=why)
        self._restart_point()
        return self._take()

    def may_send(self, waypoint: act.SendWaypoint) -> bool:
        """Whether a waypoint queued for the line may still go out: planned since the
        last restart point (so from a command that went out or is queued before it)
        and the robot may move. The line asks just before it sends; a False is
        followed by :meth:`unsent`."""
        return waypoint.epoch == self.epoch and self.safety.may_move

    def unsent(self, now: float, waypoint: act.SendWaypoint, why: str) -> list[act.Action]:
        """A waypoint handed to the line was never sent (:meth:`may_send` said no, the
        line was gone, or a newer one came while one was still queued). If no restart
        point came since it was planned, the last command is not where the arm goes:
        a restart point, as :meth:`skipped`."""
        self._now = now
        self.stats.waypoints_unsent += 1
        if waypoint.epoch == self.epoch:
            log.warning("tick.waypoint_unsent", reason=why)
            self._restart_point()
        return self._take()

    def read_failed(self, now: float, message: str) -> list[act.Action]:
        """A reading could not be taken (a garbled line the driver gave up on, no fault
        latched): what is queued is aborted and the position confirmed afresh, but the
        job goes on (the line's own bound latches a line that keeps failing). A robot
        that may not move (stopped, faulted, confirming) has nothing queued to abort."""
        self._now = now
        self.stats.reads_failed += 1
        log.warning("driver.read_failed", error=message)
        if self.safety.may_move and not self.aborting:
            self._abort("read failed")
        self._restart_point()
        return self._take()

    def read(self, now: float, reading: Reading | None, purpose: act.Purpose) -> list[act.Action]:
        """A reading asked for with ``purpose`` (None: abandoned or not run)."""
        self._now = now
        used = self._use(reading, now)
        if used and purpose is act.Purpose.SETTLE:
            self._settle()
        return self._take()

    def _use(self, reading: Reading | None, now: float) -> bool:
        """Check a reading; a good one becomes ``q`` (and may confirm the position). A bad
        one is a counted fault: the robot holds; after repeats the fault latches."""
        if reading is None:
            return False
        if self.confirmation.is_confirmed:
            command: Array | None = self.waypoints.last
        else:
            # an unconfirmed reading is no yardstick for the next one (the confirmation
            # compares them): the speed is checked from the last confirmed position
            self.check.resync()
            previous = self.confirmation.previous
            if previous is not None:
                self.check.seed(*previous)
            # and the arm stands where its own waypoints took it: within the lag of the
            # last one handed out, whatever two readings agree on (the same digit lost
            # from two readings of a standing arm makes two wrong readings agree)
            command = self._bound
        verdict = self.check.check(reading.q, reading.stamp, now, command)
        if verdict.use:
            self.q = np.asarray(reading.q, dtype=np.float64).copy()
            self._used_tick = self.tick_index
            # a position more than a step from where the waypoints took the arm takes a
            # third reading: a digit lost the same way twice cannot make three agree
            far = self._bound is not None and (
                float(np.linalg.norm(self.q - self._bound)) > self._delta + TOLERANCE_RAD
            )
            confirmed = self.confirmation.observe(self.q, reading.stamp, needed=3 if far else 2)
            if confirmed is not None:
                # the command is where the arm stands (what peers see as our q_cmd)
                self.waypoints.restart_at(confirmed)
                self._bound = self.waypoints.last
                self.stats.confirmations += 1
                if self.safety.condition is Condition.CONFIRMING:
                    self._fire(Trigger.CONFIRMED)
            return True
        if verdict.fault is not None:
            log.warning("readings.fault", fault=verdict.fault, in_a_row=self.check.faults_in_a_row)
            self._restart_point(resync=False)  # the next is still checked against the last good
            if self.check.latched:
                self._latch(f"readings: {verdict.fault}")
        return False

    # --- peers ------------------------------------------------------------------------

    def _known_peer(self, robot: str) -> bool:
        if robot in self.cell_robots:
            return True
        if robot not in self._strangers:
            self._strangers.add(robot)
            log.warning("peer.not_in_cell", peer=robot, cell_robots=sorted(self.cell_robots))
        return False

    def peer_state(self, robot: str, payload: bytes, received: float) -> list[act.Action]:
        """A peer's state bytes, received at loop time ``received``."""
        if self._known_peer(robot):
            self.peers.update(robot, payload, received)
        return self._take()

    def liveliness(self, robot: str, alive: bool, now: float) -> list[act.Action]:
        if self._known_peer(robot):
            self.peers.set_alive(robot, alive, now)
        return self._take()

    def _on_implausible_peer(self, robot: str, reason: str) -> None:
        job = self.active.job_id if self.active else None
        self._event(job, msg.EventKind.PEER_IMPLAUSIBLE, f"{robot}: {reason}")

    def _on_conflicting_peer(self, robot: str, reason: str) -> None:
        """Two sources claim ``robot``'s state (a ghost): the view holds us; say so."""
        job = self.active.job_id if self.active else None
        self._event(job, msg.EventKind.PEER_CONFLICT, f"{robot}: {reason}")

    # --- e-stop -----------------------------------------------------------------------

    def estop(self, payload: bytes, identity: str) -> list[act.Action]:
        """A put on ``estop`` or ``estop/<identity>`` (operators): engage (relayed at once
        on this robot's fail-safe key) or release."""
        ask = read_estop(payload)
        if ask.problem is not None:
            if ask.engage is None:
                log.warning("estop.rejected", problem=ask.problem)
                return self._take()
            log.warning("estop.malformed_engage_honoured", problem=ask.problem)
        # The bare key names no identity: the payload's "by" says which operator it was.
        who = ask.by if identity == msg.BARE_ESTOP_IDENTITY and ask.by else identity
        if ask.engage:
            self._engage(ask.reason or "estop", by=who, relay=True)
        elif ask.engage is False and self.estopped:
            self._release(by=who)
        return self._take()

    def robot_estop(self, robot: str, payload: bytes) -> list[act.Action]:
        """A put on ``robots/<robot>/estop`` (a robot's fail-safe key): it always engages
        (a robot cannot release: a release there is not an authorised one), never relayed."""
        ask = read_estop(payload)
        by = robot
        try:
            claim = msg.decode(msg.EStop, payload)
        except msg.MessageError:
            claim = None
        if claim is not None and claim.by is not None:
            by = claim.by  # a relay: the operator who engaged it (the reason says "relay")
        if ask.engage and ask.problem is None:
            reason = ask.reason or f"estop (engaged by {robot})"
        else:
            reason = f"estop (engaged by {robot}: {ask.problem or 'a release on a robot key'})"
            log.warning("estop.robot_key_not_an_engage", peer=robot, problem=ask.problem)
        log.warning("estop.engaged_by_robot", peer=robot, by=by)
        self._engage(reason, by=by, relay=False)
        return self._take()

    def _engage(self, reason: str, by: str, relay: bool) -> None:
        first = not self.estopped
        self._fire(Trigger.ESTOP)
        self.safety.estop_reason = reason
        self.safety.estop_by = by
        if self.link_up and (first or not self.aborting):
            # first: nothing goes out before the arm is told to stop (an engage repeated
            # while the abort is on the line, a relay of it, adds no second one)
            self._abort("estop")
        if relay:
            relayed = msg.EStop(engage=True, reason=f"relay: {reason}", by=by)
            self._out.append(act.RelayEstop(msg.encode(relayed)))
        self._journal("set_flag", "estop", reason)
        if first:
            log.warning("estop.engaged", reason=reason, by=by)
            job_id = self.active.job_id if self.active else None
            self._event(job_id, msg.EventKind.ESTOP, f"engaged: {reason}")
            self._audit(by, "estop_engaged", job_id, reason)
            self._fail_active("estop")

    def _release(self, by: str) -> None:
        self._fire(Trigger.RELEASE)
        self._restart_point()
        self._journal("set_flag", "estop", None)
        log.info("estop.released", by=by)
        self._event(None, msg.EventKind.ESTOP, "released")
        self._audit(by, "estop_released", None, None)

    # --- jobs -------------------------------------------------------------------------

    def job_request(
        self, request: object, identity: str, payload: bytes, now: float
    ) -> list[act.Action]:
        """A ``jobs`` query from ``identity``: refused at once (busy, stopping, a journal
        fault, pick equal to place) or handed to intake on the journal thread."""
        if self.stopping:
            self._reply_err(request, msg.ErrorCode.UNAVAILABLE, "service is stopping")
            return self._take()
        if not self.rate.allow(identity, now):
            wait = self.rate.retry_after_s(identity)
            detail = (
                f"more than {self.rate.rate_per_s:g} requests/s from {identity}: "
                f"retry in {wait:g} s"
            )
            self._reply_err(request, msg.ErrorCode.BUSY, detail)
            return self._take()
        if self._intake_pending >= MAX_PENDING:
            self._reply_err(
                request, msg.ErrorCode.BUSY, f"{MAX_PENDING} requests are waiting: retry later"
            )
            return self._take()
        latched = self.safety.latched
        if latched is not None and latched.startswith("journal"):
            detail = f"the job journal cannot be written: {latched}"
            self._reply_err(request, msg.ErrorCode.UNAVAILABLE, detail)
            return self._take()
        try:
            job = msg.decode(msg.JobRequest, payload)
        except msg.MessageError:
            pass  # intake answers with the precise error
        else:
            if job.pick == job.place:
                detail = f"pick = place = {job.pick!r}: a job must move between two tables"
                self._reply_err(request, msg.ErrorCode.INVALID, detail)
                return self._take()
        self._intake_pending += 1
        ticket = self._tickets + 1  # the one _ticket() below hands out

        def taken(ok: bool, result: object, error: str | None) -> None:
            self._intake_pending -= 1
            self._intake_requests.pop(ticket, None)
            if not ok or not isinstance(result, Intake):
                self._journal_failed(error or "intake failed")
                detail = f"the job journal cannot be written: {error}"
                self._reply_err(request, msg.ErrorCode.UNAVAILABLE, detail)
                return
            if not result.ok:
                log.warning("jobs.rejected", error=result.error)
                self._out.append(act.Reply(request, result.payload, ok=False))
                return
            self._out.append(act.Reply(request, result.payload, ok=True))
            new = result.new_job
            if new is not None:
                self.queue.append(_Queued(new.job_id, new.pick, new.place, msg.JobStatus.QUEUED))
                log.info("jobs.accepted", job_id=new.job_id, pick=new.pick, place=new.place)
                detail = f"{new.pick}->{new.place} queued {result.queued}"
                self._event(new.job_id, msg.EventKind.ACCEPTED, detail)
                self._audit(identity, "dispatched", new.job_id, f"{new.pick}->{new.place}")

        self._out.append(act.TakeJob(self._ticket(taken), payload, identity))
        self._intake_requests[ticket] = request
        return self._take()

    def job_taken(self, ticket: int, result: Intake | None, error: str | None) -> list[act.Action]:
        then = self._then.pop(ticket, None)
        if then is not None:
            then(result is not None, result, error)
        return self._take()

    def journal_done(
        self, ticket: int, ok: bool, result: object = None, error: str | None = None
    ) -> list[act.Action]:
        """A :class:`~.actions.JournalCall` ended (``ok`` with ``result``, or ``error``)."""
        then = self._then.pop(ticket, None)
        if then is not None:
            then(ok, result, error)
        return self._take()

    def _durable(self, method: str, *args: object) -> None:
        """A stage write of the active job: it moves on only once this is committed."""
        self._durable_wait += 1

        def done(ok: bool, result: object, error: str | None) -> None:
            self._durable_wait = max(0, self._durable_wait - 1)

        self._journal(method, *args, then=done)

    def _next_job(self) -> None:
        """Make the first unfinished job active (a resumed one keeps its stage)."""
        if not self.queue:
            return
        entry = self.queue[0]
        resumed = entry.status is msg.JobStatus.ACTIVE
        stage = entry.stage or Stage.TO_PICK
        entry.status, entry.stage = msg.JobStatus.ACTIVE, stage
        self.active = JobMachine(entry.job_id, entry.pick, entry.place, stage)
        # not waited for: a start that is lost in a crash resumes the job at its last
        # durable stage; a failing write latches a journal fault (the arm stops)
        self._journal("start", entry.job_id, stage)
        detail = f"{entry.pick}->{entry.place}" + (f" resumed at {stage}" if resumed else "")
        log.info("jobs.started", job_id=entry.job_id, stage=str(stage), resumed=resumed)
        self._event(entry.job_id, msg.EventKind.STARTED, detail)

    def _forget(self, job_id: str) -> None:
        self.queue = [e for e in self.queue if e.job_id != job_id]

    def _drop_active(self) -> JobMachine | None:
        active, self.active = self.active, None
        if active is not None:
            self.planner.cancel_leg()
            self._durable_wait = 0
            self._forget(active.job_id)
        return active

    def _fail(self, job_id: str, reason: str, then: _Then | None = None) -> None:
        self._forget(job_id)
        self._journal("fail", job_id, reason, then=then)
        log.warning("jobs.failed", job_id=job_id, reason=reason)
        self._event(job_id, msg.EventKind.FAILED, reason)

    def _fail_active(self, reason: str) -> None:
        active = self._drop_active()
        if active is not None:
            self._fail(active.job_id, reason)

    def _advance(self, job: JobMachine, stage: Stage) -> None:
        for entry in self.queue:
            if entry.job_id == job.job_id:
                entry.stage = stage
        self._durable("advance", job.job_id, stage)

    def _finish(self) -> None:
        active = self._drop_active()
        if active is None:
            return
        self._journal("finish", active.job_id)
        log.info("jobs.done", job_id=active.job_id)
        self._event(active.job_id, msg.EventKind.DONE, None)

    # --- operators: cancel, reset, status ----------------------------------------------

    def cancel(self, request: object, identity: str, payload: bytes) -> list[act.Action]:
        """Cancel a job: a queued one is removed, the active one stopped (an abort)."""
        if self.stopping:
            self._reply_err(request, msg.ErrorCode.UNAVAILABLE, "service is stopping")
            return self._take()
        try:
            ask = msg.decode(msg.CancelRequest, payload)
        except msg.MessageError as exc:
            self._out.append(act.Reply(request, msg.error_reply(exc.code, exc.detail), ok=False))
            return self._take()
        job_id = ask.job_id
        active = self.active
        queued = next((e for e in self.queue if e.job_id == job_id), None)

        def answer(was: msg.JobStatus) -> _Then:
            def done(ok: bool, result: object, error: str | None) -> None:
                if not ok:
                    self._reply_err(request, msg.ErrorCode.UNAVAILABLE, str(error))
                    return
                log.warning("jobs.cancelled", job_id=job_id, was=str(was), by=identity)
                self._reply(request, msg.CancelDone(job_id=job_id, was=was))

            return done

        if active is not None and active.job_id == job_id:
            if self.link_up:
                self._abort("cancel")
            self._drop_active()
            self._fail(job_id, "cancelled", then=answer(msg.JobStatus.ACTIVE))
            self._audit(identity, "cancelled", job_id, "active")
        elif queued is not None:
            self._fail(job_id, "cancelled", then=answer(msg.JobStatus.QUEUED))
            self._audit(identity, "cancelled", job_id, "queued")
        else:

            def looked_up(ok: bool, record: object, error: str | None) -> None:
                if not ok:
                    self._reply_err(request, msg.ErrorCode.UNAVAILABLE, str(error))
                elif not isinstance(record, JobRecord):
                    detail = f"job {job_id!r} is not on robot {self.robot}"
                    self._reply_err(request, msg.ErrorCode.NOT_FOUND, detail)
                else:
                    detail = f"job {job_id!r} is {record.status} already"
                    self._reply_err(request, msg.ErrorCode.CONFLICT, detail)

            self._journal("get", job_id, then=looked_up)
        return self._take()

    def reset(self, request: object, identity: str, payload: bytes) -> list[act.Action]:
        """Clear a latched fault (operator): servo on, home if asked, journal probed."""
        if self.stopping:
            self._reply_err(request, msg.ErrorCode.UNAVAILABLE, "service is stopping")
            return self._take()
        try:
            ask = msg.decode(msg.ResetRequest, payload)
        except msg.MessageError as exc:
            self._out.append(act.Reply(request, msg.error_reply(exc.code, exc.detail), ok=False))
            return self._take()

        def refuse(detail: str) -> None:
            log.warning("reset.refused", detail=detail)
            self._reply_err(request, msg.ErrorCode.FAULT, detail)

        safety = self.safety
        if safety.needs_home and not ask.home:
            refuse("the controller is not homed: reset with home (the arm sweeps)")
            return self._take()
        if ask.home and self.estopped:
            refuse("cannot home while the e-stop is engaged")
            return self._take()
        if ask.home and self.active is not None:
            refuse(f"cannot home while job {self.active.job_id} is active")
            return self._take()
        cleared = safety.latched
        if cleared is None and not ask.home and safety.link_fault is None:
            self._reply(request, msg.ResetDone(cleared=None, homed=False))
            return self._take()
        log.warning("reset.requested", reason=ask.reason, fault=cleared, home=ask.home, by=identity)

        def opened(ok: bool, result: object, error: str | None) -> None:
            if not ok or not isinstance(result, Opened):
                self.link_up = True  # the fault below is this one's
                self.driver_fault(self._now, str(error), kind=None, latched=False, needs_home=False)
                refuse(f"the arm did not come back: {error}")
                return
            self._on_open(result, home=ask.home)
            if ask.home and self.estopped:  # engaged while homing: the sweep was aborted
                self._latch("the e-stop was engaged while homing", needs_home=True)
                refuse("the e-stop was engaged while homing: reset with home again")
                return
            if self.safety.needs_home and not ask.home:
                refuse("the controller restarted: reset with home (the arm sweeps)")
                return
            self._fire(Trigger.RESET_HOME if ask.home else Trigger.RESET)
            self._restart_point()
            self._bound = None  # the operator's: the arm may have been moved by hand
            self.check.restart_count()
            self._journal("set_flag", "fault", None)
            if ask.home:
                self._journal("set_flag", "needs_home", None)
            log.warning("reset.done", reason=ask.reason, cleared=cleared, homed=ask.home)
            self._event(None, msg.EventKind.RESET, f"{ask.reason} (cleared: {cleared})")
            self._audit(identity, "reset", None, f"{ask.reason} (cleared: {cleared})")
            self._reply(request, msg.ResetDone(cleared=cleared, homed=ask.home))

        def reconnect() -> None:
            ticket = self._ticket(opened)
            self._out.append(act.Reconnect(ticket, servo_on=True, home=ask.home, for_reset=True))

        if cleared is not None and cleared.startswith("journal"):

            def probed(ok: bool, result: object, error: str | None) -> None:
                if not ok:
                    refuse(f"the journal still fails: {error}")
                    return
                reconnect()

            self._out.append(act.JournalCall(self._ticket(probed), "probe", ()))
        else:
            reconnect()
        return self._take()

    def status(
        self, request: object, identity: str, now: float, tick: msg.TickStats | None
    ) -> list[act.Action]:
        """The ``status`` reply (bounded, rate-limited per identity)."""
        if not self.status_rate.allow(identity, now):
            wait = self.status_rate.retry_after_s(identity)
            detail = f"too many status requests from {identity}: retry in {wait:g} s"
            self._reply_err(request, msg.ErrorCode.BUSY, detail)
            return self._take()
        entries = [  # only what the reply holds: a long queue costs no more
            msg.QueueEntry(job_id=e.job_id, pick=e.pick, place=e.place, status=e.status)
            for e in self.queue[:STATUS_QUEUE_MAX]
        ]
        payload = bounded_status(
            state=self.last_state,
            queue=entries,
            queue_total=len(self.queue),
            estopped=self.estopped,
            estop_reason=self.safety.estop_reason if self.estopped else None,
            tick=tick,
            fault=self.fault,
            certificate=self.planner.certificate.report(),
            estop_by=self.safety.estop_by if self.estopped else None,
        )
        self._out.append(act.Reply(request, payload, ok=True))
        return self._take()

    def status_line(self) -> str:
        active = self.active.job_id if self.active else "-"
        return (
            f"{self.mode} job={active} unfinished={len(self.queue)} "
            f"estop={self.estopped} fault={self.fault or '-'}"
        )

    # --- the tick ---------------------------------------------------------------------

    def tick(
        self, now: float, deadline: float | None = None, *, line_busy: bool = False
    ) -> list[act.Action]:
        """One tick at loop time ``now`` (woken for ``deadline``): decide, publish the state,
        then what the line does (a waypoint, a reading for the grip, or a reading).

        ``line_busy``: the line is still carrying out the last line action handed to
        it (or one waits for it). The tick then asks nothing of the line: a moving
        job plans nothing and holds at the last command (``stats.line_holds``), so a
        target is only ever planned once the outcome of the one before it is known,
        and no reading queues up behind a waypoint."""
        self._now = now
        self._line_busy = line_busy
        if deadline is not None and now - deadline > PAUSE_TICKS * self.period_s:
            log.warning("tick.resync_after_pause", late_s=round(now - deadline, 3))
            self.check.resync()
        view = self.peers.view(now, self.stale_after_s)
        asks = self.link_up and not line_busy
        line: act.Action | None = act.ReadArm(act.Purpose.TRACK) if asks else None
        self.mode, q_next, line = self._decide(view, line)
        if not isinstance(line, act.SendWaypoint):
            self._clearance = _finite_or_none(self.planner.clearance(q_next, view))
        self._publish_state(q_next)
        if line is not None:
            self._out.append(line)
        self.tick_index += 1
        return self._take()

    def _decide(
        self, view: PeerView, track: act.Action | None
    ) -> tuple[msg.Mode, Array, act.Action | None]:
        """The tick's mode (the one place it is decided), waypoint and line action."""
        hold = self.waypoints.hold()
        if self.estopped:
            return msg.Mode.ESTOPPED, hold, track
        if self.safety.fault is not None:
            return msg.Mode.FAULTED, hold, track
        if self.aborting:
            # an abort runs: wait for where the arm is. A robot with no job to do is
            # idle meanwhile (peers count a holding robot as one in a task, and an
            # operator releasing the e-stop sees idle robots, not a stop still on the
            # line); with a job it holds until the abort is done.
            mode = msg.Mode.HOLDING if self.active is not None or self.queue else msg.Mode.IDLE
            if mode is msg.Mode.IDLE:
                self._problem = self._strategy = None
            return mode, hold, track
        if self.active is None and self.safety.condition is Condition.READY:
            self._next_job()
        if self.active is not None:
            mode, q_next, line = self._job_tick(view, track)
            if self.active is not None:
                return mode, q_next, line
        self._problem = self._strategy = None
        return msg.Mode.IDLE, hold, track

    def _job_tick(
        self, view: PeerView, track: act.Action | None
    ) -> tuple[msg.Mode, Array, act.Action | None]:
        active = self.active
        assert active is not None
        hold = self.waypoints.hold()
        holding, moving = msg.Mode.HOLDING, msg.Mode.MOVING
        if self.safety.condition is not Condition.READY:
            return holding, hold, track  # confirming where the arm stands
        if self._durable_wait:
            return moving, hold, track  # in its task; the stage is not durable yet
        if not active.moving:
            asks = self.link_up and not self._line_busy
            return moving, hold, act.ReadArm(act.Purpose.SETTLE) if asks else None
        # only a neighbour can reach this robot's workspace: only its state is waited for
        waiting = [r for r in view.stale if r in self.planner.neighbours]
        if waiting:
            if self.mode is not msg.Mode.HOLDING:
                log.warning("tick.hold_stale_peers", peers=waiting)
            self.stats.peer_holds += 1
            return holding, hold, track
        if self.check.faults_in_a_row or self.tick_index - self._used_tick > FRESH_WITHIN_TICKS:
            return holding, hold, track  # the last reading was bad or old: read first
        leg = self.planner.leg
        if leg is None:
            task = f"{self._at_table or '*'}->{active.table}"
            goal = np.asarray(self.cell.spot(self.robot, active.table), dtype=np.float64)
            leg = self.planner.start_leg(goal, task, self.tick_index, self._plan_from())
        if self._line_busy:
            # the line still carries the last line action: plan nothing (the next target
            # is planned from its outcome), hold at the last command; a leg that has not
            # taken its first step has no problem or strategy yet: holding, not moving
            self.stats.line_holds += 1
            return (moving if leg.problem is not None else holding), hold, None
        try:
            outcome = self.planner.step(self._plan_from(), view, self.tick_index)
        except PlanningError as exc:
            self._fail_active(f"planning error: {exc}")
            return holding, hold, track
        except Exception as exc:  # a planner bug: hold, fail the job, keep the service up
            log.exception("tick.planner_error", task=leg.task)
            self._fail_active(f"internal planner error: {type(exc).__name__}: {exc}")
            return holding, hold, track
        self._problem = msg.Problem(leg.problem) if leg.problem is not None else None
        self._strategy = leg.strategy.name if leg.strategy is not None else None
        self._clearance = _finite_or_none(outcome.clearance_m)
        for fault in outcome.new_faults:
            self._event(
                active.job_id,
                msg.EventKind.STRATEGY_FAULT,
                f"{fault} on {leg.task} (problem {leg.problem}, strategy {self._strategy})",
            )
        if outcome.certificate_breach is not None:
            self._event(active.job_id, msg.EventKind.CERTIFICATE_BREACH, outcome.certificate_breach)
        if outcome.reanchored and leg.anchors > 1:
            log.info("tick.reanchored", task=leg.task, problem=str(leg.problem))
        mode = holding if outcome.behaviour is Behaviour.HOLD else moving
        if outcome.expired:
            ticks = self.tick_index - leg.start_tick
            self._fail_active(f"gave up {leg.task} after {ticks} ticks")
            return holding, hold, track
        target = self.waypoints.peek(outcome.q_next)
        refusal = target_refusal(
            target,
            last_command=self.waypoints.last,
            confirmed=self.confirmation.confirmed,
            confirmed_at=self.confirmation.confirmed_at,
            now=self._now,
            period_s=self.period_s,
            delta_rad=self._delta,
            lower=self._lower,
            upper=self._upper,
            top_speed=self._speed,
        )
        if refusal is not None:
            self.stats.targets_refused += 1
            log.warning("tick.target_refused", reason=refusal)
            self._restart_point()
            return holding, hold, track
        if outcome.arrived:
            self.planner.cancel_leg()
            if active.stage is Stage.TO_PICK:
                self._at_table = active.pick
            self._advance(active, active.arrived())
        q_next = self.waypoints.next(target)
        self._bound = self.waypoints.last
        return mode, q_next, act.SendWaypoint(q_next, self.period_s, self.epoch)

    def _settle(self) -> None:
        """At a spot (after a fresh reading): grip once the arm is really there."""
        active = self.active
        if active is None or self.estopped or active.moving or self._durable_wait:
            return
        goal = np.asarray(self.cell.spot(self.robot, active.table), dtype=np.float64)
        off = float(np.max(np.abs(self.q - goal)))
        step = active.settle(off, self.period_s)
        if step is Settle.WAIT:
            return
        if step is Settle.FAIL:
            self._fail_active(f"arm does not settle at the {active.table} spot: {off:.4f} rad off")
            return
        if step is Settle.MOVE_AGAIN:
            log.warning("jobs.not_settled", job_id=active.job_id, table=active.table, off_rad=off)
            self._advance(active, active.stage)
            self._restart_point()  # the arm stands: confirm where before moving again
            return
        self._out.append(act.Grip(active.job_id, active.closes))

    def gripped(self, now: float, job_id: str, done: bool) -> list[act.Action]:
        """A :class:`~.actions.Grip` ended (``done``: it went through, not abandoned)."""
        self._now = now
        active = self.active
        if not done or active is None or active.job_id != job_id or self.estopped:
            return self._take()  # abandoned by the e-stop or a cancel: failed already
        following = active.gripped()
        if following is not None:
            self._advance(active, following)
        else:
            self._at_table = active.place
            self._finish()
        return self._take()

    def _plan_from(self) -> Array:
        """Plan from the last command unless the arm is far from it (then from where it is;
        the waypoint is still cut to Δ from the last command)."""
        q_cmd = self.waypoints.last
        if float(np.max(np.abs(self.q - q_cmd))) > 4 * self._delta:
            return self.q.copy()
        return q_cmd.copy()

    def _publish_state(self, q_cmd: Array) -> None:
        self.seq += 1
        active = self.active
        state = msg.RobotState(
            robot=self.robot,
            seq=self.seq,
            stamp=self._wall(),
            q=_joints(self.q),
            q_cmd=_joints(q_cmd),
            mode=self.mode,
            job=active.job_id if active else None,
            problem=self._problem if active else None,
            strategy=self._strategy if active else None,
            clearance=self._clearance,
        )
        self.last_state = state
        self._out.append(act.PublishState(state, msg.encode(state)))

    def stop(self) -> list[act.Action]:
        """A stop was asked: new requests are answered ``unavailable``."""
        self.stopping = True
        return self._take()

    def shutdown(self) -> list[act.Action]:
        """The tasks are over: requests still in intake are answered ``unavailable`` (a
        retry with the same job_id is safe: a job journaled meanwhile is found again)."""
        self.stopping = True
        pending, self._intake_requests = self._intake_requests, {}
        for ticket, request in pending.items():
            self._then.pop(ticket, None)
            self._reply_err(request, msg.ErrorCode.UNAVAILABLE, "service is stopping")
        self._intake_pending = 0
        return self._take()


def estop_answers(replies: Sequence[tuple[str, bytes]]) -> list[tuple[str, bool, str | None]]:
    """(robot, estopped, reason) of every peer status reply that says whether it is."""
    answers: list[tuple[str, bool, str | None]] = []
    for robot, payload in replies:
        try:
            status = msg.decode(msg.StatusReply, payload)
        except msg.MessageError as exc:
            log.warning("estop.peer_status_rejected", peer=robot, detail=exc.detail)
            continue
        if "estop" in status.model_fields_set:  # a peer that does not say is no vote
            answers.append((robot, status.estop, status.estop_reason))
    return answers


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _joints(q: Array) -> tuple[float, float, float, float, float]:
    values = [float(v) for v in np.asarray(q, dtype=np.float64).reshape(5)]
    return (values[0], values[1], values[2], values[3], values[4])
