"""The serial line under the driver, against the emulator at 9600 baud on a real pty.

    .venv/bin/python benchmarks/bench_serial.py [--ticks 50] [--baud 9600] [--aborts 20] [--json]

1. Streaming: N waypoints (one per 0.2 s tick, on absolute deadlines), per-tick
   bytes each way and seconds used, for three paths: all five joints moving
   (worst case), two joints moving, and standing still. The line carries
   baud/10 bytes per second each way (192 bytes per 0.2 s tick at 9600); the
   budget is 80 % of that.
2. Grip ticks: the tick at a spot (the service reads the joints, then closes
   or opens the gripper), right after a streamed read tick (its LISTPV reply
   still on the way: the read waits for it instead of asking again) and with
   no read in flight: bytes each way (both directions summed too) and seconds.
3. Abort latency per case: from the ``abort()`` call to ``A`` written to the
   port, and to ``A`` run by the emulated controller (its command log), in
   these cases: idle, mid-exchange (a LISTPV in flight), while streaming, with
   a silent line (muted: nothing reaches the controller, so only the write is
   timed), and with a line garbling 1 % of its bytes. Medians, p99 and max.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import random
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from scorbot_acl import AclError, ArmFaulted, DriverConfig, ScorbotDriver

from sim_backend import SimConfig, SimController

TICK_S = 0.2

Path_ = Callable[[int], list[float]]


def _five(k: int) -> list[float]:
    t = k * TICK_S
    return [
        math.radians(40.0) * math.sin(0.4 * t),
        math.radians(30.0) + math.radians(20.0) * math.sin(0.3 * t),
        math.radians(-30.0) * math.sin(0.5 * t),
        math.radians(25.0) * math.sin(0.6 * t),
        math.radians(90.0) * math.sin(0.2 * t),
    ]


def _two(k: int) -> list[float]:
    t = k * TICK_S
    return [math.radians(30.0) * math.sin(0.4 * t), math.radians(30.0), 0.0, 0.0, 0.0]


def _still(k: int) -> list[float]:
    return [0.1, 0.5, -0.3, 0.2, 0.0]


PATHS: dict[str, Path_] = {"five_joints": _five, "two_joints": _two, "still": _still}


async def _stream(url: str, path: Path_, ticks: int, config: DriverConfig) -> dict[str, Any]:
    async with ScorbotDriver(url, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()  # the driver moves a homed arm only
        await arm.move_to(path(0), 1.0)
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        for k in range(1, ticks + 1):
            await arm.send_waypoint(path(k), TICK_S)
            deadline = max(deadline + TICK_S, loop.time())
            await asyncio.sleep(deadline - loop.time())
        await arm.read_joints()  # the last streamed LISTPV reply is in after this
        stats = arm.stats
        per_tick = [
            (t.bytes_out, t.bytes_in, t.seconds, t.read, t.line_s) for t in arm.tick_history()
        ]
    outs = [t[0] for t in per_tick]
    ins = [t[1] for t in per_tick]
    secs = [t[2] for t in per_tick]
    read_secs = [t[2] for t in per_tick if t[3]] or [0.0]
    plain_secs = [t[2] for t in per_tick if not t[3]] or [0.0]
    line = [t[4] for t in per_tick]
    return {
        "ticks": len(per_tick),
        "bytes_out_mean": sum(outs) / len(outs),
        "bytes_out_max": max(outs),
        "bytes_in_mean": sum(ins) / len(ins),
        "bytes_in_max": max(ins),
        "seconds_mean": sum(secs) / len(secs),
        "seconds_max": max(secs),
        "seconds_max_read_ticks": max(read_secs),
        "seconds_max_other_ticks": max(plain_secs),
        "line_s_mean": sum(line) / len(line),
        "line_s_max": max(line),
        "over_budget_ticks": stats.over_budget_ticks,
        "capacity_bytes_per_tick": stats.capacity_bytes_per_tick,
        "budget_bytes_per_tick": stats.budget_bytes_per_tick,
    }


async def _grip_ticks(url: str, config: DriverConfig, repeats: int) -> dict[str, Any]:
    """Bytes and seconds of grip ticks (read the joints, then the gripper)."""
    after_read: list[tuple[int, int, float]] = []
    no_read: list[tuple[int, int, float]] = []
    async with ScorbotDriver(url, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()
        spot = [0.2, 0.3, -0.2, 0.1, 0.0]
        await arm.move_to(spot, 0.5)
        loop = asyncio.get_running_loop()
        for k in range(repeats):
            # a streamed read tick first (as when the arm arrives at the spot)
            while True:
                reading_tick = arm.stats.ticks % config.read_every == 0
                deadline = loop.time() + TICK_S
                await arm.send_waypoint(spot, TICK_S)
                if reading_tick:
                    break  # its LISTPV reply is still on the way: the grip tick follows now
                await asyncio.sleep(deadline - loop.time())
            for into in (after_read, no_read):
                stats = arm.stats
                out0, in0, t0 = stats.total_bytes_out, stats.total_bytes_in, loop.time()
                await arm.read_joints()
                await arm.gripper(open=k % 2 == 0)
                seconds = loop.time() - t0
                await asyncio.sleep(max(0.0, t0 + TICK_S - loop.time()))
                stats = arm.stats
                into.append((stats.total_bytes_out - out0, stats.total_bytes_in - in0, seconds))
    return {"after_streamed_read": _triples(after_read), "no_read_in_flight": _triples(no_read)}


def _triples(rows: list[tuple[int, int, float]]) -> dict[str, float]:
    outs, ins, secs = ([r[i] for r in rows] for i in range(3))
    return {
        "n": len(rows),
        "bytes_out_max": max(outs),
        "bytes_in_max": max(ins),
        "bytes_both_max": max(o + i for o, i, _ in rows),
        "seconds_median": _quantile(secs, 0.5),
        "seconds_max": max(secs),
    }


def _quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _ran_a_since(after: float) -> Callable[[SimController], bool]:
    """A predicate: the controller ran an ``A`` at or after ``after``."""
    return lambda sim: _a_run_at(sim, after) is not None


def _a_run_at(sim: SimController, after: float) -> float | None:
    """When the controller ran its first ``A`` at or after ``after`` (monotonic s)."""
    return next((t for t, text in sim.command_log() if text == "A" and t >= after), None)


async def _abort_case(
    case: str, url: str, sim: SimController, config: DriverConfig, repeats: int, seed: int
) -> dict[str, Any]:
    """Abort latencies (ms) of one case: call -> written, call -> run by the controller."""
    rng = random.Random(seed)
    written: list[float] = []
    run: list[float] = []
    unconfirmed = 0
    async with ScorbotDriver(url, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()
        for k in range(repeats):
            sim.clear_faults()
            arm.clear_fault()
            background: asyncio.Task[Any] | None = None
            if case == "mid_exchange":
                sim.set_faults(delay_s=0.3)  # the reply is still on its way
                background = asyncio.create_task(arm.read_joints())
            elif case in ("streaming", "garbling"):
                if case == "garbling":
                    sim.set_faults(garble_rate=0.01, seed=seed + k)

                async def stream() -> None:
                    j = 0
                    while True:
                        j += 1
                        q = [0.2 * math.sin(0.3 * j), 0.3, -0.2, 0.1 * math.cos(0.2 * j), 0.0]
                        await arm.send_waypoint(q, TICK_S)
                        await asyncio.sleep(0.05)

                background = asyncio.create_task(stream())
            elif case == "silent":
                sim.set_faults(mute=True)
                background = asyncio.create_task(arm.read_joints())
            await asyncio.sleep(rng.uniform(0.1, 0.4))
            called = time.monotonic()
            try:
                await arm.abort()
            except AclError:
                unconfirmed += 1
            report = arm.last_abort
            assert report is not None
            written.append(1000.0 * (report.written_at - called))
            if case != "silent":
                got = await asyncio.to_thread(sim.wait_for, _ran_a_since(called), 2.0)
                at = _a_run_at(sim, called) if got else None
                if at is not None:
                    run.append(1000.0 * (at - called))
            if background is not None:
                background.cancel()
                await asyncio.gather(background, return_exceptions=True)
        sim.clear_faults()
        arm.clear_fault()
    result: dict[str, Any] = {"n": repeats, "unconfirmed": unconfirmed}
    for name, values in (("written_ms", written), ("run_ms", run)):
        if values:
            result[name] = {
                "median": _quantile(values, 0.5),
                "p99": _quantile(values, 0.99),
                "max": max(values),
                "n": len(values),
            }
    return result


#: ``--write-ahead``: the driver's ``write_ahead_bytes`` for every run (None: its default).
_WRITE_AHEAD: list[int] = []


def _config(**options: Any) -> DriverConfig:
    """A driver config with ``options`` (and ``--write-ahead``, when given)."""
    if _WRITE_AHEAD:
        options["write_ahead_bytes"] = _WRITE_AHEAD[0]
    return DriverConfig(**options)


ABORT_CASES = ("idle", "mid_exchange", "streaming", "silent", "garbling")


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    config = _config(baud=args.baud, tick_period_s=TICK_S, read_every=args.read_every)
    results: dict[str, Any] = {"paths": {}, "grip": {}, "abort": {}}
    sim_config = SimConfig(baud=args.baud, homing_s=0.2)
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in PATHS.items():
            link = Path(tmp) / f"scorbot-{name}"
            with SimController(sim_config, link=link) as sim:
                results["paths"][name] = await _stream(sim.port, path, args.ticks, config)
        with SimController(sim_config, link=Path(tmp) / "scorbot-grip") as sim:
            results["grip"] = await _grip_ticks(sim.port, config, args.grips)
        abort_config = config.model_copy(update={"timeout_s": 0.5})
        for i, case in enumerate(ABORT_CASES):
            with SimController(sim_config, link=Path(tmp) / f"scorbot-abort-{case}") as sim:
                results["abort"][case] = await _abort_case(
                    case, sim.port, sim, abort_config, args.aborts, seed=100 * i
                )
    return results


# --- faults: restarts, noise, the stop (``--faults``) --------------------------------------


def _norm_rad(config: DriverConfig, a: tuple[int, ...], b: tuple[int, ...]) -> float:
    """Joint-space distance (rad, Euclidean norm) between two count vectors."""
    qa = config.calibration.to_radians(a)
    qb = config.calibration.to_radians(b)
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(qa, qb, strict=True)))


def _leg(start: list[float], target: list[float], delta: float) -> list[list[float]]:
    """Waypoints from ``start`` to ``target``, each at most ``delta`` rad (norm) apart."""
    dist = math.sqrt(sum((t - s) ** 2 for s, t in zip(start, target, strict=True)))
    n = max(1, math.ceil(dist / delta))
    return [
        [s + (t - s) * k / n for s, t in zip(start, target, strict=True)] for k in (range(1, n + 1))
    ]


def _random_target(rng: random.Random) -> list[float]:
    """A pose well inside the emulator's joint limits (rad)."""
    spans = (40.0, 40.0, 40.0, 40.0, 60.0)
    mids = (0.0, 45.0, -30.0, 0.0, 0.0)
    return [math.radians(m + rng.uniform(-s, s)) for m, s in zip(mids, spans, strict=True)]


