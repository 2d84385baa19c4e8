"""The line's courier: the tick hands its line actions over and never waits on the line.

The courier alone with an in-memory ``carry``, then the real
:class:`~spp_service.service.executor.Executor` and
:class:`~spp_service.service.arm_link.ArmLink` over an arm whose waypoint
call stays on the line until the test lets it go (a line slower than the
tick), with the real controller. Nothing here sleeps or opens a port: the
tasks are stepped with ``asyncio.sleep(0)`` until what is awaited happened.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service import actions as act
from spp_service.service.arm import ArmFaultError, Opened, Reading
from spp_service.service.arm_link import ArmLink
from spp_service.service.controller import RobotController
from spp_service.service.courier import LineAction, LineCourier
from spp_service.service.executor import LINE_ACTIONS, Executor
from spp_service.service.motion import StrategyLookup
from spp_service.service.safety import Condition

Parts = tuple[Cell, StrategyLookup, StepParams]
PERIOD_S = 0.2


async def _until(done: Callable[[], bool], steps: int = 10_000) -> None:
    for _ in range(steps):
        if done():
            return
        await asyncio.sleep(0)
    raise AssertionError("not reached")


# --- the courier alone ------------------------------------------------------------------


def _waypoint(x: float, epoch: int = 0) -> act.SendWaypoint:
    return act.SendWaypoint(np.full(5, x), PERIOD_S, epoch)


async def test_one_action_waits_and_a_waypoint_in_the_slot_is_never_replaced() -> None:
    gate = asyncio.Event()
    carried: list[LineAction] = []
    dropped: list[tuple[LineAction, str]] = []

    async def carry(action: LineAction) -> None:
        carried.append(action)
        await gate.wait()
        gate.clear()

    courier = LineCourier(carry, lambda a, why: dropped.append((a, why)), lambda: 0.0)
    task = asyncio.create_task(courier.run())
    first, second, third = _waypoint(0.1), _waypoint(0.2), _waypoint(0.3)
    courier.submit(first)
    await _until(lambda: courier.busy)
    courier.submit(act.ReadArm(act.Purpose.TRACK))  # waits in the slot
    courier.submit(second)  # a reading in the slot gives way
    assert [a for a, _ in dropped] == [act.ReadArm(act.Purpose.TRACK)]
    courier.submit(third)  # planned from ``second``: never sent in its place
    assert courier.waiting is second and dropped[-1][0] is third
    assert courier.stats.waited == 2 and courier.stats.waypoints_waited == 1
    gate.set()
    await _until(lambda: len(carried) == 2)
    assert carried == [first, second]
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert courier.stats.dropped == 2


async def test_the_slot_is_dropped_when_the_courier_stops() -> None:
    dropped: list[LineAction] = []

    async def carry(action: LineAction) -> None:
        await asyncio.Event().wait()

    courier = LineCourier(carry, lambda a, why: dropped.append(a), lambda: 0.0)
    task = asyncio.create_task(courier.run())
    courier.submit(_waypoint(0.1))
    await _until(lambda: courier.busy)
    waiting = _waypoint(0.2)
    courier.submit(waiting)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert dropped == [waiting]


# --- the executor, the link and the controller over a slow arm ----------------------------


@dataclass
class SlowArm:
    """An arm whose waypoint call stays on the line until ``release`` is set."""

    q: np.ndarray
    release: asyncio.Event = field(default_factory=asyncio.Event)
    moves: list[np.ndarray] = field(default_factory=list)
    moving: bool = False
    stops: int = 0
    stopped_while_moving: bool = False

    def _reading(self) -> Reading:
        return Reading(self.q.copy(), asyncio.get_running_loop().time())

    async def open(self, servo_on: bool, home: bool) -> Opened:
        return Opened(self._reading())

    async def close(self) -> None:
        pass

    async def read(self) -> Reading:
        return self._reading()

    async def move(self, q: np.ndarray, duration_s: float) -> Reading | None:
        self.moves.append(np.asarray(q).copy())
        self.moving = True
        try:
            await self.release.wait()
        finally:
            self.moving = False
        self.q = np.asarray(q).copy()
        return None

    async def grip(self, closed: bool) -> None:
        pass

    async def stop(self) -> None:
        self.stops += 1
        self.stopped_while_moving |= self.moving

    def take_usage(self) -> tuple[int, float]:
        return 0, 0.0


async def test_the_tick_goes_on_while_the_line_is_busy_and_the_estop_does_not_wait(
    parts: Parts,
) -> None:
    cell, lookup, params = parts
    loop = asyncio.get_running_loop()
    ctl = RobotController(
        cell, "r1", params, lookup, period_s=PERIOD_S, stale_after_s=2.0, wall=lambda: 1.8e9
    )
    arm = SlowArm(np.asarray(cell.spot("r1", "L1"), dtype=np.float64).copy())
    link = ArmLink(lambda: arm)
    run = Executor(ctl, link)
    ctl.restore(estop=None, fault=None, needs_home=False, unfinished=[])
    ctl.start_arm(False)
    run.do(ctl.started(loop.time(), await link.connect(servo_on=False, home=False), 1))

    def tick() -> list[act.Action]:
        """The service's tick: decide, carry out what needs no line, hand the rest over."""
        actions = ctl.tick(loop.time(), loop.time(), line_busy=run.courier.occupied)
        run.do([a for a in actions if not isinstance(a, LINE_ACTIONS)])
        run.submit_line([a for a in actions if isinstance(a, LINE_ACTIONS)])
        return actions

    async with asyncio.TaskGroup() as tg:
        run.start(tg)
        courier = tg.create_task(run.courier_forever())
        tick()  # the second reading confirms where the arm stands
        await _until(lambda: ctl.condition is Condition.READY and not run.courier.busy)
        here = arm.q.copy()
        step = ctl.waypoints.delta_rad / 2
        first = act.SendWaypoint(here + step / 3, PERIOD_S, ctl.epoch)
        second = act.SendWaypoint(here + 2 * step / 3, PERIOD_S, ctl.epoch)
        run.submit_line([first])
        await _until(lambda: arm.moving)
        run.submit_line([second])  # waits: the line is busy with the first
        for _ in range(3):  # ticks go on while the first waypoint is on the line
            assert not [a for a in tick() if isinstance(a, LINE_ACTIONS)]  # nothing handed over
        assert arm.moving and len(arm.moves) == 1 and run.courier.waiting is second
        assert run.courier.stats.waypoints_waited == 1
        engage = json.dumps({"engage": True, "reason": "test"}).encode()
        run.do(ctl.estop(engage, "op"))  # the e-stop does not wait for the line
        await _until(lambda: arm.stops == 1)
        # the first waypoint's call never ended on its own: the stop did not wait for it
        assert not arm.release.is_set()
        await _until(lambda: not run.courier.busy and run.courier.waiting is None)
        assert len(arm.moves) == 1  # the queued waypoint never went out after the stop
        # both unsent: the second never went out, the first was abandoned for the abort
        assert ctl.stats.waypoints_unsent == 2
        run.tick_done(0.001, 0.0, 0, (0, 0.0), loop.time())  # the line's counts, exposed
        exposed = run.metrics.exposition().decode()
        assert "spp_line_waypoints_waited_total 1.0" in exposed
        assert f"spp_line_waypoints_unsent_total {float(ctl.stats.waypoints_unsent)}" in exposed
        courier.cancel()


