"""Carrying out the robot controller's actions: the shell's half of every decision.

:class:`Executor` takes the actions a
:class:`~spp_service.service.controller.RobotController` method returned and
does them: puts on Zenoh, replies, journal calls on the journal's own thread
(submitted in order, reported back as events), the abort (never behind the
arm's lock), a reset's reconnect, and the tick's serial exchanges: handed to
the line's courier (:meth:`Executor.submit_line`; one task,
:meth:`Executor.courier_forever`, carries them out with :meth:`Executor.line`),
the reconnects after a link fault
(:meth:`Executor.reconnect_forever`), feeding every outcome back to the
controller. No decision is taken here.

The metrics (:class:`~spp_service.metrics.ServiceMetrics`) are counted here
too, where the actions are carried out: every event put, every ``busy``
reply, every driver fault (``driver_<kind>``), and once a tick
(:meth:`Executor.tick_done`) the tick's times, the mode, the queue, the
serial line's use and the peers' ages; the line's lateness
(:class:`~spp_service.service.courier.LineStats`, the controller's
``line_holds`` and ``waypoints_unsent``) as ``spp_line_*`` counters in the same
registry.
"""

from __future__ import annotations

import asyncio
import weakref
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from typing import Any, Protocol, runtime_checkable

import structlog
from prometheus_client import Counter

from spp_service.errors import ServiceError
from spp_service.metrics import ServiceMetrics
from spp_service.service import actions as act
from spp_service.service.arm import Arm, ArmFaultError, Array, Reading, WaypointSkippedError
from spp_service.service.arm_link import ArmLink
from spp_service.service.controller import ControllerStats, RobotController
from spp_service.service.courier import LineAction, LineCourier
from spp_service.service.intake import Intake, take_job
from spp_service.service.journal import Journal, JournalThread
from spp_service.service.retry import Backoff
from spp_service.service.zenoh_bridge import ZenohBridge
from spp_service.wire import messages as msg

log = structlog.get_logger(__name__)

#: Actions that use the serial line: only the line's courier carries them out.
LINE_ACTIONS = (act.SendWaypoint, act.ReadArm, act.Grip)
_LINE = LINE_ACTIONS
#: First pause between reconnection attempts after a driver fault, s (doubles to 4 s).
RECONNECT_S = 1.0


@runtime_checkable
class Replier(Protocol):
    """What a :class:`~.actions.Reply` answers: a query that takes one data or error
    reply (:class:`~spp_service.service.zenoh_bridge.Request` on Zenoh)."""

    def reply(self, payload: bytes) -> None: ...

    def reply_err(self, payload: bytes) -> None: ...