def _moves_after(sim: SimController, t0: float) -> list[tuple[float, tuple[int, ...]]]:
    return [(t, c) for t, c in sim.move_log() if t >= t0]


async def _tick_sleep(deadline: float) -> float:
    loop = asyncio.get_running_loop()
    deadline = max(deadline + TICK_S, loop.time())
    await asyncio.sleep(deadline - loop.time())
    return deadline


async def _noise_run(
    sim: SimController,
    rate: float,
    seconds: float,
    seed: int,
    delta: float,
    read_every_verifying: int = 4,
) -> dict[str, Any]:
    """Legs between random poses at ``rate`` garbling both ways for ``seconds``.

    A leg (a job's motion) is done when every waypoint call returned and the arm
    then stands within 1 degree of the leg's end; a call that raises holds the
    arm and fails the leg, as the service does. Every move the controller ran is
    checked against the waypoints asked for: a target nobody asked for is an
    unchecked move.
    """
    rng = random.Random(seed)
    config = _config(
        tick_period_s=TICK_S,
        timeout_s=1.0,
        connect_timeout_s=5.0,
        read_every_verifying=read_every_verifying,
    )
    intended: set[tuple[int, ...]] = set()
    legs = done = calls = failed_calls = late_ticks = 0
    latched: str | None = None
    latched_after_s: float | None = None
    errors: list[str] = []
    async with ScorbotDriver(sim.port, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()
        here = list((await arm.read_joints()).q)
        loop = asyncio.get_running_loop()
        sim.set_faults(garble_rate=rate, input_garble_rate=rate, seed=seed)
        t0 = time.monotonic()
        start = loop.time()
        deadline = loop.time()
        while loop.time() - start < seconds and latched is None:
            target = _random_target(rng)
            legs += 1
            ok = True
            for q in _leg(here, target, delta):
                intended.add(arm.calibration.to_counts(q))
                calls += 1
                try:
                    await arm.send_waypoint(q, TICK_S)
                except ArmFaulted as exc:
                    latched = f"{exc.fault.kind}: {exc.fault.detail}"
                    ok = False
                    break
                except AclError as exc:
                    failed_calls += 1
                    errors.append(str(exc)[:300])
                    ok = False
                    break
                here = q
                if loop.time() > deadline + TICK_S:
                    late_ticks += 1  # the call ended after the next tick was due
                deadline = await _tick_sleep(deadline)
            if latched is None and arm.fault is not None and arm.fault.latched:
                latched = f"{arm.fault.kind}: {arm.fault.detail}"
            if latched is not None:
                latched_after_s = loop.time() - start
                break
            if not ok:
                continue
            arrived = False
            for _ in range(15):  # hold at the end, as the service does, until it reads arrival
                try:
                    await arm.settle()
                    reading = await arm.read_joints()
                except AclError:
                    reading = None
                if reading is not None and max(
                    abs(a - b) for a, b in zip(reading.q, target, strict=True)
                ) < math.radians(1.0):
                    arrived = True
                    break
                with contextlib.suppress(AclError):
                    await arm.send_waypoint(target, TICK_S)
                deadline = await _tick_sleep(deadline)
            done += arrived
        with contextlib.suppress(AclError):
            await arm.settle()
        sim.clear_faults()
        stats = arm.stats
        moves = _moves_after(sim, t0)
    unchecked = sum(1 for _, c in moves if c not in intended)
    steps = [_norm_rad(config, a, b) / delta for (_, a), (_, b) in itertools.pairwise(moves)]
    return {
        "rate": rate,
        "seconds": seconds,
        "legs": legs,
        "legs_done": done,
        "calls": calls,
        "calls_failed": failed_calls,
        "moves_run": len(moves),
        "unchecked_moves": unchecked,
        "max_step_over_delta": max(steps, default=0.0),
        "unverified": stats.unverified,
        "resent_axes": stats.resent_axes,
        "unconfirmed_moves": stats.unconfirmed_moves,
        "reconnects": stats.reconnects,
        "timeouts": stats.timeouts,
        "garbled": stats.garbled,
        "latched": latched,
        "latched_after_s": latched_after_s,
        "errors": errors[:5],
        "call_s_mean": stats.mean_seconds,
        "call_s_max": stats.max_seconds,
        "ticks": stats.ticks,
        "bytes_in_per_call": stats.total_bytes_in / max(1, calls),
        "bytes_out_per_call": stats.total_bytes_out / max(1, calls),
        "bytes_in_mean": stats.mean_bytes_in,
        "bytes_out_mean": stats.mean_bytes_out,
        "bytes_in_max": stats.max_bytes_in,
        "over_budget_ticks": stats.over_budget_ticks,
        "slow_ticks": stats.slow_ticks,
        "late_ticks": late_ticks,
    }


async def _restart_trial(
    sim: SimController, arm: ScorbotDriver, rng: random.Random, variant: str, delta: float
) -> int:
    """One controller restart at a random byte of a streamed tick; returns the moves the
    controller ran after it and before a HOME, while an operator's reset without a home
    (clear_fault + servo on) lets the driver try to go on streaming."""
    loop = asyncio.get_running_loop()
    here = list((await arm.read_joints()).q)
    target = _random_target(rng)
    path = _leg(here, target, delta)
    cycle_at = rng.uniform(0.0, 2.0 * TICK_S)  # a random byte of the first two ticks
    cycled: list[float] = []

    def power_cycle() -> None:
        if variant == "banner_lost":
            sim.drop_next(b"SYSTEM READY!")
        cycled.append(time.monotonic())
        sim.power_cycle()

    handle = loop.call_later(cycle_at, power_cycle)
    deadline = loop.time()
    try:
        for k, q in enumerate(path[:12]):
            try:
                await arm.send_waypoint(q, TICK_S)
            except AclError:
                if cycled and arm.fault is not None:
                    arm.clear_fault()  # a careless reset: no home
                    with contextlib.suppress(AclError):
                        await arm.servo(True)
            if k == 8 and not cycled:
                power_cycle()
            deadline = await _tick_sleep(deadline)
        with contextlib.suppress(AclError):
            await arm.settle()
    finally:
        handle.cancel()
    t_cycle = cycled[0]
    homes = [t for t, c in sim.command_log() if c == "HOME" and t >= t_cycle]
    end = homes[0] if homes else math.inf
    before_home = sum(1 for t, _ in _moves_after(sim, t_cycle) if t < end)
    # the operator's reset with a home, for the next trial
    for _ in range(10):
        arm.clear_fault()
        try:
            await arm.servo(True)
            await arm.home()
            break
        except AclError:
            await asyncio.sleep(0.1)
    return before_home


async def _restarts(sim: SimController, n: int, seed: int, delta: float) -> dict[str, Any]:
    rng = random.Random(seed)
    config = _config(tick_period_s=TICK_S, timeout_s=1.0, connect_timeout_s=5.0)
    per_variant: dict[str, list[int]] = {"banner": [], "banner_lost": []}
    async with ScorbotDriver(sim.port, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()
        for i in range(n):
            variant = "banner" if i % 2 == 0 else "banner_lost"
            per_variant[variant].append(await _restart_trial(sim, arm, rng, variant, delta))
    return {
        v: {
            "trials": len(c),
            "moves_before_home": sum(c),
            "trials_with_moves": sum(x > 0 for x in c),
        }
        for v, c in per_variant.items()
    }


async def _stop_latency(
    sim: SimController, n: int, seed: int, rate: float, gap: bool
) -> dict[str, Any]:
    """E-stop -> ``A`` run by the controller (its command log), while streaming.

    ``gap``: the line is unplugged first; the abort is called in the gap (it is owed),
    the line comes back after 0.1-0.3 s and a connect is tried every 20 ms (as the
    service's owed-abort courier does): the latency is from the line's return.
    """
    rng = random.Random(seed)
    config = _config(tick_period_s=TICK_S, timeout_s=0.5, connect_timeout_s=5.0)
    latencies: list[float] = []
    lost = 0
    async with ScorbotDriver(sim.port, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.home()
        sim.set_faults(garble_rate=rate, input_garble_rate=rate, seed=seed)
        for _ in range(n):
            here = list((await _read_retry(arm)).q)
            path = _leg(here, _random_target(rng), 0.05)

            async def stream(path: list[list[float]] = path) -> None:
                for q in path:
                    await arm.send_waypoint(q, TICK_S)
                    await asyncio.sleep(TICK_S)

            task = asyncio.create_task(stream(), name="bench-stream")
            await asyncio.sleep(rng.uniform(0.3, 0.9))
            if gap:
                sim.unplug()
                await asyncio.sleep(0.02)
                with contextlib.suppress(AclError):
                    await arm.abort()  # owed: nothing can be written
                await asyncio.sleep(rng.uniform(0.1, 0.3))
                sim.replug()
                t_from = time.monotonic()
                for _ in range(200):
                    try:
                        await arm.connect()
                        break
                    except AclError:
                        await asyncio.sleep(0.02)
            else:
                t_from = time.monotonic()
                with contextlib.suppress(AclError):
                    await arm.abort()
            with contextlib.suppress(AclError, asyncio.CancelledError):
                task.cancel()
                await task
            await asyncio.to_thread(sim.wait_for, _ran_a_since(t_from), 3.0)
            ran = _a_run_at(sim, t_from)
            if ran is None:
                lost += 1
            else:
                latencies.append(1000.0 * (ran - t_from))
            arm.clear_fault()
            with contextlib.suppress(AclError):
                await arm.servo(True)
        sim.clear_faults()
    return {"n": n, "lost": lost, **(_triples_ms(latencies) if latencies else {})}


async def _stop_latency_link(sim: SimController, n: int, seed: int) -> dict[str, Any]:
    """The e-stop through the service's own path (``ArmLink`` over ``AclArm``) after an
    outage: the cable is pulled while streaming, the e-stop comes in the gap (half the
    trials before the service tried to reconnect -- the dead arm is still its arm --,
    half after its reconnect failed), the line comes back 0.1-0.3 s later while the
    service's reconnect backs off. The latency is from the line's return to ``A`` run
    by the controller (its command log)."""
    import numpy as np

    from spp_service.service.acl_arm import AclArm
    from spp_service.service.arm import ArmFaultError
    from spp_service.service.arm_link import ArmLink
    from spp_service.service.config import SerialConfig

    rng = random.Random(seed)
    serial = SerialConfig(port=sim.port, timeout_s=0.5)
    link = ArmLink(lambda: AclArm(serial, TICK_S))
    latencies: list[float] = []
    lost = 0
    async with asyncio.TaskGroup() as tasks:
        await link.connect(servo_on=True, home=True)
        for k in range(n):
            reading = await link.exchange(lambda arm: arm.read())
            assert reading is not None
            path = _leg([float(v) for v in reading.q], _random_target(rng), 0.05)

            async def stream(path: list[list[float]] = path) -> None:
                for q in path:
                    await link.exchange(lambda arm, q=q: arm.move(np.asarray(q), TICK_S))
                    await asyncio.sleep(TICK_S)

            async def reconnect() -> None:  # the service's reconnect, backing off
                while True:
                    try:
                        await link.connect(servo_on=False, home=False)
                        return
                    except ArmFaultError:
                        await asyncio.sleep(0.2)

            streamer = asyncio.create_task(stream(), name="bench-stream")
            await asyncio.sleep(rng.uniform(0.3, 0.9))
            sim.unplug()
            await asyncio.sleep(0.02)
            reconnecting: asyncio.Task[None] | None = None
            if k % 2:
                reconnecting = asyncio.create_task(reconnect(), name="bench-reconnect")
                await asyncio.sleep(0.03)
            link.abort_soon(tasks, "bench e-stop", lambda r: None, lambda e: None)
            await asyncio.sleep(rng.uniform(0.1, 0.3))
            sim.replug()
            t_from = time.monotonic()
            await asyncio.to_thread(sim.wait_for, _ran_a_since(t_from), 3.0)
            ran = _a_run_at(sim, t_from)
            if ran is None:
                lost += 1
            else:
                latencies.append(1000.0 * (ran - t_from))
            for task in (streamer, reconnecting):
                if task is not None:
                    task.cancel()
                    with contextlib.suppress(ArmFaultError, asyncio.CancelledError):
                        await task
            for _ in range(100):
                if not link.aborting:
                    break
                await asyncio.sleep(0.02)
            await link.connect(servo_on=True, home=False)  # an operator's reset
        await link.close()
    return {"n": n, "lost": lost, **(_triples_ms(latencies) if latencies else {})}


async def _read_retry(arm: ScorbotDriver) -> Any:
    for _ in range(10):
        try:
            return await arm.read_joints()
        except AclError:
            await asyncio.sleep(0.05)
    return await arm.read_joints()


def _triples_ms(values: list[float]) -> dict[str, float]:
    return {
        "p50": _quantile(values, 0.5),
        "p99": _quantile(values, 0.99),
        "max": max(values),
    }


async def _faults_main(args: argparse.Namespace) -> dict[str, Any]:
    sim_config = SimConfig(baud=args.baud, homing_s=0.05)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not args.only_stop:
            with SimController(sim_config, link=Path(tmp) / "scorbot-restarts") as sim:
                sim.wait_for(lambda s: s.idle, 5.0)
                results["restarts"] = await _restarts(sim, args.restarts, 1, args.delta)
        results["stop"] = {}
        for name, rate, gap in (
            ("healthy", 0.0, False),
            ("noisy_1pct", 0.01, False),
            ("after_gap", 0.0, True),
            ("gap_service", 0.0, True),
        ):
            with SimController(sim_config, link=Path(tmp) / f"scorbot-stop-{name}") as sim:
                sim.wait_for(lambda s: s.idle, 5.0)
                if name == "gap_service":
                    results["stop"][name] = await _stop_latency_link(sim, args.aborts, 11)
                else:
                    results["stop"][name] = await _stop_latency(sim, args.aborts, 7, rate, gap)
        if args.only_stop:
            return results
        results["noise"] = {}
        for rate in (0.01, 0.05):
            with SimController(sim_config, link=Path(tmp) / f"scorbot-noise-{rate}") as sim:
                sim.wait_for(lambda s: s.idle, 5.0)
                results["noise"][f"{rate:.0%}"] = await _noise_run(
                    sim, rate, 60.0 * args.noise_minutes, 3, args.delta
                )
    return results


def _print_faults(results: dict[str, Any], args: argparse.Namespace) -> None:
    print(
        f"restarts at a random byte of a streamed tick, then a reset without home "
        f"(Δ = {args.delta} rad):"
    )
    print(f"{'variant':<12} {'trials':>6} {'moves before home':>18} {'trials with moves':>18}")
    for name, r in results.get("restarts", {}).items():
        print(
            f"{name:<12} {r['trials']:>6} {r['moves_before_home']:>18} {r['trials_with_moves']:>18}"
        )
    print("\ne-stop -> A run by the controller (ms):")
    print(f"{'case':<12} {'n':>4} {'p50':>7} {'p99':>7} {'max':>7} {'lost':>5}")
    for name, r in results["stop"].items():
        cells = " ".join(f"{r[k]:>7.1f}" if k in r else f"{'-':>7}" for k in ("p50", "p99", "max"))
        print(f"{name:<12} {r['n']:>4} {cells} {r['lost']:>5}")
    if "noise" not in results:
        return
    print("\nnoise, garbling both ways (a leg = a job's motion between two random poses):")
    print(
        f"{'rate':<5} {'legs':>5} {'done':>5} {'calls':>6} {'failed':>6} {'moves':>6} "
        f"{'unchecked':>9} {'max step/Δ':>10} {'unverif':>7} {'resent':>6} {'unconf':>6} "
        f"{'reconn':>6}  latched"
    )
    for name, r in results["noise"].items():
        latched = (
            "-"
            if r["latched"] is None
            else (f"after {r['latched_after_s']:.1f} s: {r['latched'][:60]}")
        )
        print(
            f"{name:<5} {r['legs']:>5} {r['legs_done']:>5} {r['calls']:>6} "
            f"{r['calls_failed']:>6} {r['moves_run']:>6} {r['unchecked_moves']:>9} "
            f"{r['max_step_over_delta']:>10.2f} {r['unverified']:>7} {r['resent_axes']:>6} "
            f"{r['unconfirmed_moves']:>6} {r['reconnects']:>6}  {latched}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=50, help="ticks per path, 2..250 (default 50)")
    parser.add_argument("--baud", type=int, default=9600, help="line rate (default 9600)")
    parser.add_argument("--read-every", type=int, default=2, help="LISTPV every n-th tick")
    parser.add_argument("--grips", type=int, default=10, help="grip ticks of each kind")
    parser.add_argument("--aborts", type=int, default=20, help="aborts per case (default 20)")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument(
        "--faults",
        action="store_true",
        help="instead: restarts, the stop with a healthy line and after a gap, and noise",
    )
    parser.add_argument("--restarts", type=int, default=200, help="--faults: restarts")
    parser.add_argument(
        "--noise-minutes", type=float, default=2.0, help="--faults: minutes per noise level"
    )
    parser.add_argument("--delta", type=float, default=0.05, help="--faults: Δ per tick (rad)")
    parser.add_argument(
        "--only-stop", action="store_true", help="--faults: only the e-stop latency cases"
    )
    parser.add_argument(
        "--write-ahead",
        type=int,
        default=None,
        help="the driver's write_ahead_bytes (default: the driver's default)",
    )
    args = parser.parse_args()
    if args.write_ahead is not None:
        _WRITE_AHEAD.append(args.write_ahead)
    if args.faults:
        faults = asyncio.run(_faults_main(args))
        if args.json:
            print(json.dumps(faults))
        else:
            _print_faults(faults, args)
        return 0
    if not 2 <= args.ticks <= 250:
        parser.error(f"--ticks {args.ticks} must be within 2..250 (the driver keeps 250 ticks)")
    results = asyncio.run(_main(args))
    if args.json:
        print(json.dumps({"baud": args.baud, "tick_s": TICK_S, **results}))
        return 0
    paths = results["paths"]
    any_path = next(iter(paths.values()))
    print(
        f"baud {args.baud}, tick {TICK_S} s: capacity {any_path['capacity_bytes_per_tick']:.0f} "
        f"bytes/tick each way, budget (80 %) {any_path['budget_bytes_per_tick']:.1f}; "
        f"LISTPV every {args.read_every} ticks"
    )
    header = (
        f"{'path':<12} {'ticks':>5} {'out mean':>9} {'out max':>8} {'in mean':>8} "
        f"{'in max':>7} {'s mean':>7} {'s max':>6} {'s max read':>10} {'s max other':>11} "
        f"{'line s max':>10} {'over':>5}"
    )
    print(header)
    for name, r in paths.items():
        print(
            f"{name:<12} {r['ticks']:>5} {r['bytes_out_mean']:>9.1f} {r['bytes_out_max']:>8} "
            f"{r['bytes_in_mean']:>8.1f} {r['bytes_in_max']:>7} {r['seconds_mean']:>7.3f} "
            f"{r['seconds_max']:>6.3f} {r['seconds_max_read_ticks']:>10.3f} "
            f"{r['seconds_max_other_ticks']:>11.3f} {r['line_s_max']:>10.3f} "
            f"{r['over_budget_ticks']:>5}"
        )
    print("\ngrip ticks (read the joints, then the gripper):")
    print(
        f"{'kind':<20} {'n':>3} {'out max':>8} {'in max':>7} {'both max':>9} {'s med':>6} "
        f"{'s max':>6}"
    )
    for name, g in results["grip"].items():
        print(
            f"{name:<20} {g['n']:>3} {g['bytes_out_max']:>8} {g['bytes_in_max']:>7} "
            f"{g['bytes_both_max']:>9} {g['seconds_median']:>6.3f} {g['seconds_max']:>6.3f}"
        )
    print("\nabort latency (ms): call -> A written to the port | call -> A run by the controller")
    print(
        f"{'case':<13} {'n':>3} {'wr med':>7} {'wr p99':>7} {'wr max':>7} {'run med':>8} "
        f"{'run p99':>8} {'run max':>8} {'unconf':>6}"
    )
    for name, a in results["abort"].items():
        w = a.get("written_ms", {})
        r = a.get("run_ms", {})

        def cell(d: dict[str, float], key: str, width: int) -> str:
            return f"{d[key]:>{width}.1f}" if key in d else f"{'-':>{width}}"

        print(
            f"{name:<13} {a['n']:>3} {cell(w, 'median', 7)} {cell(w, 'p99', 7)} "
            f"{cell(w, 'max', 7)} {cell(r, 'median', 8)} {cell(r, 'p99', 8)} "
            f"{cell(r, 'max', 8)} {a['unconfirmed']:>6}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
