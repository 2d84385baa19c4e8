"""Every driver operation against the emulator, over real pyserial on a real pty."""

from __future__ import annotations

import asyncio
import math
import select
import socket
import threading
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest
import serial
from scorbot_acl import (
    AclError,
    AclValueError,
    ArmFaulted,
    ControllerError,
    DriverConfig,
    DriverUnavailable,
    ScorbotDriver,
)

from sim_backend import SimConfig, SimController

FillRing = Callable[[ScorbotDriver, SimController, float], Awaitable[None]]


def _counts_close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1.0) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


async def test_connect_during_the_banner(tmp_path: Path, config: DriverConfig) -> None:
    """The controller is switched on while the driver looks for its prompt."""
    banner = (*(f"line {i} of a long power-up banner" for i in range(25)), "SYSTEM READY!")
    config = config.model_copy(update={"connect_timeout_s": 30.0})  # slow only under load
    sim_config = SimConfig(banner=banner)
    with SimController(sim_config, link=tmp_path / "r", powered=False) as sim:
        async with ScorbotDriver(sim.port, config=config) as arm:
            connecting = asyncio.create_task(arm.connect())
            # the driver's first NOECHO: its line is open, and nobody answers
            assert await asyncio.to_thread(sim.wait_for, lambda s: s.bytes_ignored > 0, 30.0)
            sim.power_cycle()  # about a second of banner, then the prompt
            await connecting
            assert arm.banner_seen
            assert sim.state()["echo"] is False
            assert arm.fault is None
            await arm.read_joints()


async def test_a_power_cycle_mid_session_is_noticed(tmp_path: Path, config: DriverConfig) -> None:
    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            sim.power_cycle()  # banner now, echo back on
            await arm.read_joints()  # the driver notices, resyncs, and reads
            assert arm.fault is not None and arm.fault.kind == "controller_restarted"
            assert arm.fault.latched and arm.homed is False
            assert sim.state()["echo"] is False
            # latched: no servo-on and no motion until an operator's reset, then a home
            with pytest.raises(ArmFaulted, match="controller_restarted"):
                await arm.servo(True)
            with pytest.raises(ArmFaulted):
                await arm.send_waypoint([0.1, 0.1, 0.0, 0.0, 0.0], 0.2)
            assert sim.state()["servo"] is False and "W" in sim.state()["points"]
            assert arm.clear_fault() is not None and arm.fault is None
            await arm.servo(True)
            with pytest.raises(ArmFaulted, match="not homed"):
                await arm.send_waypoint([0.1, 0.1, 0.0, 0.0, 0.0], 0.2)
            await arm.home()
            assert arm.homed is True
            await arm.send_waypoint([0.1, 0.1, 0.0, 0.0, 0.0], 0.2)


