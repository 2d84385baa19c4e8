"""Intake cannot starve the tick: 200 valid job requests a second (four queriers of
50/s each, within the per-querier rate, each on its own identity key), a real
0.2 s tick, a real emulated controller and real Zenoh on loopback. Every request
is answered (accepted, busy or queue_full) and an e-stop put in the middle of
the flood holds the arm at once. That the tick never waits on intake or the
journal is the controller's property, tested without a clock in
test_controller.py; the slow 20 s run here also asks for no overrun at all."""

from __future__ import annotations

import asyncio
import json
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.model.cell import load_cell
from spp_service.service.build import build_service
from spp_service.service.config import parse_config
from spp_service.wire import messages as m

CELL = "t"
BAUD = 115200
RATE_PER_S = 200
QUERIERS = 4


#: The flooding querier: its own process (as a hostile client is), paced by its clock.
#: argv: endpoint, key, rate per s, seconds, queriers. Prints the count of each answer.
_FLOOD = """
import json, sys, threading, time, zenoh
from spp_service.wire.zenoh_config import session_config
endpoint, key = sys.argv[1], sys.argv[2]
rate, seconds, queriers = float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
conf = session_config("peer", connect=[endpoint])
codes, lock, sent = {}, threading.Lock(), 0
def on_reply(reply):
    err = reply.err
    code = "ok" if err is None else json.loads(err.payload.to_bytes())["error"]
    with lock:
        codes[code] = codes.get(code, 0) + 1
with zenoh.open(conf) as session:
    time.sleep(0.5)
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        delay = start + sent / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pick, place = ("L2", "L1") if sent % 2 else ("L1", "L2")
        doc = {"job_id": f"flood-{sent}", "pick": pick, "place": place}
        session.get(f"{key}/querier-{sent % queriers}", on_reply,
                    payload=json.dumps(doc).encode(), timeout=30.0)
        sent += 1
    deadline = time.monotonic() + 30
    while sum(codes.values()) < sent and time.monotonic() < deadline:
        time.sleep(0.05)
    print(json.dumps({"sent": sent, "codes": codes}))
"""


async def _tick(session: zenoh.Session) -> m.TickStats:
    """The tick statistics of the status reply (read alone: with a long queue the whole
    reply is larger than a reader's payload limit)."""

    def get() -> list[zenoh.Reply]:
        return list(session.get(m.status_key(CELL, "r1"), timeout=10.0))

    replies = await asyncio.to_thread(get)
    assert replies and replies[0].ok is not None
    tick = json.loads(replies[0].ok.payload.to_bytes())["tick"]
    return m.TickStats.model_validate(tick)


def _stands_at_its_command(last: list[m.RobotState]) -> bool:
    """Three states with one command, the arm within 0.05 rad of it."""
    if not last[0].q_cmd == last[1].q_cmd == last[2].q_cmd:
        return False
    return float(np.max(np.abs(np.subtract(last[-1].q, last[-1].q_cmd)))) < 0.05


async def _flood(
    tmp_path: Path,
    endpoint: str,
    client: Callable[[str], Awaitable[zenoh.Session]],
    seconds: float,
    strict_timing: bool,
) -> None:
    cell = load_cell("paper-1.1")
    a, b, c, d, e = (float(x) for x in np.degrees(cell.spot("r1", "L1")))
    sim_config = SimConfig(baud=BAUD, homing_s=0.2, initial_deg=(a, b, c, d, e))
    data: dict[str, Any] = {
        "robot": "r1",
        "state_dir": str(tmp_path / "state"),
        "cell": {"name": CELL, "layout": "paper-1.1"},
        "serial": {"port": "", "baud": BAUD},
        "zenoh": {"mode": "peer", "listen": [endpoint], "multicast_scouting": False},
        "planner": {"delta_rad": 0.1},
    }
    with SimController(sim_config, link=tmp_path / "scorbot") as sim:
        data["serial"]["port"] = sim.port
        service = build_service(parse_config(data))
        task = asyncio.create_task(service.run())
        try:
            async with asyncio.timeout(30):
                await service.ready.wait()
            session = await client(endpoint)
            states: asyncio.Queue[m.RobotState] = asyncio.Queue()
            loop = asyncio.get_running_loop()

            def on_state(sample: zenoh.Sample) -> None:
                state = m.decode(m.RobotState, sample.payload.to_bytes())
                loop.call_soon_threadsafe(states.put_nowait, state)

            sub = session.declare_subscriber(m.state_key(CELL, "r1"), on_state)
            # warm up: a first job moves (the planner's first steps are the slowest)
            warm = {"job_id": "warm-up", "pick": "L1", "place": "L2"}
            await asyncio.to_thread(
                lambda: list(session.get(m.jobs_key(CELL, "r1"), payload=json.dumps(warm).encode()))
            )
            async with asyncio.timeout(30):
                moving = 0
                while moving < 5:
                    moving += (await states.get()).mode is m.Mode.MOVING
            before = await _tick(session)
            flood = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                _FLOOD,
                endpoint,
                m.jobs_key(CELL, "r1"),
                str(RATE_PER_S),
                str(seconds + 2.0),
                str(QUERIERS),
                stdout=asyncio.subprocess.PIPE,
            )
            try:
                # the flood runs for ``seconds`` (after its session is up), then the e-stop
                await asyncio.sleep(seconds + 0.5)
                during = await _tick(session)
                put = m.EStop(engage=True, reason="in the middle of the flood")
                session.put(m.estop_key(CELL), m.encode(put), encoding=m.ENCODING)
                async with asyncio.timeout(10):
                    while (await states.get()).mode is not m.Mode.ESTOPPED:
                        pass
                    # from then on no motion is commanded: once the abort is through
                    # and the position confirmed (however long a loaded machine takes),
                    # the command is where the arm stopped, and stays there
                    later = [await states.get() for _ in range(3)]
                    while not _stands_at_its_command(later[-3:]):
                        later.append(await states.get())
                    assert all(s.mode is m.Mode.ESTOPPED for s in later)
                async with asyncio.timeout(60):
                    out, _ = await flood.communicate()
            finally:
                if flood.returncode is None:
                    flood.kill()
                    await flood.wait()
            report = json.loads(out)
            print(f"flood: {report}, ticks {before} -> {during}")
            codes: dict[str, int] = report["codes"]
            sub.undeclare()  # type: ignore[no-untyped-call]
            # the flooder's own pace is the machine's: only the strict run asks for it
            assert report["sent"] >= (RATE_PER_S * seconds if strict_timing else 1)
            assert sum(codes.values()) == report["sent"], report
            assert codes.get("ok", 0) > 0 and set(codes) <= {"ok", "busy", "queue_full"}, codes
            if strict_timing:
                ticks = during.ticks - before.ticks
                assert ticks >= seconds / 0.2 * 0.95
                assert during.overruns == before.overruns, during
        finally:
            service.request_stop()
            async with asyncio.timeout(30):
                await task


async def test_a_short_flood_is_answered_and_an_estop_in_it_holds_the_arm(
    tmp_path: Path, endpoint: str, client: Callable[[str], Awaitable[zenoh.Session]]
) -> None:
    await _flood(tmp_path, endpoint, client, seconds=3.0, strict_timing=False)


@pytest.mark.slow
async def test_twenty_seconds_of_flood_leave_the_tick_on_time(
    tmp_path: Path, endpoint: str, client: Callable[[str], Awaitable[zenoh.Session]]
) -> None:
    await _flood(tmp_path, endpoint, client, seconds=20.0, strict_timing=True)
