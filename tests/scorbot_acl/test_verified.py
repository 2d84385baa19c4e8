"""What the controller stored is checked before it is used; restarts are seen; the stop is owed.

| fault                                            | the driver                                    |
|--------------------------------------------------|-----------------------------------------------|
| a SETPV digit garbled on the way to the arm      | the read-back shows it: sent again, then MOVE |
| a SETPV's point name garbled (NOT DEFINED)       | not a restart: the read-back decides          |
| the MOVE's ``Done.`` garbled by one character    | the MOVE was taken: the call succeeds         |
| the MOVE's reply unreadable                      | a gap: the next waypoint call sends nothing   |
| a slot that cannot be verified                   | no MOVE, and the next call sends nothing      |
| the banner seen while connecting                 | not homed: no motion before ``home()``        |
| a restart whose banner is lost                   | the points are gone: restart latched, no MOVE |
| an abort while the cable is out                  | owed: the first bytes on the new link         |
| a fault                                          | an ``A`` before the next command              |
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest
from scorbot_acl import AclError, ArmFaulted, DriverConfig, ScorbotDriver, WaypointGap

from sim_backend import SimConfig, SimController

FillRing = Callable[[ScorbotDriver, SimController, float], Awaitable[None]]

Q = [math.radians(v) for v in (10.0, 20.0, -15.0, 5.0, 30.0)]


def _commands(sim: SimController) -> list[str]:
    return [c for _, c in sim.command_log()]


async def test_a_garbled_setpv_digit_is_read_back_and_sent_again(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    counts = arm.calibration.to_counts(Q)
    sent = f"SETPV W[11] 3 {counts[2]}".encode()
    wrong = sent[:-1] + (b"1" if sent[-1:] != b"1" else b"2")
    sim.garble_next_input(sent, wrong)
    await arm.send_waypoint(Q, 0.2)
    await arm.settle()
    assert sim.faults.pending_one_shots == 0, "the fault was not applied"
    assert arm.stats.resent_axes == 1 and arm.stats.unverified == 0
    assert [target for _, target in sim.move_log()] == [counts]
    assert sim.state()["points"]["W"][10] == list(counts)
    assert arm.fault is None


async def test_a_garbled_point_name_is_no_restart(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    await arm.send_waypoint([0.0] * 5, 0.2)  # slot 1 filled and shown full
    await arm.settle()
    for _ in range(3):
        await arm.send_waypoint([0.0] * 5, 0.2)
    await arm.settle()
    counts = arm.calibration.to_counts(Q)
    sim.garble_next_input(b"SETPV W[11] 1", b"SETPV Q[11] 1")  # *** POSITION NOT DEFINED
    await arm.send_waypoint(Q, 0.2)
    await arm.settle()
    assert sim.faults.pending_one_shots == 0
    assert arm.fault is None and arm.homed is not False
    assert sim.move_log()[-1][1] == counts


async def test_a_garbled_move_acknowledgement_does_not_fail_the_call(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.send_waypoint(Q, 0.2)
    await arm.settle()
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    moves = len(sim.move_log())
    sim.garble_next(b"Done.", b"Dxne.")  # the MOVE's answer: the slot is verified already
    await arm.send_waypoint(Q, 0.2)  # slot 2: SETPVs, read-back, MOVE
    await arm.settle()
    assert arm.fault is None
    assert len(sim.move_log()) == moves + 1
    assert arm.stats.garbled >= 1
    assert arm.stats.unconfirmed_moves == 0 and arm.stats.gaps == 0
    await arm.send_waypoint(Q, 0.2)  # no gap: the next waypoint goes out
    await arm.settle()
    assert len(sim.move_log()) == moves + 2


async def test_a_move_whose_reply_is_unreadable_leaves_a_gap_the_next_call_reports(
    arm: ScorbotDriver, sim: SimController, fill_ring: FillRing
) -> None:
    await arm.servo(True)
    await fill_ring(arm, sim, 0.0)
    moves = len(sim.move_log())
    sim.garble_next(b"Done.", b"#####")  # the MOVE's answer (the ring holds the point)
    await arm.send_waypoint([0.0] * 5, 0.2)
    await arm.settle()
    assert len(sim.move_log()) == moves + 1 and arm.stats.unconfirmed_moves == 1
    with pytest.raises(WaypointGap):
        await arm.send_waypoint([0.01] * 5, 0.2)
    assert len(sim.move_log()) == moves + 1, "a MOVE followed a MOVE of unknown fate"
    assert arm.fault is None and arm.stats.gaps == 1
    await arm.send_waypoint([0.0] * 5, 0.2)  # reported once: the caller re-planned
    await arm.settle()
    assert len(sim.move_log()) == moves + 2


@pytest.mark.parametrize("pipeline", [True, False])
async def test_a_waypoint_whose_slot_cannot_be_verified_stops_the_stream(
    sim: SimController, config: DriverConfig, pipeline: bool
) -> None:
    tight = config.model_copy(update={"verify_attempts": 1, "pipeline": pipeline})
    async with ScorbotDriver(sim.port, config=tight) as arm:
        await arm.connect()
        await arm.servo(True)
        counts = arm.calibration.to_counts(Q)
        sent = f"SETPV W[11] 3 {counts[2]}".encode()
        sim.garble_next_input(sent, sent[:-1] + (b"1" if sent[-1:] != b"1" else b"2"))
        if pipeline:  # the tail finds it after the call returned: the next call says so
            await arm.send_waypoint(Q, 0.2)
            await arm.settle()
        with pytest.raises(WaypointGap):
            await arm.send_waypoint(Q, 0.2)
        assert sim.faults.pending_one_shots == 0, "the fault was not applied"
        assert sim.move_log() == [] and arm.stats.unverified == 1
        assert arm.fault is None
        await arm.send_waypoint(Q, 0.2)
        await arm.settle()
        assert [target for _, target in sim.move_log()] == [counts]


async def test_an_abort_clears_a_gap(
    arm: ScorbotDriver, sim: SimController, fill_ring: FillRing
) -> None:
    await arm.servo(True)
    await fill_ring(arm, sim, 0.0)
    moves = len(sim.move_log())
    sim.garble_next(b"Done.", b"#####")
    await arm.send_waypoint([0.0] * 5, 0.2)
    await arm.settle()
    await arm.abort()  # the queue is dropped: the caller reads where the arm stopped
    await arm.send_waypoint([0.0] * 5, 0.2)
    await arm.settle()
    assert len(sim.move_log()) == moves + 2 and arm.stats.gaps == 0


async def test_the_banner_seen_while_connecting_means_not_homed(
    tmp_path: Path, config: DriverConfig
) -> None:
    with SimController(SimConfig(homing_s=0.05), link=tmp_path / "r", powered=False) as sim:
        async with ScorbotDriver(sim.port, config=config) as arm:
            connect = asyncio.create_task(arm.connect(), name="test-connect")
            await asyncio.sleep(0.05)  # the port is open: the banner will be seen
            sim.power_cycle()
            await connect
            assert arm.banner_seen and arm.homed is False and arm.needs_home
            assert arm.fault is None  # nothing latched: servo on and HOME may follow
            await arm.servo(True)  # the servo is on, and still no motion
            with pytest.raises(ArmFaulted) as refused:
                await arm.send_waypoint(Q, 0.2)
            assert refused.value.fault.kind == "controller_restarted"
            assert not sim.move_log()
            await arm.home()
            await arm.send_waypoint(Q, 0.2)
            await arm.settle()
            assert [t for _, t in sim.move_log()][-1] == arm.calibration.to_counts(Q)


async def test_a_restart_whose_banner_is_lost_is_seen_by_the_lost_points(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    for _ in range(arm.config.ring_size):
        await arm.send_waypoint([0.0] * 5, 0.2)  # every slot shown full
    await arm.settle()
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    sim.drop_next(b"SYSTEM READY!")
    sim.power_cycle()
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    restarted_at = sim.command_log()[-1][0] if sim.command_log() else 0.0
    arm.clear_fault()
    for _ in range(3):  # an operator's reset without a home, the servo on: still no motion
        try:
            await arm.servo(True)
            await arm.send_waypoint(Q, 0.2)
            await arm.settle()
        except ArmFaulted:
            pass
        if arm.fault is not None:
            break
    assert arm.fault is not None and arm.fault.kind == "controller_restarted"
    assert arm.homed is False
    assert not [t for t, _ in sim.move_log() if t > restarted_at]


async def test_an_abort_while_the_cable_is_out_is_the_first_thing_sent(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.read_joints()
    sim.unplug()
    with pytest.raises(AclError):  # the link is down, or its write fails now
        await arm.abort()
    assert arm.abort_pending
    sim.replug()
    before = len(sim.command_log())
    await arm.connect()
    after = _commands(sim)[before:]
    assert after and after[0] == "A", after  # before the sync's NOECHO
    assert not arm.abort_pending
    report = arm.last_abort
    assert report is not None and report.confirmed


async def test_a_fault_sends_an_abort_before_the_next_command(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    sim.inject_error("*** CONTROL DISABLED", command="MOVE")
    await arm.send_waypoint(Q, 0.2)
    with pytest.raises(Exception, match="CONTROL DISABLED"):
        await arm.settle()
    assert arm.fault is not None and arm.fault.kind == "control_disabled"
    assert arm.abort_pending
    before = len(sim.command_log())
    await arm.gripper(open=True)
    assert _commands(sim)[before:] == ["A", "OPEN"]
    assert not arm.abort_pending


async def test_a_restart_that_kept_its_points_and_lost_its_banner_is_seen_by_its_echo(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.home()
    await arm.send_waypoint(Q, 0.2)
    await arm.settle()
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    sim.drop_next(b"SYSTEM READY!")
    sim.power_cycle(keep_points=True)  # points kept, echo back on, not homed
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    moves = len(sim.move_log())
    with contextlib.suppress(AclError):
        await arm.gripper(open=True)  # echoed: the driver sees the controller was switched on
    assert arm.fault is not None and arm.fault.kind == "controller_restarted"
    assert arm.needs_home
    arm.clear_fault()
    await arm.servo(True)
    with pytest.raises(ArmFaulted):
        await arm.send_waypoint(Q, 0.2)
    assert len(sim.move_log()) == moves


async def test_a_reading_beyond_the_joints_reach_is_held_until_the_next_agrees(
    arm: ScorbotDriver, sim: SimController
) -> None:
    first = await arm.read_joints()
    assert first.counts == (0, 0, 0, 0, 0)
    sim.garble_next(b"1:0 ", b"1:90000 ")  # a digit garbled into digits: 74 degrees at once
    again = await arm.read_joints()  # held, read again: the second agrees with the first
    assert again.counts == (0, 0, 0, 0, 0)
    assert arm.stats.read_errors == 1 and arm.fault is None