class Executor:
    """Carries out ``controller``'s actions on ``link``; the service sets ``bridge``,
    ``journal``, ``thread`` and ``tasks`` as its lifecycle opens them (an action that
    needs a task before the tasks run waits in ``deferred``)."""

    def __init__(
        self, controller: RobotController, link: ArmLink, metrics: ServiceMetrics | None = None
    ) -> None:
        self.controller = controller
        self.link = link
        self.metrics = metrics if metrics is not None else ServiceMetrics(controller.robot)
        self.bridge: ZenohBridge | None = None
        self.journal: Journal | None = None
        self.thread: JournalThread | None = None
        self.tasks: asyncio.TaskGroup | None = None
        self.deferred: list[act.Action] = []
        self.reconnects: asyncio.Queue[int] = asyncio.Queue()
        self.courier = LineCourier(self._carry, self._drop, _loop_time)
        self._line_metrics = _LineMetrics(self.metrics)

    def start(self, tasks: asyncio.TaskGroup) -> None:
        """The tasks run: carry out what waited for them."""
        self.tasks = tasks
        deferred, self.deferred = self.deferred, []
        self.do(deferred)

    def do(self, actions: Sequence[act.Action]) -> None:
        """Carry out the controller's actions that need no line (from any loop callback)."""
        for action in actions:
            if isinstance(action, _LINE):
                log.error("service.line_action_outside_tick", action=type(action).__name__)
            else:
                self._act(action)

    def _act(self, action: act.Action) -> None:
        bridge = self.bridge
        if isinstance(action, act.PublishState):
            if bridge is not None:
                bridge.publish_state(action.payload)
        elif isinstance(action, act.PublishEvent):
            event = action.event
            self.metrics.on_event(str(event.event), event.detail)
            if bridge is not None:
                bridge.publish_event(action.payload)
        elif isinstance(action, act.RelayEstop):
            if bridge is not None:
                bridge.publish_estop(action.payload)
        elif isinstance(action, act.Reply):
            request = action.request
            assert isinstance(request, Replier)
            if not action.ok and _is_busy(action.payload):
                self.metrics.intake_busy()
            (request.reply if action.ok else request.reply_err)(action.payload)
        elif self.tasks is None:
            self.deferred.append(action)  # before the tasks start: once they do
        elif isinstance(action, act.Abort):
            self._abort(action)
        elif isinstance(action, act.Reconnect):
            if action.for_reset:
                self._spawn(self._reset_connect(action), "reset-connect")
            else:
                self.reconnects.put_nowait(action.ticket)
        elif isinstance(action, act.JournalCall | act.TakeJob):
            self.journal_call(action)

    def journal_call(self, action: act.JournalCall | act.TakeJob) -> None:
        journal, thread, tasks = self.journal, self.thread, self.tasks
        assert tasks is not None
        ctl = self.controller
        if journal is None or thread is None:
            return
        if isinstance(action, act.TakeJob):
            robot, tables, who = ctl.robot, ctl.tables, action.identity
            future = thread.submit(take_job, action.payload, robot, tables, journal, identity=who)
        else:
            future = thread.submit(getattr(journal, action.method), *action.args)

        async def report() -> None:
            result: object = None
            error: str | None = None
            try:
                result = await future
            except ServiceError as exc:
                error = str(exc)
            if isinstance(action, act.TakeJob):
                taken = result if isinstance(result, Intake) else None
                self.do(ctl.job_taken(action.ticket, taken, error or "intake failed"))
            else:
                self.do(ctl.journal_done(action.ticket, error is None, result, error))

        if not self._spawn(report(), "journal"):  # shutting down: the write still lands
            future.add_done_callback(_log_late_failure)

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> bool:
        """Run ``coro`` as a task of the service's group; False (``coro`` closed) once the
        group is shutting down (a stop, or a task that failed), when nothing new starts
        and the shutdown stops the arm itself."""
        tasks = self.tasks
        if tasks is not None:
            try:
                tasks.create_task(coro, name=name)
            except RuntimeError:  # "TaskGroup ... is shutting down"
                pass
            else:
                return True
        coro.close()
        log.info("service.not_started_at_shutdown", task=name)
        return False

    def _abort(self, action: act.Abort) -> None:
        ctl, tasks = self.controller, self.tasks
        assert tasks is not None
        loop = asyncio.get_running_loop()
        generation = action.generation

        def stopped(reading: Reading | None) -> None:
            self.do(ctl.aborted(loop.time(), reading, generation))

        def failed(exc: ArmFaultError) -> None:
            self.metrics.fault(f"driver_{exc.kind or 'io'}")
            self.do(fault_actions(ctl, loop.time(), exc, in_abort=True, generation=generation))

        try:
            self.link.abort_soon(tasks, action.why, stopped, failed)
        except RuntimeError:  # the group is shutting down: its last step stops the arm
            log.info("service.not_started_at_shutdown", task="abort")
            return
        if not self.link.aborting:  # no arm to abort (a new one drops its moves on open)
            self.do(ctl.aborted(loop.time(), None, generation))

    async def _reset_connect(self, action: act.Reconnect) -> None:
        loop = asyncio.get_running_loop()
        try:
            opened = await self.link.connect(servo_on=action.servo_on, home=action.home)
        except ArmFaultError as exc:
            self.do(self.controller.connected(action.ticket, loop.time(), None, str(exc)))
            return
        self.do(self.controller.connected(action.ticket, loop.time(), opened, None))

    async def reconnect_forever(self) -> None:
        """The ``driver`` task: for each reconnect the controller asks for after a link
        fault, open a fresh arm (servo untouched) until one answers, pausing
        :data:`RECONNECT_S` doubling to four times that between attempts. A failure the
        link latched (a line that failed too often) goes to the controller as a fault,
        which waits for an operator's reset."""
        loop = asyncio.get_running_loop()
        while True:
            ticket = await self.reconnects.get()
            backoff = Backoff(RECONNECT_S, 4 * RECONNECT_S)
            while True:
                try:
                    opened = await self.link.connect(servo_on=False, home=False)
                except ArmFaultError as exc:
                    log.error("driver.reconnect_failed", error=str(exc), latched=exc.latched)
                    if exc.latched:
                        self.do(fault_actions(self.controller, loop.time(), exc))
                        break
                    await backoff.wait()
                    continue
                self.do(self.controller.connected(ticket, loop.time(), opened, None))
                break

    def submit_line(self, actions: Sequence[act.Action]) -> None:
        """Hand the tick's line actions to the courier; never waits for the line."""
        for action in actions:
            if isinstance(action, _LINE):
                self.courier.submit(action)

    async def courier_forever(self) -> None:
        """The ``line`` task: the courier, the only caller of the line's exchanges."""
        await self.courier.run()

    async def _carry(self, action: LineAction) -> None:
        await self.line([action])

    def _drop(self, action: LineAction, why: str) -> None:
        """A line action that will never be carried out, reported to the controller."""
        ctl = self.controller
        now = _loop_time()
        if isinstance(action, act.SendWaypoint):
            self.do(ctl.unsent(now, action, why))
        elif isinstance(action, act.ReadArm):
            self.do(ctl.read(now, None, action.purpose))
        else:
            self.do(ctl.gripped(now, action.job_id, False))

    async def line(self, actions: Sequence[act.Action]) -> None:
        """Serial exchanges, in order (the courier's, after the state went out), and
        what follows them. Every waypoint is reported back exactly once: ``moved``,
        ``skipped`` (the driver's gap) or ``unsent`` (not sent: a restart point
        since it was planned, the robot may not move, a line fault)."""
        ctl = self.controller
        loop = asyncio.get_running_loop()
        for action in actions:
            try:
                if isinstance(action, act.SendWaypoint):
                    if not ctl.may_send(action):  # a stop, a fault or a restart point came
                        self.do(ctl.unsent(loop.time(), action, "not sent: may not move"))
                        continue
                    try:
                        sent = await self.link.exchange(_mover(action.q, action.duration_s))
                    except WaypointSkippedError as exc:
                        more = ctl.skipped(loop.time(), str(exc))
                    except ArmFaultError:
                        self.do(ctl.unsent(loop.time(), action, "a line fault"))
                        raise
                    else:
                        if sent is None:  # abandoned, or an abort was on the line
                            more = ctl.unsent(loop.time(), action, "an abort came first")
                        else:
                            more = ctl.moved(loop.time(), sent[0])
                elif isinstance(action, act.ReadArm):
                    if not self.link.connected:
                        self.do(ctl.read(loop.time(), None, action.purpose))
                        continue
                    try:
                        reading = await self.link.exchange(_read)
                    except ArmFaultError as exc:
                        if exc.kind is not None or exc.latched or exc.needs_home:
                            raise  # the link is gone or a fault latched: a driver fault
                        self.metrics.fault("driver_io")
                        more = ctl.read_failed(loop.time(), str(exc))
                    else:
                        more = ctl.read(loop.time(), reading, action.purpose)
                elif isinstance(action, act.Grip):
                    done = await self.link.exchange(_gripper(action.closes))
                    more = ctl.gripped(loop.time(), action.job_id, done is True)
                else:
                    continue
            except ArmFaultError as exc:
                self.metrics.fault(f"driver_{exc.kind or 'io'}")
                self.do(fault_actions(ctl, loop.time(), exc))
                return
            self.do([a for a in more if not isinstance(a, _LINE)])
            await self.line([a for a in more if isinstance(a, _LINE)])

    def tick_done(
        self,
        compute_s: float,
        jitter_s: float,
        overruns: int,
        usage: tuple[int, float],
        now: float,
    ) -> None:
        """One tick's metrics: its work and lateness (s), the tick clock's overrun count,
        the line's ``(bytes, seconds)``, the mode, the queue and every peer's age at
        loop time ``now``."""
        metrics, ctl = self.metrics, self.controller
        metrics.observe_tick(compute_s, jitter_s)
        metrics.sync_overruns(overruns)
        metrics.set_mode(str(ctl.mode))
        metrics.serial(usage[0], usage[1], ctl.period_s)
        metrics.set_queue_depth(len(ctl.queue))
        self._line_metrics.sync(self.courier.stats.waypoints_waited, ctl.stats)
        if self.bridge is not None:
            metrics.sync_admission_busy(self.bridge.refused_busy)
        for robot, peer in ctl.peers.peers.items():
            if peer.received is not None:
                metrics.peer_state(robot, now - peer.received)

    def peer_received(self, robot: str, received: float, wall_now: float) -> None:
        """A peer's state sample came at loop time ``received``: if the peer table took
        it, its latency, Unix time ``wall_now`` minus the state's stamp (s)."""
        peer = self.controller.peers.peers.get(robot)
        if peer is None or peer.received != received or peer.state is None:
            return
        self.metrics.peer_state(robot, 0.0, wall_now - peer.state.stamp)


