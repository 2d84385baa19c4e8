"""A soak of one robot service on a noisy, failing serial line, measured on the line itself.

One robot service (robot r1 of the paper's cell, real 0.2 s tick, 9600 baud,
Δ = ``--delta`` rad) runs in this process on the emulated controller (its pty
directly); an operator Zenoh session keeps jobs queued, puts e-stops and
resets. The measurement is the emulator's tap (:meth:`SimController.trace`:
every move the controller queued with where the arm stood, every ``A`` run,
every homing, every power-up), not the service's own view. Phases, each as
long as its option says:

1. ``noise`` (``--noise-s`` per rate of ``--rates``, default 1 % and 5 %): the
   given share of bytes garbled in both directions while jobs run. Jobs done
   and failed, tick overruns (the tick's own work: the service's tick clock), the
   line's lateness (waypoints that waited for the line, ticks held with the line
   full, waypoints never sent), the service's mode
   and fault at the end, and how many ``A`` the controller heard after the
   fault latched (each open of the line writes ``A`` first: a reconnect loop
   shows as many).
2. ``restarts`` (``--restarts``): while a job moves, at a random moment, the
   controller is power-cycled (its banner delivered or lost, its points kept
   or lost) or its cable pulled and put back (an e-stop put in the gap); line
   faults at random byte positions (drops, garbles, repeats both ways, at
   ``--fault-rate``) run throughout. A careless reset without home is tried
   after each power cycle, then a reset with home. Counted: moves the
   controller queued after a power-up and before its next homing (must be 0).
3. ``estop`` (``--estops``): e-stop put -> ``A`` run by the controller while a
   job moves on a healthy line, and line back -> ``A`` for an e-stop put
   while the cable was out.

Over every phase: each move the controller queued whose target lies more
than Δ from the previous move's target is *unchecked* unless it was queued
with the arm standing and within Δ of where the arm stood (a restart from a
confirmed position); an abort or a power-up in between makes the next move
a restart. Usage::

    .venv/bin/python benchmarks/bench_noise.py [--noise-s 300] [--rates 0.01,0.05]
        [--restarts 1000] [--estops 40] [--fault-rate 0.002] [--nice -10] [--json]

Numbers only, no pass/fail; on a shared machine the timings are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from sim_backend import SimConfig, SimController, TraceEvent
from spp_service.cli.common import configure_logging
from spp_service.cli.service import SWITCH_INTERVAL_S
from spp_service.model.cell import load_cell
from spp_service.service.build import build_service
from spp_service.service.config import parse_config
from spp_service.wire import messages as m

CELL = "soak"
_VERBS = frozenset({"SETPV", "MOVE", "A", "NOECHO", "CON", "COFF", "HOME", "DIMP", "OPEN", "CLOSE"})
BAUD = 9600


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _quantiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    ms = np.asarray(values) * 1e3
    return {
        "n": len(values),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def unchecked_steps(
    events: list[TraceEvent],
    to_radians: Callable[[tuple[float, ...]], tuple[float, ...]],
    delta: float,
) -> dict[str, Any]:
    """Moves more than ``delta`` (joint-space norm, rad) from the previous move's target
    that were not queued with the arm standing within ``delta`` of its position."""
    limit = delta * 1.001 + 1e-4
    previous: tuple[float, ...] | None = None
    unchecked = restarts_checked = moves = 0
    worst = 0.0
    where: list[dict[str, Any]] = []  # each unchecked move: when, how far, the arm standing
    for event in events:
        if event.kind in ("abort", "power_up"):
            previous = None  # the arm stopped where it was: the next move restarts
            continue
        if event.kind != "move":
            continue
        moves += 1
        target = to_radians(tuple(float(c) for c in event.target))
        if previous is not None:
            step = math.dist(target, previous)
            worst = max(worst, step)
        else:
            step = math.inf
        if step > limit:
            here = to_radians(event.position)
            if event.standing and math.dist(target, here) <= limit:
                restarts_checked += 1
            else:
                unchecked += 1
                where.append(
                    {
                        "t": event.t,
                        "step_rad": step,
                        "from_arm_rad": math.dist(target, here),
                        "standing": event.standing,
                    }
                )
        previous = target
    return {
        "moves": moves,
        "unchecked": unchecked,
        "restarts_from_standing": restarts_checked,
        "max_step_rad": worst,
        "unchecked_at": where,
    }


def moves_before_home(events: list[TraceEvent]) -> int:
    """Moves queued after a power-up and before the next completed homing."""
    unhomed = False
    count = 0
    for event in events:
        if event.kind == "power_up":
            unhomed = True
        elif event.kind == "homed":
            unhomed = False
        elif event.kind == "move" and unhomed:
            count += 1
    return count


class Soak:
    """The service, the emulator, the operator's session."""

    def __init__(self, folder: Path, sim: SimController, delta: float) -> None:
        self.sim = sim
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        config = parse_config(
            {
                "robot": "r1",
                "state_dir": str(folder / "state"),
                "cell": {"name": CELL, "layout": "paper-1.1"},
                "serial": {"port": sim.port, "baud": BAUD, "home_on_start": True},
                "zenoh": {"mode": "peer", "listen": [self.endpoint]},
                "planner": {"delta_rad": delta},
            }
        )
        self.service = build_service(config)
        self.session: zenoh.Session | None = None
        self.loop = asyncio.get_running_loop()
        self.state: m.RobotState | None = None
        self.state_changed = asyncio.Event()
        self.done = 0
        self.failed = 0
        self.dispatched = 0
        self.failures: list[str] = []
        self.estop_put_at = 0.0

    async def start(self) -> asyncio.Task[None]:
        task = asyncio.create_task(self.service.run(), name="soak-service")
        await asyncio.wait_for(self.service.ready.wait(), 120)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = await asyncio.to_thread(zenoh.open, conf)

        def on_state(sample: zenoh.Sample) -> None:
            state = m.decode(m.RobotState, sample.payload.to_bytes())
            self.loop.call_soon_threadsafe(self._on_state, state)

        def on_event(sample: zenoh.Sample) -> None:
            event = m.decode(m.JobEvent, sample.payload.to_bytes())
            self.loop.call_soon_threadsafe(self._on_event, event)

        self.session.declare_subscriber(m.state_key(CELL, "r1"), on_state)
        self.session.declare_subscriber(m.events_key(CELL, "r1"), on_event)
        return task

    def _on_state(self, state: m.RobotState) -> None:
        self.state = state
        self.state_changed.set()

    def _on_event(self, event: m.JobEvent) -> None:
        if event.event is m.EventKind.DONE:
            self.done += 1
        elif event.event is m.EventKind.FAILED:
            self.failed += 1
            self.failures.append(str(event.detail)[:120])

    @property
    def mode(self) -> m.Mode | None:
        return None if self.state is None else self.state.mode

    async def wait_mode(self, predicate: Callable[[m.Mode | None], bool], wait_s: float) -> bool:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                while not predicate(self.mode):
                    self.state_changed.clear()
                    await self.state_changed.wait()
                return True
        return False

    async def dispatch(self, n: int) -> None:
        assert self.session is not None
        session = self.session

        def send() -> None:
            for _ in range(n):
                pick, place = ("L2", "L1") if self.dispatched % 2 else ("L1", "L2")
                doc = {"job_id": f"s-{self.dispatched}", "pick": pick, "place": place}
                self.dispatched += 1
                list(session.get(m.jobs_key(CELL, "r1"), payload=json.dumps(doc).encode()))

        await asyncio.to_thread(send)

    async def keep_queued(self, depth: int = 2) -> None:
        waiting = self.dispatched - self.done - self.failed
        if waiting < depth:
            await self.dispatch(depth - waiting)

    async def reset(self, home: bool) -> None:
        assert self.session is not None
        session = self.session
        doc = json.dumps({"reason": "soak", "home": home}).encode()
        await asyncio.to_thread(lambda: list(session.get(m.reset_key(CELL, "r1"), payload=doc)))

    def put_estop(self, engage: bool) -> None:
        assert self.session is not None
        self.estop_put_at = time.monotonic()
        self.session.put(
            m.estop_key(CELL), m.encode(m.EStop(engage=engage, reason="soak")), encoding=m.ENCODING
        )

    def overruns(self) -> int:
        stats = self.service.tick_stats
        return 0 if stats is None else stats.overruns

    def ticks(self) -> int:
        stats = self.service.tick_stats
        return 0 if stats is None else stats.ticks

    def line(self) -> dict[str, float]:
        """The line's lateness so far: waypoints that waited for the line, ticks that
        held because the line had one queued, waypoints never sent, the longest wait."""
        line, ctl = self.service.line_stats, self.service.controller.stats
        return {
            "waypoints_waited": line.waypoints_waited,
            "ticks_held": ctl.line_holds,
            "waypoints_unsent": ctl.waypoints_unsent,
            "waypoints_skipped": ctl.waypoints_skipped,
            "wait_s_max": round(line.wait_s_max, 3),
        }