class _ReadFailsAfterStop(SlowArm):
    """Its abort goes through; the reading after it fails with ``fault``."""

    fault: ArmFaultError | None = None

    async def read(self) -> Reading:
        if self.fault is not None and self.stops:
            raise self.fault
        return self._reading()


@pytest.mark.parametrize(
    ("fault", "reported"),
    [
        (ArmFaultError("read joints: garbled reply"), "stopped"),
        (ArmFaultError("read joints: the port failed", "link_lost"), "failed"),
        (ArmFaultError("read joints: garbled", "garbled", latched=True), "failed"),
    ],
)
async def test_a_reading_that_fails_after_a_confirmed_abort_is_no_line_fault(
    fault: ArmFaultError, reported: str
) -> None:
    arm = _ReadFailsAfterStop(np.zeros(5))
    arm.fault = fault
    link = ArmLink(lambda: arm)
    await link.connect(servo_on=False, home=False)
    outcome: list[tuple[str, object]] = []
    async with asyncio.TaskGroup() as tg:
        link.abort_soon(
            tg,
            "test",
            lambda reading: outcome.append(("stopped", reading)),
            lambda exc: outcome.append(("failed", exc)),
        )
    assert outcome[0][0] == reported  # (a lost line then owes the abort to a new arm)
    if reported == "stopped":
        assert outcome == [("stopped", None)]  # where it stands: confirmed by readings
    assert not link.aborting