def _loop_time() -> float:
    return asyncio.get_running_loop().time()


_LINE_COUNTERS: weakref.WeakKeyDictionary[ServiceMetrics, tuple[Counter, Counter, Counter]] = (
    weakref.WeakKeyDictionary()
)


class _LineMetrics:
    """The line's lateness as counters in the service's registry: waypoints that
    waited for the line, ticks that held because the line had one queued, waypoints
    handed to the line and never sent."""

    def __init__(self, metrics: ServiceMetrics) -> None:
        counters = _LINE_COUNTERS.get(metrics)
        if counters is None:  # one set per registry (a second executor shares it)
            r = metrics.registry
            counters = _LINE_COUNTERS[metrics] = (
                Counter(
                    "spp_line_waypoints_waited", "Waypoints that found the line busy.", registry=r
                ),
                Counter(
                    "spp_line_ticks_held",
                    "Ticks that planned nothing: the line was full.",
                    registry=r,
                ),
                Counter(
                    "spp_line_waypoints_unsent",
                    "Waypoints handed to the line, never sent.",
                    registry=r,
                ),
            )
        self._waited, self._held, self._unsent = counters
        self._seen = (0, 0, 0)

    def sync(self, waited: int, stats: ControllerStats) -> None:
        now = (waited, stats.line_holds, stats.waypoints_unsent)
        for counter, before, after in zip(
            (self._waited, self._held, self._unsent), self._seen, now, strict=True
        ):
            if after > before:
                counter.inc(after - before)
        self._seen = now


