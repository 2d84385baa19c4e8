"""A secured live cell in other topologies than the full mesh: the e-stop through a router
and through a robot PC to a robot service in Zenoh client mode, and the hold on a ghost
stream counted in ticks.

Real services (in this process), each on an emulated controller on a pty, real Zenoh on
loopback with mutual TLS and the cell's access control. What the controller *ran* is
read from its command log; a hold is read from the robots' own states (their ``seq``
counts ticks), never from a clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import queue
import socket
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.cellrun.layout import robot_pki
from spp_service.model.cell import load_cell
from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.security.pki import Pki, Role
from spp_service.security.router import open_router, router_config
from spp_service.security.zenoh_security import ZenohSecurity
from spp_service.service.app import Service
from spp_service.service.build import build_service
from spp_service.service.config import parse_config
from spp_service.wire import messages as m

CELL = "topo"
BAUD = 115200
TICK_S = 0.2


def _tls() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tls/127.0.0.1:{sock.getsockname()[1]}"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    identities = [("op", Role.OPERATOR), ("router", Role.OBSERVER)]
    identities += [(r, Role.ROBOT) for r in ("r1", "r2", "r3")]
    return Pki.init(tmp_path_factory.mktemp("pki") / "cell", CELL, identities)


@dataclass
class Robot:
    service: Service
    sim: SimController
    endpoint: str | None

    def aborts_since(self, t0: float) -> list[float]:
        """When the controller ran ``A`` since monotonic time ``t0``."""
        return [t for t, line in self.sim.command_log() if t >= t0 and line == "A"]


@contextlib.asynccontextmanager
async def cell_of(
    tmp_path: Path, pki: Pki, zenoh_of: dict[str, dict[str, Any]]
) -> AsyncIterator[dict[str, Robot]]:
    """Services of the robots in ``zenoh_of`` (robot -> its ``[zenoh]`` table without the
    PKI, which each robot gets as its PC's copy), started in that order, each ready
    before the next starts; stopped at the end."""
    cell = load_cell("paper-1.1")
    robots: dict[str, Robot] = {}
    async with contextlib.AsyncExitStack() as stack:
        for rid, zconf in zenoh_of.items():
            start = np.degrees(cell.spot(rid, cell.placement(rid).tables[0]))
            sim = stack.enter_context(
                SimController(
                    SimConfig(baud=BAUD, homing_s=0.2, initial_deg=tuple(float(x) for x in start)),  # type: ignore[arg-type]
                    link=tmp_path / f"tty-{rid}",
                )
            )
            folder = robot_pki(pki.folder, rid, tmp_path / f"pki-{rid}")
            config = parse_config(
                {
                    "robot": rid,
                    "state_dir": str(tmp_path / f"state-{rid}"),
                    "cell": {"name": CELL, "layout": "paper-1.1"},
                    "serial": {"port": sim.port, "baud": BAUD, "timeout_s": 2.0},
                    "zenoh": {**zconf, "multicast_scouting": False, "pki_dir": str(folder)},
                    "tick": {"period_s": TICK_S},
                    "planner": {"delta_rad": 0.1},
                    "metrics": {"port": 0},
                }
            )
            service = build_service(config)
            task = asyncio.create_task(service.run())

            async def stop(service: Service = service, task: asyncio.Task[None] = task) -> None:
                service.request_stop()
                async with asyncio.timeout(30):
                    await task

            stack.push_async_callback(stop)
            listen = zconf.get("listen") or [None]
            robots[rid] = Robot(service, sim, listen[0])
            # in order: a client-mode robot needs the node it connects to listening
            async with asyncio.timeout(60):
                ready = asyncio.create_task(service.ready.wait())
                done, _ = await asyncio.wait([ready, task], return_when=asyncio.FIRST_COMPLETED)
                assert ready in done, f"{rid} ended before it was ready"
        yield robots


def _operator(pki: Pki, endpoint: str) -> OperatorClient:
    """Operator ``op`` in client mode on ``endpoint`` (as deploy/INSTALL.md sets it up)."""
    return OperatorClient(
        CELL,
        ConnectOptions(
            endpoints=(endpoint,), mode="client", timeout_s=3.0, pki=pki.folder, identity="op"
        ),
    )


async def _stop_reaches(robots: dict[str, Robot], operator: OperatorClient) -> None:
    """``spp estop on`` confirms every robot and each controller runs ``A``; ``off``
    releases every one."""

    def on() -> tuple[float, Any]:
        t0 = time.monotonic()
        return t0, operator.stop(True, "door open", 20.0)

    t0, result = await asyncio.to_thread(on)
    assert sorted(result.confirmed) == sorted(robots) and not result.missing, result
    for rid, robot in robots.items():
        assert robot.service.controller.estopped, rid

        def ran_abort(robot: Robot = robot) -> bool:
            return bool(robot.aborts_since(t0))

        assert await asyncio.to_thread(robot.sim.wait_for, lambda _s: ran_abort(), 10.0), rid
    result = await asyncio.to_thread(operator.stop, False, None, 20.0)
    assert sorted(result.confirmed) == sorted(robots), result
    assert not any(r.service.controller.estopped for r in robots.values())


async def test_the_stop_reaches_a_client_mode_robot_behind_the_router(
    tmp_path: Path, pki: Pki
) -> None:
    """``spp router`` with the cell's TLS and access control; r1 and r2 in client mode
    behind it, the operator too: ``spp estop on`` stops both, ``off`` releases both."""
    hub = _tls()
    router = await asyncio.to_thread(
        open_router, router_config(CELL, [hub], pki_dir=pki.folder, identity="router")
    )
    try:
        client = {"mode": "client", "listen": [], "connect": [hub]}
        async with cell_of(tmp_path, pki, {"r1": client, "r2": client}) as robots:
            with _operator(pki, hub) as operator:
                await _stop_reaches(robots, operator)
    finally:
        await asyncio.to_thread(router.close)


async def test_the_stop_reaches_a_client_mode_robot_through_a_robot_pc(
    tmp_path: Path, pki: Pki
) -> None:
    """The operator in client mode on r1's PC (deploy/INSTALL.md); r2's service in client
    mode on the same PC: the put reaches r1, r1's relay and r1's routing reach r2."""
    r1_ep = _tls()
    zenoh_of = {
        "r1": {"mode": "peer", "listen": [r1_ep], "connect": []},
        "r2": {"mode": "client", "listen": [], "connect": [r1_ep]},
    }
    async with cell_of(tmp_path, pki, zenoh_of) as robots:
        with _operator(pki, r1_ep) as operator:
            await _stop_reaches(robots, operator)


def _ghost_session(pki: Pki, endpoints: list[str]) -> zenoh.Session:
    """r1's stolen key on another PC: a peer session with r1's identity."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    ZenohSecurity(pki.folder, "r1", CELL).apply(conf)
    return zenoh.open(conf)


def ticks_to_hold(
    states: list[m.RobotState], alarm_stamp: float
) -> tuple[int | None, list[str], int]:
    """From a robot's states: how many ticks after the last state stamped before
    ``alarm_stamp`` it first held (mode ``holding``, or a tick that commands nothing
    new: its ``q_cmd`` is the one before; 1: the very next tick), the modes from then
    on, and how many of those states commanded a ``q_cmd`` other than the last one
    before ``alarm_stamp``."""
    before = [s for s in states if s.stamp <= alarm_stamp]
    after = [s for s in states if s.stamp > alarm_stamp]
    modes = [s.mode.value for s in after]
    if not before:
        return None, modes, 0
    last = before[-1].q_cmd
    held = next((s for s in after if s.mode is m.Mode.HOLDING or s.q_cmd == last), None)
    moved = sum(s.q_cmd != last for s in after)
    return (held.seq - before[-1].seq if held else None), modes, moved


async def test_a_ghost_of_r1_holds_r2_and_r3_at_their_next_tick(tmp_path: Path, pki: Pki) -> None:
    """A full secured mesh of r1, r2, r3; r2 and r3 move in a job; a second publisher of
    r1's state (r1's key, a pose 2.5 rad off the real one, the next seq): r2 and r3 each
    report ``peer_conflict`` naming r1 and their very next tick holds, and they go on
    holding while the ghost publishes."""
    eps = {r: _tls() for r in ("r1", "r2", "r3")}
    zenoh_of = {
        r: {"mode": "peer", "listen": [eps[r]], "connect": [eps[o] for o in eps if o < r]}
        for r in eps
    }
    layout = load_cell("paper-1.1")
    async with cell_of(tmp_path, pki, zenoh_of) as robots:
        states: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
        events: queue.SimpleQueue[m.JobEvent] = queue.SimpleQueue()
        op = OperatorClient(
            CELL,
            ConnectOptions(
                endpoints=tuple(eps.values()), mode="peer", pki=pki.folder, identity="op"
            ),
        )
        ghost: zenoh.Session | None = None
        with (
            op,
            op.subscribe_states(lambda s, _t: states.put(s)),
            op.subscribe_events(lambda e, _t: events.put(e)),
        ):

            def start_work() -> None:
                for rid in ("r2", "r3"):
                    a, b = layout.placement(rid).tables[:2]
                    op.dispatch(rid, a, b, job_id=f"work-{rid}")
                _, missing = op.wait_states(["r2", "r3"], lambda s: s.mode is m.Mode.MOVING, 60.0)
                assert missing == []

            await asyncio.to_thread(start_work)
            ghost = await asyncio.to_thread(_ghost_session, pki, [eps["r2"], eps["r3"]])
            try:
                real = robots["r1"].service.last_state
                assert real is not None
                turn = -2.5 if real.q[0] > 0 else 2.5
                alarms: dict[str, m.JobEvent] = {}
                first_put = time.time()
                async with asyncio.timeout(30):
                    while set(alarms) != {"r2", "r3"}:
                        real = robots["r1"].service.last_state
                        assert real is not None
                        q = (real.q[0] + turn, *real.q[1:])
                        forged = real.model_copy(
                            update={"seq": real.seq + 1, "stamp": time.time(), "q": q, "q_cmd": q}
                        )
                        ghost.put(m.state_key(CELL, "r1"), m.encode(forged))
                        await asyncio.sleep(TICK_S / 2)
                        while not events.empty():
                            e = events.get()
                            if e.event is m.EventKind.PEER_CONFLICT and e.robot not in alarms:
                                assert (e.detail or "").startswith("r1:"), e
                                alarms[e.robot] = e
                # go on publishing for five more ticks of the watchers
                for _ in range(10):
                    real = robots["r1"].service.last_state
                    assert real is not None
                    q = (real.q[0] + turn, *real.q[1:])
                    forged = real.model_copy(
                        update={"seq": real.seq + 1, "stamp": time.time(), "q": q, "q_cmd": q}
                    )
                    ghost.put(m.state_key(CELL, "r1"), m.encode(forged))
                    await asyncio.sleep(TICK_S / 2)
            finally:
                await asyncio.to_thread(ghost.close)
            seen: dict[str, list[m.RobotState]] = {"r2": [], "r3": []}
            while not states.empty():
                s = states.get()
                if s.robot in seen:
                    seen[s.robot].append(s)
        for rid in ("r2", "r3"):
            ticks, modes, moved = ticks_to_hold(seen[rid], alarms[rid].stamp)
            from_put, _, _ = ticks_to_hold(seen[rid], first_put)
            print(
                f"{rid}: held {ticks} tick(s) after the conflict was seen, {from_put} after "
                f"the ghost's first put; then {modes}"
            )
            # the very next tick commands nothing new, and nothing new is commanded after
            # (a tick at a table, settling or gripping, says moving but holds the arm)
            assert ticks == 1 and moved == 0, (rid, ticks, moved, modes)
            assert len(modes) >= 5 and modes[-1] == "holding", (rid, modes)


def test_ticks_to_hold_counts_from_the_last_tick_before_the_alarm() -> None:
    def state(seq: int, stamp: float, mode: m.Mode, x: float) -> m.RobotState:
        q = (x, 0.0, 0.0, 0.0, 0.0)
        return m.RobotState(robot="r2", seq=seq, stamp=stamp, q=q, q_cmd=q, mode=mode)

    moving, holding = m.Mode.MOVING, m.Mode.HOLDING
    run = [state(10, 1.0, moving, 0.0), state(11, 1.2, moving, 0.1), state(12, 1.4, holding, 0.1)]
    assert ticks_to_hold(run, 1.1) == (2, ["moving", "holding"], 2)
    assert ticks_to_hold(run, 1.3) == (1, ["holding"], 0)
    assert ticks_to_hold(run[:2], 1.1) == (None, ["moving"], 1)
    # a tick that says moving but commands the same pose holds
    still = [state(10, 1.0, moving, 0.0), state(11, 1.2, moving, 0.0), state(12, 1.4, holding, 0.0)]
    assert ticks_to_hold(still, 1.1) == (1, ["moving", "holding"], 0)
