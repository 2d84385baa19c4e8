"""The driver under faults: the abort that never waits, latched faults, checked
readings, pauses, and controllers that answer NOECHO with a bare prompt.

Each test runs the real driver over pyserial on a real pty against the
emulator and its fault injection. Ordering, not timing, is asserted: the
abort latency itself is measured by benchmarks/bench_serial.py.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest
from scorbot_acl import (
    AclAborted,
    AclError,
    AclIOError,
    AclTimeout,
    ArmFaulted,
    ControllerError,
    DriverConfig,
    ErrorKind,
    ScorbotDriver,
    SessionState,
)

from sim_backend import SimConfig, SimController

FillRing = Callable[[ScorbotDriver, SimController, float], Awaitable[None]]

#: Replies held back this long keep an exchange in flight (s).
HOLD_S = 1.5
SLOW = DriverConfig(timeout_s=3.0, connect_timeout_s=3.0, reconnect_attempts=2)


def _commands(sim: SimController) -> list[str]:
    return [text for _, text in sim.command_log()]


def _after_last_abort(sim: SimController) -> list[str]:
    commands = _commands(sim)
    last = len(commands) - 1 - commands[::-1].index("A")
    return commands[last + 1 :]


async def _wait_for_command(sim: SimController, text: str, timeout_s: float = 5.0) -> None:
    seen = await asyncio.to_thread(sim.wait_for, lambda s: text in _commands(s), timeout_s)
    assert seen, f"{text!r} never reached the controller: {_commands(sim)[-8:]}"


# --- the abort ------------------------------------------------------------------------


async def test_abort_when_idle_is_a_plain_a(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.read_joints()
    await arm.abort()
    assert _commands(sim)[-1] == "A"
    report = arm.last_abort
    assert report is not None and report.confirmed and not report.preempted
    assert report.flush_error is None
    assert arm.state is SessionState.READY


async def test_abort_does_not_wait_for_the_exchange_in_flight(tmp_path: Path) -> None:
    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=SLOW) as arm:
            await arm.connect()
            sim.set_faults(delay_s=HOLD_S)  # the LISTPV reply comes back late
            read = asyncio.create_task(arm.read_joints(), name="test-read")
            await _wait_for_command(sim, "LISTPV POSITION")
            await arm.abort()
            with pytest.raises(AclAborted):
                await read
            history = arm.history
            sent_a = history.index("> <cr> A <cr> A (abort)")
            reply = next(i for i, line in enumerate(history) if line.startswith("< 1:"))
            assert sent_a < reply, "the abort waited for the reply in flight"
            assert "A" in _commands(sim)
            report = arm.last_abort
            assert report is not None and report.preempted and report.confirmed
            sim.clear_faults()
            assert arm.fault is None
            await arm.read_joints()  # in step again


async def _streaming(arm: ScorbotDriver, sim: SimController) -> asyncio.Task[None]:
    """Servo on, then a task sending a waypoint a tick for ever, once its moves run."""
    await arm.servo(True)

    async def stream() -> None:
        k = 0
        while True:
            k += 1
            await arm.send_waypoint([0.001 * k, 0.0, 0.0, 0.0, 0.0], 0.2)

    streaming = asyncio.create_task(stream(), name="test-stream")
    await asyncio.to_thread(sim.wait_for, lambda s: _commands(s).count("MOVE W[2] 20") > 0, 5.0)
    return streaming


async def test_no_move_follows_the_abort(arm: ScorbotDriver, sim: SimController) -> None:
    streaming = await _streaming(arm, sim)
    await arm.abort()
    with pytest.raises(AclAborted):
        await streaming
    after = _after_last_abort(sim)
    assert not [c for c in after if c.startswith("MOVE")], after
    assert not sim.state()["moving"]
    assert sim.state()["queued"] == 0
    await arm.send_waypoint([0.0, 0.0, 0.0, 0.0, 0.0], 0.2)  # a new call streams again


async def test_abort_on_a_silent_line_latches_no_answer(tmp_path: Path) -> None:
    config = SLOW.model_copy(update={"timeout_s": 0.5})
    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            sim.set_faults(mute=True)
            read = asyncio.create_task(arm.read_joints(), name="test-read")
            await asyncio.sleep(0)  # the read is in flight
            with pytest.raises(AclTimeout, match="did not answer after A"):
                await arm.abort()
            with pytest.raises(AclAborted):
                await read
            assert arm.fault is not None and arm.fault.kind == "no_answer"
            assert arm.fault.latched
            report = arm.last_abort
            assert report is not None and not report.confirmed
            sim.clear_faults()
            with pytest.raises(ArmFaulted):
                await arm.send_waypoint([0.0] * 5, 0.2)
            await arm.read_joints()  # reading works; motion waits for the operator
            assert arm.clear_fault() is not None
            await arm.abort()
            assert arm.fault is None


async def test_abort_reaches_the_controller_through_a_garbling_line(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.send_waypoint([0.3, 0.0, 0.0, 0.0, 0.0], 2.0)
    sim.set_faults(garble_rate=0.05, seed=3)
    try:
        await arm.abort()
    except AclError:  # the confirmation may fail on this line; the A still went out
        assert arm.fault is not None and arm.fault.latched
    assert "A" in _commands(sim)
    assert not sim.state()["moving"]


# --- faults latch ---------------------------------------------------------------------


async def test_impact_latches_across_a_reconnect(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    sim.inject_impact(3)
    with pytest.raises(ControllerError) as info:
        await arm.read_joints()
    assert info.value.kind is ErrorKind.IMPACT and info.value.axis == 3
    before = len(_commands(sim))
    sim.unplug()
    sim.replug()
    await arm.reconnect()
    assert arm.fault is not None and arm.fault.kind == "impact" and arm.fault.latched
    assert "CON" not in _commands(sim)[before:], "the servo never turns on by itself"
    with pytest.raises(ArmFaulted):
        await arm.gripper(open=False)
    assert sim.state()["servo"] is False
    arm.clear_fault()
    await arm.servo(True)
    await arm.send_waypoint([0.0] * 5, 0.2)


async def test_not_homed_refuses_motion_until_home(tmp_path: Path, config: DriverConfig) -> None:
    with SimController(SimConfig(homing_s=0.2, require_home=True), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            assert arm.homed is None
            await arm.servo(True)
            await arm.send_waypoint([0.1] * 5, 0.2)
            with pytest.raises(ControllerError) as info:  # the MOVE's answer
                await arm.settle()
            assert info.value.kind is ErrorKind.NOT_HOMED
            assert arm.fault is not None and arm.fault.kind == "not_homed" and arm.fault.latched
            assert arm.homed is False
            arm.clear_fault()
            with pytest.raises(ArmFaulted, match="not homed"):
                await arm.send_waypoint([0.1] * 5, 0.2)
            moves = [c for c in _commands(sim) if c.startswith("MOVE")]
            await arm.home()
            assert arm.homed is True and sim.state()["homed"]
            await arm.send_waypoint([0.1] * 5, 0.2)
            await arm.settle()
            assert len([c for c in _commands(sim) if c.startswith("MOVE")]) == len(moves) + 1


async def test_repeated_garbling_latches(tmp_path: Path) -> None:
    config = DriverConfig(connect_timeout_s=3.0, garbled_fault_after=3)
    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            sim.set_manipulator(lambda chunk: [chunk.replace(b"1:", b"1;")])
            for _ in range(3):
                with pytest.raises(AclIOError):
                    await arm.read_joints()
                if arm.fault is not None:
                    break
            assert arm.fault is not None and arm.fault.kind == "garbled" and arm.fault.latched
            assert arm.stats.read_errors >= 3
            sim.set_manipulator(None)
            with pytest.raises(ArmFaulted):
                await arm.servo(True)
            arm.clear_fault()
            await arm.servo(True)


# --- readings -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("pattern", "replacement"),
    [(b"3:", b"3;"), (b" 5:", b" 5:5:"), (b" 4:", b" "), (b"2:", b"2\x01:")],
    ids=["broken-token", "twice", "missing-axis", "non-printable"],
)
async def test_a_garbled_reading_is_refused_and_counted(
    arm: ScorbotDriver, sim: SimController, pattern: bytes, replacement: bytes
) -> None:
    sim.garble_next(pattern, replacement)
    reading = await arm.read_joints()  # the retry reads cleanly
    assert reading.counts == (0, 0, 0, 0, 0)
    assert arm.stats.read_errors == 1 and arm.stats.retries == 1
    assert sim.faults.pending_one_shots == 0


@pytest.mark.parametrize(
    ("pattern", "replacement"),
    [(b"X:", b"X\x01"), (b"Y:", b"4:"), (b" Z:", b"Z"), (b"P:", b"P;")],
    ids=["non-printable", "an-axis-token", "merged", "broken"],
)
async def test_a_garbled_cartesian_line_still_gives_the_joints_of_their_own_line(
    arm: ScorbotDriver, sim: SimController, pattern: bytes, replacement: bytes
) -> None:
    sim.garble_next(pattern, replacement)
    reading = await arm.read_joints()  # no retry: the joints' line is whole
    assert reading.counts == (0, 0, 0, 0, 0)
    assert sim.faults.pending_one_shots == 0  # the garbled reply was read
    assert arm.stats.read_errors == 0 and arm.stats.garbled == 0


async def test_a_garbled_streamed_reading_is_never_returned(
    arm: ScorbotDriver, sim: SimController, fill_ring: FillRing
) -> None:
    await arm.servo(True)
    await fill_ring(arm, sim, 0.01)  # from now on a tick at 0.01 sends only MOVE (+ LISTPV)
    before = arm.stats.read_errors
    sim.garble_next(b"2:", b"2?")
    await arm.send_waypoint([0.01] * 5, 0.2)  # tick 4 asks for the joints
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    assert await arm.send_waypoint([0.01] * 5, 0.2) is None  # its reply was refused
    assert arm.stats.read_errors == before + 1
    await arm.send_waypoint([0.01] * 5, 0.2)
    reading = await arm.send_waypoint([0.01] * 5, 0.2)
    assert reading is not None and reading.age_s() >= 0.0


async def test_random_garbling_never_yields_a_malformed_reading(
    arm: ScorbotDriver, sim: SimController
) -> None:
    sim.set_faults(garble_rate=0.01, seed=11)
    readings = 0
    for _ in range(30):
        try:
            reading = await arm.read_joints()
        except AclIOError:
            continue
        readings += 1
        assert len(reading.counts) == 5 and all(isinstance(c, int) for c in reading.counts)
    assert readings > 0
    sim.clear_faults()


# --- NOECHO with a bare prompt ----------------------------------------------------------


@pytest.mark.parametrize("echo", [True, False], ids=["echo-on", "echo-off"])
async def test_noecho_answered_by_a_bare_prompt(
    tmp_path: Path, config: DriverConfig, echo: bool
) -> None:
    cfg = SimConfig(homing_s=0.2, echo_answers_done=False, echo_at_power_up=echo)
    with SimController(cfg, link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            assert sim.state()["echo"] is False
            await arm.read_joints()
            await arm.abort()
            await arm.read_joints()
            assert arm.stats.retries == 0


# --- pauses ----------------------------------------------------------------------------


async def test_a_stalled_loop_is_not_a_reply_timeout(
    arm: ScorbotDriver, sim: SimController
) -> None:
    sim.set_faults(delay_s=0.2)
    loop = asyncio.get_running_loop()
    loop.call_later(0.05, time.sleep, 1.5)  # the whole loop stands still, as under SIGSTOP
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)
    stats = arm.stats
    assert stats.pauses >= 1
    assert stats.timeouts == 0 and stats.retries == 0
    assert arm.fault is None
    resyncs = stats.resyncs
    await arm.read_joints()  # drains and resyncs first
    assert arm.stats.resyncs == resyncs + 1


_PAUSED_CHILD = textwrap.dedent(
    """
    import asyncio, json, sys
    from scorbot_acl import DriverConfig, ScorbotDriver

    async def main():
        config = DriverConfig(timeout_s=0.4, connect_timeout_s=3.0)
        async with ScorbotDriver(sys.argv[1], config=config) as arm:
            await arm.connect()
            print("ready", flush=True)
            loop = asyncio.get_running_loop()
            end = loop.time() + 3.0
            errors = []
            while loop.time() < end:  # always an exchange in flight
                try:
                    await arm.read_joints()
                except Exception as exc:
                    errors.append(repr(exc))
            s = arm.stats
            fault = arm.fault
            print(json.dumps({"errors": errors, "pauses": s.pauses, "timeouts": s.timeouts,
                              "fault": None if fault is None else fault.kind}), flush=True)

    asyncio.run(main())
    """
)


def test_sigstop_then_sigcont_resyncs_without_a_fault(sim: SimController) -> None:
    sim.set_faults(delay_s=0.15)  # replies in flight most of the time
    child = subprocess.Popen(
        [sys.executable, "-c", _PAUSED_CHILD, sim.port],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        sim.wait_for(lambda s: _commands(s).count("LISTPV POSITION") >= 2, 5.0)
        child.send_signal(signal.SIGSTOP)
        sim.wait_for(lambda s: False, 1.5)  # stopped for 1.5 s, the controller runs on
        child.send_signal(signal.SIGCONT)
        out, _ = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    result = json.loads(out.strip().splitlines()[-1])
    assert result["errors"] == [] and result["fault"] is None, result
    assert result["timeouts"] == 0, result
    assert result["pauses"] >= 1, result


async def test_two_aborts_at_once_are_both_confirmed(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.send_waypoint([0.2, 0.0, 0.0, 0.0, 0.0], 2.0)
    first = asyncio.create_task(arm.abort(), name="test-abort-1")
    await asyncio.sleep(0)
    await arm.abort()
    await first
    # the second flush may drop the first A before it crossed the line: one is enough
    assert "A" in _commands(sim)
    assert arm.fault is None and not sim.state()["moving"]
    report = arm.last_abort
    assert report is not None and report.confirmed


async def test_a_garbled_digit_in_the_first_reading_is_replaced_not_taken_for_a_restart(
    tmp_path: Path, config: DriverConfig
) -> None:
    with SimController(SimConfig(initial_deg=(0, 60, 0, 0, 0)), link=tmp_path / "g") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            true = arm.calibration.to_counts([0.0, math.radians(60.0), 0.0, 0.0, 0.0])[1]
            wrong = -true  # one character off (a sign): 120 degrees beyond the joints' reach
            sim.garble_next(f"2:{true}".encode(), f"2:{wrong}".encode())
            first = await arm.read_joints()  # nothing to compare it with yet
            assert first.counts[1] == wrong
            second = await arm.read_joints()  # held once, then two agree: the first was wrong
            assert second.counts[1] == true
            assert arm.fault is None and arm.homed is not False


def _jump_check(driver: ScorbotDriver, counts: list[int], at: float) -> bool:
    """Feed one reading to the driver's encoder-jump check; False when it was held."""
    try:
        driver._check_jump(counts, at)
    except AclIOError:
        return False
    driver._jump_ref = (tuple(counts), at)
    return True


