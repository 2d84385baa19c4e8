"""The executor while the service's task group shuts down: nothing new starts, and a
journal write asked for then is still made (the journal thread runs it before it closes).

The real :class:`~spp_service.service.executor.Executor` with a real journal on its
own thread; the group is ended by a task that fails, as a stop request ends it.
Nothing here sleeps or opens a port.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service import actions as act
from spp_service.service.arm import Arm
from spp_service.service.arm_link import ArmLink
from spp_service.service.controller import RobotController
from spp_service.service.executor import Executor
from spp_service.service.journal import Journal, JournalThread
from spp_service.service.motion import StrategyLookup

Parts = tuple[Cell, StrategyLookup, StepParams]


class _StopError(Exception):
    """Ends the task group, as the service's stopper does."""


def _no_arm() -> Arm:
    raise AssertionError("no arm is opened here")


async def test_a_journal_write_asked_for_while_the_group_stops_still_lands(
    parts: Parts, tmp_path: Path
) -> None:
    cell, lookup, params = parts
    ctl = RobotController(
        cell, "r1", params, lookup, period_s=0.2, stale_after_s=2.0, wall=lambda: 1.8e9
    )
    thread = JournalThread()
    journal = await thread.run(Journal, tmp_path / "state")
    executor = Executor(ctl, ArmLink(_no_arm))
    executor.journal, executor.thread = journal, thread
    late: list[bool] = []

    async def stopper() -> None:
        raise _StopError

    async def last_callbacks() -> None:
        try:
            await asyncio.Event().wait()
        finally:  # cancelled by the failing stopper: the group is shutting down now
            write = act.JournalCall(1, "set_flag", ("estop", "engaged while stopping"))
            executor.do([write, act.Reconnect(2, servo_on=True, home=False, for_reset=True)])
            late.append(True)

    try:
        with pytest.raises(ExceptionGroup) as group:
            async with asyncio.TaskGroup() as tg:
                executor.start(tg)
                tg.create_task(last_callbacks(), name="callbacks")
                await asyncio.sleep(0)  # let it start waiting
                tg.create_task(stopper(), name="stopper")
        assert group.group_contains(_StopError) and len(group.value.exceptions) == 1
        assert late == [True]  # carried out without a RuntimeError from the group
        estop, _, _, _ = await thread.run(journal.restored)
        assert estop == "engaged while stopping"
    finally:
        await thread.run(journal.close)
        thread.close()