def _first_abort(sim: SimController, since: float) -> float | None:
    return next((e.t for e in sim.trace(since) if e.kind == "abort"), None)


async def _wait_abort(sim: SimController, since: float, wait_s: float) -> float | None:
    def ran(s: SimController) -> bool:
        return _first_abort(s, since) is not None

    await asyncio.to_thread(sim.wait_for, ran, wait_s)
    return _first_abort(sim, since)


async def _recover(soak: Soak, home: bool = True) -> None:
    """Clear the line, release an e-stop, reset (with home) until the robot runs."""
    soak.sim.clear_faults()
    soak.put_estop(False)
    for _ in range(6):
        if soak.mode not in (m.Mode.FAULTED, m.Mode.ESTOPPED):
            return
        await soak.reset(home)
        await soak.wait_mode(lambda md: md not in (m.Mode.FAULTED, m.Mode.ESTOPPED), 20)


async def _noise(soak: Soak, rate: float, seconds: float, seed: int) -> dict[str, Any]:
    sim = soak.sim
    await _recover(soak)
    await soak.keep_queued()
    await soak.wait_mode(lambda md: md is m.Mode.MOVING, 60)
    done0, failed0, over0 = soak.done, soak.failed, soak.overruns()
    ticks0, line0 = soak.ticks(), soak.line()
    t0 = time.monotonic()
    sim.set_faults(garble_rate=rate, input_garble_rate=rate, seed=seed)
    latched_at: float | None = None
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        await soak.keep_queued()
        if latched_at is None and soak.mode is m.Mode.FAULTED:
            latched_at = time.monotonic()
        await asyncio.sleep(0.5)
    t1 = time.monotonic()
    sim.clear_faults()
    # what the controller heard per tick, by command (the last 2000 commands at most)
    heard = [c for t, c in sim.command_log() if t0 <= t <= t1]
    span_ticks = (t1 - max(t0, min((t for t, _ in sim.command_log()), default=t0))) / 0.2
    per_tick: dict[str, float] = {}
    for command in heard:
        words = command.split()
        if command == "LISTPV POSITION":
            verb = command
        elif len(words) == 2 and words[0] == "LISTPV" and words[1].startswith("W["):
            verb = "LISTPV W[..]"
        elif words[0] in _VERBS:
            verb = words[0]
        else:
            verb = "(garbled)"
        per_tick[verb] = per_tick.get(verb, 0.0) + 1.0 / max(1.0, span_ticks)
    aborts_after = (
        sum(1 for e in sim.trace(latched_at + 5.0) if e.kind == "abort")
        if latched_at is not None
        else None
    )
    result = {
        "rate": rate,
        "seconds": seconds,
        "jobs_done": soak.done - done0,
        "jobs_failed": soak.failed - failed0,
        "overruns": soak.overruns() - over0,
        "ticks": soak.ticks() - ticks0,
        "line": {k: (v if k == "wait_s_max" else v - line0[k]) for k, v in soak.line().items()},
        "mode_at_end": str(soak.mode),
        "fault_at_end": soak.service.fault,
        "faulted_after_s": None if latched_at is None else latched_at - t0,
        "aborts_heard_5s_after_fault": aborts_after,
        "failures": soak.failures[-3:],
        "commands_per_tick": {k: round(v, 2) for k, v in sorted(per_tick.items())},
        "t0": t0,
        "t1": t1,
    }
    await _recover(soak)
    return result