def _log_late_failure(future: asyncio.Future[Any]) -> None:
    """A journal call submitted while the service stopped: log its failure (no one
    waits for it any more)."""
    if not future.cancelled() and future.exception() is not None:
        log.error("journal.failed_at_shutdown", error=str(future.exception()))


def _is_busy(payload: bytes) -> bool:
    """True for an error reply whose code is ``busy``."""
    try:
        return msg.decode(msg.ErrorReply, payload).error == str(msg.ErrorCode.BUSY)
    except msg.MessageError:  # an error payload of another shape is not a busy one
        return False


def fault_actions(
    ctl: RobotController,
    now: float,
    exc: ArmFaultError,
    in_abort: bool = False,
    generation: int | None = None,
) -> list[act.Action]:
    return ctl.driver_fault(
        now,
        str(exc),
        kind=exc.kind,
        latched=exc.latched,
        needs_home=exc.needs_home,
        in_abort=in_abort,
        generation=generation,
    )


def _read(arm: Arm) -> Awaitable[Reading]:
    return arm.read()


def _mover(q: Array, duration_s: float) -> Callable[[Arm], Awaitable[tuple[Reading | None]]]:
    async def move(arm: Arm) -> tuple[Reading | None]:
        return (await arm.move(q, duration_s),)  # None alone would mean abandoned

    return move


def _gripper(closes: bool) -> Callable[[Arm], Awaitable[bool]]:
    async def grip(arm: Arm) -> bool:
        await arm.grip(closes)
        return True  # None would mean abandoned

    return grip