async def test_connect_without_banner_and_echo_off(tmp_path: Path, config: DriverConfig) -> None:
    cfg = SimConfig(banner=(), echo_at_power_up=False)
    with SimController(cfg, link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            assert not arm.banner_seen
            assert "W" in sim.state()["points"]


async def test_connect_with_garbage_in_the_controller_buffer(
    sim: SimController, config: DriverConfig
) -> None:
    assert sim.wait_for(lambda s: s.idle, 5.0)
    port = serial.serial_for_url(sim.port, timeout=0.1)
    port.write(b"XYZZY")  # a half-typed line left in the controller
    port.close()
    async with ScorbotDriver(sim.port, config=config) as arm:
        await arm.connect()
        assert sim.state()["echo"] is False
        await arm.servo(True)
        assert sim.state()["servo"] is True


async def test_servo_home_read(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    assert sim.state()["servo"] is True
    await arm.home()
    assert sim.state()["homed"] is True
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)
    assert reading.q == (0.0,) * 5
    assert dict(reading.cartesian)["X"] == pytest.approx(846.0)
    await arm.servo(False)
    assert sim.state()["servo"] is False


async def test_read_matches_the_true_state(tmp_path: Path, config: DriverConfig) -> None:
    cfg = SimConfig(initial_deg=(10.0, 20.0, -30.0, 40.0, -50.0))
    with SimController(cfg, link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            reading = await arm.read_joints()
            assert _counts_close(tuple(float(c) for c in reading.counts), sim.joint_counts())
            for got, true in zip(reading.q, sim.joint_radians(), strict=True):
                assert got == pytest.approx(true, abs=1e-5)
            assert reading.q[0] == pytest.approx(math.radians(10.0), abs=1e-5)
            assert arm.joints == reading


async def test_move_to_arrives(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    target = [math.radians(v) for v in (15.0, 30.0, -20.0, 10.0, 45.0)]
    await arm.move_to(target, 0.5)
    for got, want in zip(sim.joint_radians(), target, strict=True):
        assert got == pytest.approx(want, abs=1e-4)
    assert not sim.state()["moving"]


async def test_abort_stops_a_long_move(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    target = [math.radians(90.0), 0.0, 0.0, 0.0, 0.0]
    await arm.send_waypoint(target, 5.0)
    await arm.settle()  # the MOVE goes out once the slot's read-back matched
    assert sim.wait_for(lambda s: s.joint_counts()[0] > 100, 5.0)
    await arm.abort()
    stopped = sim.joint_counts()[0]
    assert not sim.state()["moving"]
    assert 0 < stopped < 90 * 1219
    reading = await arm.read_joints()
    assert reading.counts[0] == round(stopped)


async def test_abort_ends_a_move_to_in_progress(arm: ScorbotDriver, sim: SimController) -> None:
    """move_to polls for arrival, so an abort reaches the arm mid-move and ends the call."""
    await arm.servo(True)
    target = [math.radians(90.0), 0.0, 0.0, 0.0, 0.0]
    move = asyncio.create_task(arm.move_to(target, 5.0), name="test-move-to")
    try:
        assert await asyncio.to_thread(sim.wait_for, lambda s: s.joint_counts()[0] > 100, 5.0)
        await arm.abort()
        with pytest.raises(AclError, match="aborted"):
            await asyncio.wait_for(move, 2.0)
    finally:
        move.cancel()
    assert not sim.state()["moving"]
    assert 0 < sim.joint_counts()[0] < 90 * 1219


async def test_gripper(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.gripper(open=False)
    assert sim.state()["gripper_open"] is False
    await arm.gripper(open=True)
    assert sim.state()["gripper_open"] is True


async def test_out_of_range_is_a_controller_error_with_the_line(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.send_waypoint([0.0, math.radians(140.0), 0.0, 0.0, 0.0], 0.2)
    with pytest.raises(ControllerError) as info:  # the MOVE's answer, after the read-back
        await arm.settle()
    assert info.value.line == "*** OUT OF RANGE AXIS 2"
    assert info.value.axis == 2
    assert any("OUT OF RANGE AXIS 2" in line for line in info.value.lines)
    assert "OUT OF RANGE AXIS 2" in str(info.value)
    assert arm.fault is None  # a refused move is not a faulted arm
    await arm.send_waypoint([0.0, 0.1, 0.0, 0.0, 0.0], 0.2)  # and the link is still in step


async def test_servo_off_reports_the_arm_faulted(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.send_waypoint([0.1, 0.1, 0.0, 0.0, 0.0], 0.2)
    with pytest.raises(ControllerError, match="CONTROL DISABLED"):
        await arm.settle()
    assert arm.fault is not None and arm.fault.kind == "control_disabled"
    await arm.servo(True)
    assert arm.fault is None
    await arm.send_waypoint([0.1, 0.1, 0.0, 0.0, 0.0], 0.2)


async def test_impact_protection_faults_the_arm(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    await arm.send_waypoint([math.radians(60.0), 0.0, 0.0, 0.0, 0.0], 3.0)
    await arm.settle()
    # moving, and the streamed LISTPV already answered: the impact hits the next command
    assert sim.wait_for(lambda s: s.joint_counts()[0] > 100 and s.idle, 5.0)
    await arm.read_joints()  # takes the streamed reading; the next read asks anew
    sim.inject_impact(1)
    with pytest.raises(ControllerError) as info:
        await arm.read_joints()
    assert info.value.line == "*** IMPACT PROTECTION AXIS 1"
    assert arm.fault is not None and arm.fault.kind == "impact"
    assert arm.fault.line == "*** IMPACT PROTECTION AXIS 1"
    assert sim.state()["servo"] is False
    assert arm.fault.latched
    with pytest.raises(ArmFaulted, match="impact"):
        await arm.servo(True)
    with pytest.raises(ArmFaulted, match="impact"):
        await arm.send_waypoint([0.0] * 5, 0.2)
    assert sim.state()["servo"] is False, "the servo never turns on by itself"
    arm.clear_fault()
    await arm.servo(True)
    assert arm.fault is None


async def test_injected_controller_error_is_raised_not_retried(
    arm: ScorbotDriver, sim: SimController
) -> None:
    sim.inject_error("*** SOMETHING ODD", command="OPEN")
    with pytest.raises(ControllerError, match="SOMETHING ODD") as info:
        await arm.gripper(open=True)
    assert info.value.command == "OPEN"
    assert arm.stats.retries == 0


async def test_paged_output(tmp_path: Path, config: DriverConfig) -> None:
    with SimController(SimConfig(page_lines=1), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=config) as arm:
            await arm.connect()
            reading = await arm.read_joints()
            assert reading.counts == (0, 0, 0, 0, 0)
            assert len(reading.cartesian) == 5


async def test_xonxoff_and_no_pipeline(tmp_path: Path, config: DriverConfig) -> None:
    cfg = config.model_copy(update={"flow_control": "xonxoff", "pipeline": False})
    with SimController(SimConfig(xonxoff=True), link=tmp_path / "r") as sim:
        assert sim.wait_for(lambda s: s.idle, 5.0)  # the banner has gone out
        async with ScorbotDriver(sim.port, config=cfg) as arm:
            await arm.connect()
            await arm.servo(True)
            await arm.send_waypoint([0.01, 0.02, 0.03, 0.04, 0.05], 0.2)
            assert sim.wait_for(lambda s: not s.state()["moving"], 5.0)
            assert sim.joint_radians()[4] == pytest.approx(0.05, abs=1e-4)


async def test_spy_url(sim: SimController, config: DriverConfig, tmp_path: Path) -> None:
    log = tmp_path / "spy.txt"
    async with ScorbotDriver(f"spy://{sim.port}?file={log}", config=config) as arm:
        await arm.connect()
        await arm.read_joints()
    # the spy logs each write's bytes (in hex) as it is made; paced writes split a command
    sent = bytearray()
    for line in log.read_text().splitlines():
        fields = line.split()
        if len(fields) > 3 and fields[1] == "TX":
            for token in fields[3:]:
                if len(token) != 2 or any(c not in "0123456789ABCDEF" for c in token):
                    break
                sent.append(int(token, 16))
    assert b"LISTPV POSITION" in bytes(sent)


async def test_unopenable_port_is_driver_unavailable(tmp_path: Path) -> None:
    async with ScorbotDriver(str(tmp_path / "nothing")) as arm:
        with pytest.raises(DriverUnavailable, match="cannot open serial port"):
            await arm.connect()


async def test_calls_before_connect_and_after_close(sim: SimController) -> None:
    arm = ScorbotDriver(sim.port)
    with pytest.raises(DriverUnavailable, match="connect"):
        await arm.read_joints()
    await arm.connect()
    await arm.close()
    await arm.close()  # idempotent
    with pytest.raises(DriverUnavailable, match="closed"):
        await arm.read_joints()


async def test_bad_arguments_are_refused_before_sending(arm: ScorbotDriver) -> None:
    sent = arm.stats.total_bytes_out
    with pytest.raises(AclValueError, match="q\\[2\\]"):
        await arm.send_waypoint([0.0, 0.0, float("nan"), 0.0, 0.0], 0.2)
    with pytest.raises(AclValueError, match="5 values"):
        await arm.send_waypoint([0.0, 0.0], 0.2)
    with pytest.raises(AclValueError, match="duration_s"):
        await arm.send_waypoint([0.0] * 5, 0.0)
    with pytest.raises(AclValueError, match="url"):
        ScorbotDriver("")
    assert arm.stats.total_bytes_out == sent


async def test_concurrent_calls_are_serialised(arm: ScorbotDriver, sim: SimController) -> None:
    await arm.servo(True)
    results = await asyncio.gather(*(arm.read_joints() for _ in range(4)), arm.gripper(False))
    assert all(r is not None for r in results[:4])
    assert sim.state()["gripper_open"] is False


def _tcp_bridge(server: socket.socket, url: str) -> None:
    """Forward one TCP connection to the emulator's pty (a serial-over-TCP server)."""
    conn, _ = server.accept()
    port = serial.serial_for_url(url, timeout=0)
    try:
        while True:
            readable, _, _ = select.select([conn, port.fd], [], [], 1.0)
            if conn in readable:
                data = conn.recv(4096)
                if not data:
                    return
                port.write(data)
            if port.fd in readable:
                conn.sendall(port.read(4096))
    finally:
        conn.close()
        port.close()


async def test_socket_url(sim: SimController, config: DriverConfig) -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        bridge = threading.Thread(target=_tcp_bridge, args=(server, sim.port), name="tcp-bridge")
        bridge.start()
        try:
            url = f"socket://127.0.0.1:{server.getsockname()[1]}"
            async with ScorbotDriver(url, config=config) as arm:
                await arm.connect()
                await arm.servo(True)
                await arm.send_waypoint([0.01] * 5, 0.2)
                assert (await arm.read_joints()).counts[0] > 0
        finally:
            await asyncio.to_thread(bridge.join, 10.0)
    assert not bridge.is_alive()


async def test_a_cancelled_call_leaves_the_link_in_step(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    sent = arm.stats.total_bytes_out
    call = asyncio.create_task(arm.read_joints(), name="cancelled-read")
    while arm.stats.total_bytes_out == sent:  # noqa: ASYNC110 (poll: LISTPV written)
        await asyncio.sleep(0.002)
    call.cancel()  # its ~100-byte reply is still on the line
    with pytest.raises(asyncio.CancelledError):
        await call
    await arm.gripper(open=False)  # the late LISTPV reply must not be taken for this one
    assert sim.state()["gripper_open"] is False
    reading = await arm.read_joints()
    assert reading.counts == (0, 0, 0, 0, 0)
    assert arm.stats.retries == 0


async def test_close_ends_a_waiting_call(arm: ScorbotDriver, sim: SimController) -> None:
    sim.set_faults(mute=True)
    sent = arm.stats.total_bytes_out
    call = asyncio.create_task(arm.read_joints(), name="read-then-close")
    while arm.stats.total_bytes_out == sent:  # noqa: ASYNC110 (poll: LISTPV written)
        await asyncio.sleep(0.002)
    await arm.close()
    with pytest.raises(DriverUnavailable, match="closed"):
        await call


async def test_close_during_reconnect_backoff(sim: SimController, config: DriverConfig) -> None:
    cfg = config.model_copy(update={"reconnect_attempts": 50, "backoff_initial_s": 0.05})
    arm = ScorbotDriver(sim.port, config=cfg)
    await arm.connect()
    sim.unplug()
    call = asyncio.create_task(arm.read_joints(), name="read-while-unplugged")
    while arm.connected:  # noqa: ASYNC110 (poll: the driver noticed the loss)
        await asyncio.sleep(0.005)
    await arm.close()
    sim.replug()  # too late: a closed driver must not open the port again
    with pytest.raises(DriverUnavailable):
        await call
    assert not arm.connected


async def test_an_error_on_the_streamed_read_faults_the_arm(
    arm: ScorbotDriver, sim: SimController, fill_ring: FillRing
) -> None:
    await arm.servo(True)
    await fill_ring(arm, sim, 0.01)  # ticks 0-3: from now on no read-back, only the MOVE
    sim.inject_error("*** IMPACT PROTECTION AXIS 2", command="LISTPV")
    before = arm.stats.read_errors
    await arm.send_waypoint([0.01] * 5, 0.2)  # tick 4 asks for the joints
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    moves = sim.state()["commands_run"]
    while arm.stats.read_errors == before:  # noqa: ASYNC110 (poll: the reply is read)
        await asyncio.sleep(0.005)
    with pytest.raises(ArmFaulted, match="impact"):  # the read failed: no reading, no MOVE
        await arm.send_waypoint([0.02] * 5, 0.2)
    assert arm.fault is not None and arm.fault.kind == "impact" and arm.fault.latched
    assert arm.fault.line == "*** IMPACT PROTECTION AXIS 2"
    assert arm.stats.read_errors == before + 1
    assert not any("MOVE" in line for line in arm.history[-3:]), moves
    arm.clear_fault()
    # Tick 6 reads again. Its reading comes back from tick 7's call, or from its
    # own when the machine is slow enough that the reply arrived before the call
    # returned; never twice (tick 7 does not read).
    await arm.send_waypoint([0.01] * 5, 0.2)  # tick 5
    await arm.settle()
    readings = [await arm.send_waypoint([0.01] * 5, 0.2) for _ in range(2)]
    assert sum(reading is not None for reading in readings) == 1, readings