async def _restarts(soak: Soak, n: int, fault_rate: float, seed: int) -> dict[str, Any]:
    sim = soak.sim
    rng = random.Random(seed)
    t0 = time.monotonic()
    kinds: dict[str, int] = {}
    gap_latencies: list[float] = []
    lost_aborts = 0
    not_moving = 0
    await _recover(soak)
    for k in range(n):
        sim.set_faults(
            drop_rate=fault_rate,
            garble_rate=fault_rate,
            repeat_rate=fault_rate,
            input_drop_rate=fault_rate,
            input_garble_rate=fault_rate,
            input_repeat_rate=fault_rate,
            seed=seed + k,
        )
        await soak.keep_queued()
        if not await soak.wait_mode(lambda md: md is m.Mode.MOVING, 30):
            not_moving += 1
            await _recover(soak)
            continue
        await asyncio.sleep(rng.uniform(0.0, 1.5))
        kind = rng.choice(("power", "power_banner_lost", "power_points_kept", "cable"))
        kinds[kind] = kinds.get(kind, 0) + 1
        if kind == "cable":
            sim.unplug()
            await asyncio.sleep(rng.uniform(0.05, 0.3))
            soak.put_estop(True)
            await asyncio.sleep(rng.uniform(0.1, 0.4))
            sim.replug()
            back = time.monotonic()
            ran = await _wait_abort(sim, back, 3.0)
            if ran is None:
                lost_aborts += 1
            else:
                gap_latencies.append(ran - back)
            await _recover(soak, home=False)
            continue
        if kind == "power_banner_lost":
            sim.drop_next(b"SYSTEM READY!")
        sim.power_cycle(keep_points=kind == "power_points_kept")
        # the service must notice and hold; an operator's careless reset without home
        # must not make it move
        await soak.wait_mode(lambda md: md is m.Mode.FAULTED, 5.0)
        await soak.reset(home=False)
        await asyncio.sleep(rng.uniform(0.2, 1.0))
        await _recover(soak, home=True)
    sim.clear_faults()
    events = sim.trace(t0)
    return {
        "restarts": n,
        "kinds": kinds,
        "fault_rate": fault_rate,
        "moves_before_home": moves_before_home(events),
        "not_moving_before_trial": not_moving,
        "estop_after_gap": _quantiles(gap_latencies),
        "estop_after_gap_lost": lost_aborts,
        "t0": t0,
        "t1": time.monotonic(),
    }