def test_a_garbled_digit_in_a_reference_is_replaced_while_the_arm_moves() -> None:
    driver = ScorbotDriver("/dev/null")
    assert _jump_check(driver, [63046, 39339, -100386, -36254, 0], 0.0)
    assert _jump_check(driver, [63046, 39339, -100386, -36254, 0], 0.2)
    # after a long stand, one digit of axis 3 garbled (-100386 read as -800386): within
    # the reach of so long a time, so taken (nothing to tell it by yet)
    assert _jump_check(driver, [63046, 39339, -800386, -36254, 0], 60.0)
    # the arm moved axis 1 meanwhile: the next reading is held, the one after agrees
    assert not _jump_check(driver, [62046, 39339, -100386, -36258, 0], 60.2)
    assert _jump_check(driver, [61046, 39339, -100386, -36258, 0], 60.4)
    assert driver.fault is None and driver.homed is not False


def test_encoders_counting_from_a_power_up_pose_are_still_a_restart() -> None:
    driver = ScorbotDriver("/dev/null")
    assert _jump_check(driver, [303046, 239339, -300386, -36254, 0], 0.0)
    assert _jump_check(driver, [303046, 239339, -300386, -36254, 0], 0.2)
    assert not _jump_check(driver, [0, 0, 12, 0, 0], 0.4)
    _jump_check(driver, [0, 0, 12, 0, 0], 0.6)
    assert driver.fault is not None and driver.fault.kind == "controller_restarted"


