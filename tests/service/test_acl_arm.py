"""The service's ACL arm: the cell's joint convention, restarts, owed aborts, bounded reconnects."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sim_backend import SimConfig, SimController
from spp_service.model.robot import convert_angles
from spp_service.service.acl_arm import AclArm, driver_config
from spp_service.service.arm import ArmFaultError, Opened, Reading, WaypointSkippedError
from spp_service.service.arm_link import ArmLink
from spp_service.service.config import SerialConfig


@pytest.mark.parametrize("angles", ["relative", "absolute"])
def test_counts_follow_the_cells_joint_convention(angles: str) -> None:
    config = driver_config(SerialConfig(port="loop://"), 0.2, angles)  # type: ignore[arg-type]
    q_model = (0.3, 0.8, -1.2, -0.4, 0.1)
    # the encoders count relative joint angles whatever the model's convention
    q_encoder = tuple(float(x) for x in convert_angles(q_model, angles, "relative"))  # type: ignore[arg-type]
    relative = driver_config(SerialConfig(port="loop://"), 0.2, "relative")
    assert config.calibration.to_counts(q_model) == relative.calibration.to_counts(q_encoder)
    assert config.calibration.to_radians(config.calibration.to_counts(q_model)) == pytest.approx(
        q_model, abs=1e-3
    )


# --- the arm edge: restarts, owed aborts, bounded reconnects --------------------------------


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[SimController]:
    with SimController(SimConfig(homing_s=0.05), link=tmp_path / "arm", powered=False) as s:
        yield s


def _arm(sim: SimController) -> AclArm:
    return AclArm(SerialConfig(port=sim.port, baud=9600, timeout_s=1.0), 0.2)


async def test_a_controller_switched_on_at_connect_needs_home_whatever_the_servo(
    sim: SimController,
) -> None:
    arm = _arm(sim)
    opening = asyncio.create_task(arm.open(servo_on=True, home=False), name="test-open")
    await asyncio.sleep(0.05)  # the port is open: its banner will be seen
    sim.power_cycle()
    opened = await opening
    try:
        assert opened.restarted and opened.needs_home and "banner" in opened.evidence
        assert sim.state()["servo"] is True  # servo on as asked: still no motion
        with pytest.raises(ArmFaultError) as refused:
            await arm.move(np.zeros(5), 0.2)
        assert refused.value.kind == "controller_restarted"
        assert refused.value.latched and refused.value.needs_home
        assert not sim.move_log()
    finally:
        await arm.close()
    home = _arm(sim)  # an operator's reset with home: a new arm, homed, moves
    try:
        opened = await home.open(servo_on=True, home=True)
        assert not opened.needs_home
        await home.move(np.full(5, 0.05), 0.2)
    finally:
        await home.close()


async def test_an_abort_in_a_reconnect_gap_goes_out_when_the_line_is_back(
    sim: SimController,
) -> None:
    sim.power_cycle()
    assert sim.wait_for(lambda s: s.idle, 5.0)
    link = ArmLink(lambda: _arm(sim))
    await link.connect(servo_on=True, home=True)
    await link.close()  # the gap: no arm at all
    sim.unplug()
    stopped: list[Reading] = []
    failed: list[ArmFaultError] = []
    async with asyncio.TaskGroup() as tasks:
        link.abort_soon(tasks, "test", stopped.append, failed.append)
        assert link.aborting
        await asyncio.sleep(0.1)  # nothing can be written yet
        before = len(sim.command_log())
        sim.replug()
    try:
        assert stopped and not failed
        assert [c for _, c in sim.command_log()][before] == "A"  # the first thing heard
        assert link.connected and not link.aborting
    finally:
        await link.close()


async def test_an_abort_to_an_arm_whose_line_just_failed_goes_out_when_the_line_is_back(
    sim: SimController,
) -> None:
    sim.power_cycle()
    assert sim.wait_for(lambda s: s.idle, 5.0)
    link = ArmLink(lambda: _arm(sim))
    await link.connect(servo_on=True, home=True)
    sim.unplug()  # the line fails; the service has not tried to reconnect yet
    with pytest.raises(ArmFaultError):
        await link.exchange(lambda arm: arm.read())
    assert link.connected  # the dead arm is still the link's arm
    stopped: list[Reading] = []
    failed: list[ArmFaultError] = []
    failing = asyncio.Event()

    def on_failed(exc: ArmFaultError) -> None:
        failed.append(exc)
        failing.set()

    async with asyncio.TaskGroup() as tasks:
        link.abort_soon(tasks, "test", stopped.append, on_failed)
        async with asyncio.timeout(10):
            await failing.wait()  # the dead arm's abort fails at once
        assert [f.kind for f in failed] == ["link_lost"]
        assert link.aborting  # owed: a courier waits for the line
        before = len(sim.command_log())
        sim.replug()
    try:
        assert stopped  # where the arm stopped, read on the new line
        assert [c for _, c in sim.command_log()][before] == "A"  # the first thing heard
        assert link.connected and not link.aborting
    finally:
        await link.close()


async def test_a_move_of_unknown_fate_is_reported_skipped_by_the_next_move(
    sim: SimController,
) -> None:
    sim.power_cycle()
    assert sim.wait_for(lambda s: s.idle, 5.0)
    arm = _arm(sim)
    await arm.open(servo_on=True, home=True)
    try:
        await arm.move(np.zeros(5), 0.2)  # slot 1 holds zeros now: the next sends only MOVE
        for _ in range(3):
            await arm.move(np.zeros(5), 0.2)
        await arm.read()  # after the last streamed tick's MOVE
        await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
        moves = len(sim.move_log())
        sim.garble_next(b"Done.", b"?!?!?")
        await arm.move(np.zeros(5), 0.2)
        with pytest.raises(WaypointSkippedError):
            await arm.move(np.full(5, 0.01), 0.2)
        assert len(sim.move_log()) == moves + 1  # nothing of the skipped call went out
        await arm.move(np.zeros(5), 0.2)  # no fault: the next goes out
    finally:
        await arm.close()


class _FailingArm:
    """An arm whose line opens and then fails every exchange (a line that garbles)."""

    async def open(self, servo_on: bool, home: bool) -> Opened:
        return Opened(Reading(np.zeros(5), 0.0))

    async def close(self) -> None:
        return None

    async def read(self) -> Reading:
        raise ArmFaultError("garbled reply", "no_answer")

    async def move(self, q: np.ndarray, duration_s: float) -> Reading | None:
        raise ArmFaultError("garbled reply", "no_answer")

    async def grip(self, closed: bool) -> None:
        return None

    async def stop(self) -> None:
        return None

    def take_usage(self) -> tuple[int, float]:
        return 0, 0.0


async def test_reconnects_are_bounded_and_only_a_reset_tries_again() -> None:
    link = ArmLink(_FailingArm, max_failures=3, backoff_initial_s=0.001, backoff_max_s=0.002)
    await link.connect(servo_on=True, home=False)
    seen: list[ArmFaultError] = []
    for _ in range(5):
        try:
            await link.exchange(lambda arm: arm.read())
        except ArmFaultError as exc:
            seen.append(exc)
        if link.exhausted:
            break
        await link.connect(servo_on=False, home=False)  # the service's reconnect
    assert link.exhausted and seen[-1].kind == "line_unusable" and seen[-1].latched
    assert not seen[0].latched  # the first ones clear by themselves
    with pytest.raises(ArmFaultError) as refused:
        await link.connect(servo_on=False, home=False)
    assert refused.value.kind == "line_unusable" and refused.value.latched
    await link.connect(servo_on=True, home=False)  # an operator's reset tries again
    assert not link.exhausted
    await link.close()
