"""Each injected line fault and the driver's reaction.

| fault                      | expected reaction                                    |
|----------------------------|------------------------------------------------------|
| split into 1-byte writes   | transparent                                          |
| delay below the timeout    | transparent                                          |
| delay beyond the timeout   | AclTimeout (a TimeoutError), then recovers           |
| a lost prompt              | timeout, resync, retry: the call succeeds            |
| a garbled reply            | retry: the call succeeds                             |
| random garbling            | only AclError subclasses; recovers when it stops     |
| stop answering             | AclTimeout; arm reported faulted ("no_answer")       |
| unplug                     | AclIOError, fault "link_lost"; reconnect on replug   |
| unplugged for good         | DriverUnavailable after the capped backoff           |
| controller error           | ControllerError carrying the *** line (see test_driver)|
"""

from __future__ import annotations

import asyncio

import pytest
from scorbot_acl import (
    AclError,
    AclIOError,
    AclTimeout,
    DriverConfig,
    DriverUnavailable,
    ScorbotDriver,
)

from sim_backend import SimController


async def test_split_bytes_are_transparent(arm: ScorbotDriver, sim: SimController) -> None:
    sim.set_faults(split_bytes=1, split_gap_s=0.001)
    await arm.servo(True)
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)
    assert arm.stats.retries == 0


async def test_short_delay_is_transparent(arm: ScorbotDriver, sim: SimController) -> None:
    sim.set_faults(delay_s=0.15)
    await arm.read_joints()
    assert arm.stats.timeouts == 0


async def test_long_delay_times_out_then_recovers(sim: SimController, config: DriverConfig) -> None:
    quick = config.model_copy(update={"timeout_s": 0.4, "retries": 1})  # the delay: timeouts
    async with ScorbotDriver(sim.port, config=quick) as arm:
        await arm.connect()
        sim.set_faults(delay_s=8.0)  # longer than every round of tries (3 x 2 x 0.4 s)
        with pytest.raises(AclTimeout) as info:
            await arm.read_joints()
        assert isinstance(info.value, TimeoutError)
        assert any("LISTPV POSITION" in line for line in info.value.lines)
        assert arm.stats.timeouts >= 1
        sim.clear_faults()
        assert sim.wait_for(lambda s: s.idle, 30.0)  # the late replies have arrived
        reading = await arm.read_joints()
        assert reading.counts == (0, 0, 0, 0, 0)


async def test_a_lost_prompt_is_retried(arm: ScorbotDriver, sim: SimController) -> None:
    sim.drop_next(b"R:0.00\r\n>")
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)
    assert arm.stats.retries == 1
    assert arm.stats.timeouts == 1
    assert sim.faults.pending_one_shots == 0


async def test_a_garbled_reply_is_retried(arm: ScorbotDriver, sim: SimController) -> None:
    sim.garble_next(b"Done.", b"D#ne.")
    await arm.servo(True)
    assert sim.state()["servo"] is True
    assert arm.stats.retries == 1


async def test_random_garbling_gives_only_our_errors(
    arm: ScorbotDriver, sim: SimController
) -> None:
    sim.set_faults(garble_rate=0.03, drop_rate=0.01, seed=7)
    outcomes: list[str] = []
    for _ in range(8):
        try:
            await arm.read_joints()
            outcomes.append("ok")
        except AclError as exc:  # anything else fails the test
            outcomes.append(type(exc).__name__)
    sim.clear_faults()
    assert len(outcomes) == 8
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)


async def test_mute_controller_faults_the_arm(arm: ScorbotDriver, sim: SimController) -> None:
    sim.set_faults(mute=True)
    with pytest.raises(AclTimeout):
        await arm.read_joints()
    assert arm.fault is not None and arm.fault.kind == "no_answer"
    assert not arm.fault.latched  # timeouts alone clear themselves when answers come back
    with pytest.raises(AclTimeout):
        await arm.abort()
    # an abort nobody confirmed latches: the arm may still have been moving
    assert arm.fault is not None and arm.fault.kind == "no_answer" and arm.fault.latched
    sim.clear_faults()
    await arm.read_joints()
    assert arm.fault is not None and arm.fault.latched
    arm.clear_fault()
    await arm.read_joints()
    assert arm.fault is None


async def test_unplug_then_reconnect(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    sim.unplug()
    with pytest.raises((AclIOError, DriverUnavailable)):
        await arm.read_joints()
    assert arm.fault is not None and arm.fault.kind == "link_lost"
    assert not arm.connected
    sim.replug()
    reading = await arm.read_joints()  # reconnects on the way
    assert reading.counts == (0, 0, 0, 0, 0)
    assert arm.stats.reconnects == 1
    assert arm.fault is None
    await arm.send_waypoint([0.01, 0.0, 0.0, 0.0, 0.0], 0.2)  # ring re-defined


async def test_replug_during_the_backoff(sim: SimController, config: DriverConfig) -> None:
    cfg = config.model_copy(update={"reconnect_attempts": 20, "backoff_max_s": 0.1})
    async with ScorbotDriver(sim.port, config=cfg) as arm:
        await arm.connect()
        sim.unplug()
        call = asyncio.create_task(arm.read_joints(), name="read-while-unplugged")
        while arm.connected:  # noqa: ASYNC110 (the driver has no event for this; poll its flag)
            await asyncio.sleep(0.01)
        sim.replug()
        reading = await call
        assert reading.counts == (0, 0, 0, 0, 0)
        assert arm.stats.reconnects == 1


async def test_unplugged_for_good_is_driver_unavailable(
    arm: ScorbotDriver, sim: SimController
) -> None:
    sim.unplug()
    with pytest.raises(DriverUnavailable, match="cannot reconnect") as info:
        await arm.read_joints()
    assert isinstance(info.value.__cause__, DriverUnavailable)
    assert arm.fault is not None and arm.fault.kind == "link_lost"
    with pytest.raises(DriverUnavailable):
        await arm.send_waypoint([0.0] * 5, 0.2)
    sim.replug()
    await arm.reconnect()
    assert arm.connected
    await arm.read_joints()


async def test_a_manipulator_splitting_every_chunk(arm: ScorbotDriver, sim: SimController) -> None:
    seen: list[bytes] = []

    def split_in_two(chunk: bytes) -> list[bytes]:
        seen.append(chunk)
        return [chunk[: len(chunk) // 2], chunk[len(chunk) // 2 :]]

    sim.set_manipulator(split_in_two)
    await arm.servo(True)
    await arm.send_waypoint([0.02] * 5, 0.2)
    reading = await arm.read_joints()
    assert len(reading.counts) == 5
    assert seen, "the manipulator saw the output"
    sim.set_manipulator(None)