async def test_abort_now_writes_the_a_from_the_call_and_abort_confirms_it(
    arm: ScorbotDriver, sim: SimController
) -> None:
    streaming = await _streaming(arm, sim)
    sent = arm.stats.aborts_sent
    arm.abort_now()  # no await: the A goes out from the call (or from abort() below)
    assert arm._abort_started is not None  # begun by the call, not by abort()
    await arm.abort()  # confirms the A, writes no second pair
    with pytest.raises(AclAborted):
        await streaming
    assert arm.stats.aborts_sent - sent <= 3  # two written, at most one more to confirm
    report = arm.last_abort
    assert report is not None and report.confirmed
    after = _after_last_abort(sim)
    assert not [c for c in after if c.startswith("MOVE")], after
    assert not sim.state()["moving"] and arm.fault is None


async def test_abort_now_on_a_closed_link_leaves_it_all_to_abort(tmp_path: Path) -> None:
    arm = ScorbotDriver(str(tmp_path / "missing"), config=SLOW)
    arm.abort_now()  # no port: nothing written, nothing raised
    assert arm._abort_started is None and not arm.abort_pending


async def test_abort_now_is_written_before_the_call_returns(tmp_path: Path) -> None:
    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)
        async with ScorbotDriver(sim.port, config=SLOW) as arm:
            await arm.connect()
            sim.set_faults(delay_s=HOLD_S)  # the LISTPV reply comes back late
            read = asyncio.create_task(arm.read_joints(), name="test-read")
            await _wait_for_command(sim, "LISTPV POSITION")
            transport = arm._transport
            assert transport is not None
            before = transport.bytes_written
            arm.abort_now()  # the line is idle (the reply is awaited): written inline
            assert transport.bytes_written == before + len(b"\rA\rA\r")
            await _wait_for_command(sim, "A")  # before anything else is awaited here
            await arm.abort()
            with pytest.raises(AclAborted):
                await read
            report = arm.last_abort
            assert report is not None and report.preempted and report.confirmed
            sim.clear_faults()
            assert arm.fault is None


def test_a_garbled_reading_is_only_one_the_controller_could_print() -> None:
    """One character garbled: never a leading zero, so a jump is never taken for noise."""
    from scorbot_acl.driver import _one_char_variants

    variants = _one_char_variants(-100386)
    assert -100387 in variants and -900386 in variants and 8100386 in variants
    assert -386 not in variants  # '-000386' is not a number the controller prints
    assert all(str(v) != "-100386" for v in variants)
    assert -36254 in _one_char_variants(136254)  # a sign read as a digit