async def _estops(soak: Soak, n: int, seed: int) -> dict[str, Any]:
    sim = soak.sim
    rng = random.Random(seed)
    healthy: list[float] = []
    gap: list[float] = []
    lost = 0
    await _recover(soak)
    for k in range(n):
        await soak.keep_queued()
        if not await soak.wait_mode(lambda md: md is m.Mode.MOVING, 30):
            await _recover(soak)
            continue
        await asyncio.sleep(rng.uniform(0.0, 0.6))
        if k % 2 == 0:
            soak.put_estop(True)
            start = soak.estop_put_at
            ran = await _wait_abort(sim, start, 3.0)
            (healthy.append(ran - start) if ran is not None else None)
        else:
            sim.unplug()
            await asyncio.sleep(rng.uniform(0.05, 0.3))
            soak.put_estop(True)
            await asyncio.sleep(rng.uniform(0.1, 0.4))
            sim.replug()
            start = time.monotonic()
            ran = await _wait_abort(sim, start, 3.0)
            (gap.append(ran - start) if ran is not None else None)
        lost += ran is None
        await soak.wait_mode(lambda md: md is m.Mode.ESTOPPED, 10)
        await _recover(soak, home=False)
    return {"healthy": _quantiles(healthy), "after_gap": _quantiles(gap), "lost": lost}


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    cell = load_cell("paper-1.1")
    a, b, c, d, e = (float(x) for x in np.degrees(cell.spot("r1", "L1")))
    niceness = os.getpriority(os.PRIO_PROCESS, 0)
    results: dict[str, Any] = {"delta_rad": args.delta, "niceness": niceness}
    with tempfile.TemporaryDirectory(prefix="bench-noise-") as tmp:
        sim_config = SimConfig(baud=BAUD, homing_s=0.2, initial_deg=(a, b, c, d, e))
        with SimController(sim_config, link=Path(tmp) / "scorbot") as sim:
            soak = Soak(Path(tmp), sim, args.delta)
            task = await soak.start()
            t_start = time.monotonic()
            try:
                await soak.dispatch(2)
                if args.estops:
                    results["estop"] = await _estops(soak, args.estops, 5)
                    print(json.dumps({"estop": results["estop"]}), flush=True)
                results["noise"] = {}
                for i, rate in enumerate(args.rates):
                    r = await _noise(soak, rate, args.noise_s, 100 + i)
                    results["noise"][f"{rate:.2%}"] = r
                    print(json.dumps({"noise": r}), flush=True)
                if args.restarts:
                    results["restarts"] = await _restarts(soak, args.restarts, args.fault_rate, 9)
                    print(json.dumps({"restarts": results["restarts"]}), flush=True)
            finally:
                soak.service.request_stop()
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(task, 30)
                if soak.session is not None:
                    soak.session.close()  # type: ignore[no-untyped-call]
            cal = sim.config.calibration

            def to_radians(counts: tuple[float, ...]) -> tuple[float, ...]:
                return tuple(cal.axis_radians(i + 1, v) for i, v in enumerate(counts))

            events = sim.trace(t_start)
            results["tap"] = {
                **unchecked_steps(events, to_radians, args.delta),
                "moves_before_home": moves_before_home(events),
                "jobs_done": soak.done,
                "jobs_failed": soak.failed,
                "jobs_dispatched": soak.dispatched,
                "seconds": time.monotonic() - t_start,
            }
            print(json.dumps({"tap": results["tap"]}), flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--delta", type=float, default=0.05, help="Δ, rad per tick")
    parser.add_argument("--noise-s", type=float, default=300.0, help="seconds per noise rate")
    parser.add_argument(
        "--rates",
        type=lambda s: [float(x) for x in s.split(",") if x],
        default=[0.01, 0.05],
        help="garbling rates, comma separated (default 0.01,0.05)",
    )
    parser.add_argument("--restarts", type=int, default=1000, help="restarts and cable pulls")
    parser.add_argument(
        "--fault-rate", type=float, default=0.002, help="drop/garble/repeat rate in restarts"
    )
    parser.add_argument("--estops", type=int, default=40, help="e-stops (half after a gap)")
    parser.add_argument("--json", action="store_true", help="print one JSON document at the end")
    parser.add_argument(
        "--nice",
        type=int,
        default=0,
        help="niceness of this process: the service (the unit's Nice= is -10) and the "
        "emulated controller, which stands for hardware that shares no core with the PC's "
        "other work (default 0)",
    )
    args = parser.parse_args(argv)
    # before any thread starts: Linux keeps a niceness per thread, and new ones inherit it
    os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    configure_logging(0)  # warnings on stderr: stdout carries the numbers
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # the service runs here as under `spp service`
    results = asyncio.run(_main(args))
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
