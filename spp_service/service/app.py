"""``spp service``: one robot's live process, the asyncio shell (docs/design.md §8, §9).

Every decision is the robot controller's
(:class:`~spp_service.service.controller.RobotController`, no I/O); this shell
feeds it events and carries out the actions it returns
(:mod:`spp_service.service.actions`) through an
:class:`~spp_service.service.executor.Executor`. What Zenoh delivers becomes
controller events in :mod:`spp_service.service.inbound`; the metrics endpoint
and the start-up question to the peers are :mod:`spp_service.service.startup`;
what systemd sees is :mod:`spp_service.service.supervision`.

One lifecycle (:meth:`Service.run`): an :class:`contextlib.AsyncExitStack`
opens the journal (on its own thread, the only one that touches SQLite), the
arm and Zenoh in that order, and a :class:`asyncio.TaskGroup` nested in it
runs the tasks ``tick`` (absolute deadlines; the state goes out first, the
line actions are handed to ``line``, whose outcome the tick waits for),
``line`` (the courier, the task that carries the tick's line actions,
:mod:`spp_service.service.courier`), ``driver`` (reconnects after a link fault, with backoff),
``notify`` (systemd READY/STATUS) and ``stopper`` (ends the group on
:meth:`Service.request_stop`). Whatever ends the group, the stack unwinds in
one order: the arm stopped, the liveliness token withdrawn, Zenoh closed, the
serial port closed, the journal closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable

import structlog

from spp_service.errors import ServiceError, SppError
from spp_service.metrics import MetricsServer, ServiceMetrics
from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service.arm import Arm, ArmFaultError
from spp_service.service.arm_link import ArmLink
from spp_service.service.config import ServiceConfig
from spp_service.service.controller import RobotController
from spp_service.service.courier import LineStats
from spp_service.service.executor import LINE_ACTIONS, Executor
from spp_service.service.inbound import bridge_handlers
from spp_service.service.journal import Journal, JournalThread
from spp_service.service.motion import StrategyLookup
from spp_service.service.sdnotify import Notifier
from spp_service.service.startup import open_metrics, sync_estop_with_peers
from spp_service.service.supervision import EXTEND_S, Watchdog, extending, report_status
from spp_service.service.tick import TickClock
from spp_service.service.zenoh_bridge import ZenohBridge
from spp_service.wire import messages as msg

log = structlog.get_logger(__name__)

__all__ = ["EXTEND_S", "Service"]


class _ShutdownError(Exception):
    """Raised by the stopper task on a stop request: ends the TaskGroup."""


class Service:
    """The live service of one robot: ``arm_factory`` makes the arm driver, ``lookup``
    picks strategies. Call :meth:`run`; :meth:`request_stop` ends it cleanly."""

    def __init__(
        self,
        config: ServiceConfig,
        cell: Cell,
        lookup: StrategyLookup,
        arm_factory: Callable[[], Arm],
        step_params: StepParams,
        *,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.robot = config.robot
        self.period_s = config.tick.period_s
        self._wall = wall
        self.controller = RobotController(
            cell,
            self.robot,
            step_params,
            lookup,
            period_s=self.period_s,
            stale_after_s=config.tick.stale_after_ticks * self.period_s,
            wall=wall,
        )
        self._link = ArmLink(arm_factory)
        self.metrics = ServiceMetrics(self.robot, config.cell.name)
        self.metrics_server: MetricsServer | None = None
        self._run = Executor(self.controller, self._link, self.metrics)
        self._stop = asyncio.Event()
        self._clock: TickClock | None = None
        self._notifier = Notifier()
        self._serial_last: tuple[int, float] = (0, 0.0)
        self.ready = asyncio.Event()

    # --- public -----------------------------------------------------------------------

    def request_stop(self) -> None:
        """Begin a clean shutdown (safe to call more than once, from the loop)."""
        self._stop.set()
        self.controller.stop()

    @property
    def mode(self) -> msg.Mode:
        return self.controller.mode

    @property
    def last_state(self) -> msg.RobotState | None:
        return self.controller.last_state

    @property
    def fault(self) -> str | None:
        return self.controller.fault

    @property
    def largest_step_rad(self) -> float:
        return self.controller.waypoints.largest_step

    @property
    def _journal(self) -> Journal | None:
        """The open journal (tests reach it to fill the disk)."""
        return self._run.journal

    @property
    def tick_stats(self) -> msg.TickStats | None:
        if self._clock is None:
            return None
        bytes_, seconds = self._serial_last
        return self._clock.stats().model_copy(
            update={"serial_bytes_last": bytes_, "serial_s_last": seconds}
        )

    @property
    def line_stats(self) -> LineStats:
        """The line's lateness (the courier's counts; ticks held: ``controller.stats``)."""
        return self._run.courier.stats

    async def run(self) -> None:
        """Run until :meth:`request_stop`; raises ServiceError when startup fails."""
        try:
            async with contextlib.AsyncExitStack() as stack:
                await self._open(stack)
                if self._stop.is_set():
                    return
                try:
                    async with asyncio.TaskGroup() as tg:
                        self._run.start(tg)
                        tg.create_task(self._tick_task(), name="tick")
                        tg.create_task(self._run.courier_forever(), name="line")
                        tg.create_task(self._run.reconnect_forever(), name="driver")
                        tg.create_task(self._notify_task(), name="notify")
                        tg.create_task(self._stopper_task(), name="stopper")
                except* _ShutdownError:
                    pass
                finally:
                    self._run.tasks = None
        except* SppError as group:
            errors = group.exceptions
            if len(errors) == 1:
                raise errors[0] from None
            raise ServiceError("; ".join(str(e) for e in errors)) from group

    # --- lifecycle --------------------------------------------------------------------

    async def _open(self, stack: contextlib.AsyncExitStack) -> None:
        thread = self._run.thread = JournalThread()
        stack.callback(thread.close)
        journal = self._run.journal = await thread.run(Journal, self.config.state_path())
        stack.push_async_callback(self._close_journal, journal, thread)
        stack.enter_context(self._notifier)
        self.metrics_server = open_metrics(
            stack, self.metrics, self.config.metrics.port, self._metrics_closed
        )
        estop, fault, home, unfinished = await thread.run(journal.restored)
        ctl = self.controller
        ctl.restore(estop=estop, fault=fault, needs_home=home, unfinished=unfinished)
        if self._stop.is_set():
            return
        stack.push_async_callback(self._close_port)
        servo_on, home_now = ctl.start_arm(self.config.serial.home_on_start)
        what = "homing the arm" if home_now else "connecting the arm driver"
        try:
            async with extending(self._notifier, what):
                opened = await self._link.connect(servo_on=servo_on, home=home_now)
        except ArmFaultError as exc:
            log.error("driver.start_failed", port=self.config.serial.port, error=str(exc))
            raise ServiceError(f"cannot start: arm driver: {exc}") from exc
        loop = asyncio.get_running_loop()
        self._run.do(ctl.started(loop.time(), opened, int(self._wall() / self.period_s)))
        log.info("driver.open", port=self.config.serial.port, q=ctl.q.round(4).tolist())
        if self._stop.is_set():
            return
        handlers = bridge_handlers(ctl, self._run, self._wall, lambda: self.tick_stats)
        peers = ctl.planner.neighbours  # a non-neighbour's states are never delivered
        bridge = ZenohBridge(
            self.config.zenoh, self.config.cell.name, self.robot, handlers, peers=peers
        )
        stack.push_async_callback(self._close_zenoh, bridge)
        await bridge.open()
        self._run.bridge = bridge
        stack.push_async_callback(self._stop_arm_for_shutdown)
        await sync_estop_with_peers(bridge, ctl, self._run.do, self._stop.is_set)

    def _metrics_closed(self) -> None:
        self.metrics_server = None

    async def _stopper_task(self) -> None:
        await self._stop.wait()
        log.info("service.stopping")
        self._notifier.stopping("stopping")
        raise _ShutdownError

    async def _stop_arm_for_shutdown(self) -> None:
        """Step 1 of the shutdown: abort motion (the tick is over, nothing else moves)."""
        self._run.do(self.controller.shutdown())
        await self._link.stop()
        log.info("service.arm_stopped")

    async def _close_zenoh(self, bridge: ZenohBridge) -> None:
        """Steps 2 and 3: the liveliness token first (peers see us gone), then Zenoh."""
        self._run.bridge = None
        bridge.withdraw_token()
        await bridge.close()

    async def _close_port(self) -> None:
        await self._link.close()
        log.info("driver.closed")

    async def _close_journal(self, journal: Journal, thread: JournalThread) -> None:
        self._run.journal = None
        await thread.run(journal.close)

    # --- the tick ---------------------------------------------------------------------

    async def _tick_task(self) -> None:
        clock = self._clock = TickClock(self.period_s)
        watchdog = Watchdog(self._notifier)
        loop = asyncio.get_running_loop()
        try:
            while True:
                deadline = await clock.wait()
                woke = loop.time()
                started = time.perf_counter()
                line_busy = self._run.courier.occupied  # idle: the tick waited for it
                actions = self.controller.tick(woke, deadline, line_busy=line_busy)
                self._run.do([a for a in actions if not isinstance(a, LINE_ACTIONS)])
                self._run.submit_line([a for a in actions if isinstance(a, LINE_ACTIONS)])
                compute_s = max(0.0, time.perf_counter() - started)
                clock.record_compute(compute_s)
                # the next tick decides once the line's outcome is known: a target is
                # never planned while the previous one, or a reading, is on the line
                await self._run.courier.idle()
                self._serial_last = self._link.take_usage()
                self._run.tick_done(
                    compute_s, woke - deadline, clock.overruns, self._serial_last, loop.time()
                )
                watchdog.alive(loop.time())
        finally:
            self._link.abandon()

    async def _notify_task(self) -> None:
        self.ready.set()
        bridge = self._run.bridge
        zid = bridge.zid if bridge else None
        log.info("service.ready", robot=self.robot, cell=self.config.cell.name, zid=zid)
        await report_status(self._notifier, self.controller.status_line)
