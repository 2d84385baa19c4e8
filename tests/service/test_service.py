"""The live service end to end: a real emulated controller on a pty, real Zenoh on loopback.

Every test runs one ``Service`` (robot r1 of the paper's cell) in this
process on its own emulator and a loopback endpoint, plus a plain Zenoh
session in the role of an operator tool or a peer robot. Waits are on
events (states, events, replies), never on fixed sleeps.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from sim_backend.pty_controller import SimController
from spp_service.errors import ConfigError, ServiceError
from spp_service.model.cell import Cell, load_cell
from spp_service.service.acl_arm import AclArm
from spp_service.service.app import Service
from spp_service.service.build import build_service, load_parts
from spp_service.service.config import ServiceConfig
from spp_service.wire import messages as m
from spp_service.wire.zenoh_config import session_config

CELL = "t"  # the service_config fixture's cell
#: Allowance for a message to cross loopback Zenoh and reach the loop, s.
DELIVERY_S = 0.1


@pytest.fixture(scope="module")
def cell() -> Cell:
    return load_cell("paper-1.1")


@dataclass
class Observer:
    """A plain Zenoh session watching the cell: states and events of every robot."""

    session: zenoh.Session
    loop: asyncio.AbstractEventLoop
    states: asyncio.Queue[m.RobotState] = field(default_factory=asyncio.Queue)
    events: asyncio.Queue[m.JobEvent] = field(default_factory=asyncio.Queue)
    encodings: set[str] = field(default_factory=set)
    subscribers: list[Any] = field(default_factory=list)

    def start(self) -> None:
        def on_state(sample: zenoh.Sample) -> None:
            self.encodings.add(str(sample.encoding))
            state = m.decode(m.RobotState, sample.payload.to_bytes())
            self.loop.call_soon_threadsafe(self.states.put_nowait, state)

        def on_event(sample: zenoh.Sample) -> None:
            self.encodings.add(str(sample.encoding))
            event = m.decode(m.JobEvent, sample.payload.to_bytes())
            self.loop.call_soon_threadsafe(self.events.put_nowait, event)

        self.subscribers.append(self.session.declare_subscriber(m.all_states_key(CELL), on_state))
        self.subscribers.append(self.session.declare_subscriber(m.all_events_key(CELL), on_event))

    async def state(
        self, predicate: Callable[[m.RobotState], bool], wait_s: float = 30
    ) -> m.RobotState:
        async with asyncio.timeout(wait_s):
            while True:
                state = await self.states.get()
                if predicate(state):
                    return state

    async def event(
        self, predicate: Callable[[m.JobEvent], bool], wait_s: float = 60
    ) -> m.JobEvent:
        async with asyncio.timeout(wait_s):
            while True:
                event = await self.events.get()
                if predicate(event):
                    return event

    async def query(self, key: str, payload: bytes | None = None) -> zenoh.Reply:
        def ask() -> list[zenoh.Reply]:
            return list(self.session.get(key, payload=payload, timeout=10.0))

        replies = await asyncio.to_thread(ask)
        assert len(replies) == 1, replies
        return replies[0]

    async def job(self, payload: dict[str, Any] | bytes) -> tuple[bool, dict[str, Any]]:
        raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        reply = await self.query(m.jobs_key(CELL, "r1"), raw)
        if reply.ok is not None:
            assert str(reply.ok.encoding) == m.ENCODING
            return True, json.loads(reply.ok.payload.to_bytes())
        assert reply.err is not None
        assert str(reply.err.encoding) == m.ENCODING
        return False, json.loads(reply.err.payload.to_bytes())

    async def status(self) -> m.StatusReply:
        reply = await self.query(m.status_key(CELL, "r1"))
        assert reply.ok is not None
        return m.decode(m.StatusReply, reply.ok.payload.to_bytes())

    def put(self, key: str, message: m.BaseModel) -> None:
        self.session.put(key, m.encode(message), encoding=m.ENCODING)


@contextlib.asynccontextmanager
async def running(service: Service, check_tasks: bool = True) -> AsyncIterator[asyncio.Task[None]]:
    """Run ``service`` until the block ends, then stop it and check it ended cleanly
    (with ``check_tasks``: no task of it, or of anything else, is left behind)."""
    task = asyncio.create_task(service.run(), name="service-under-test")
    try:
        async with asyncio.timeout(30):
            ready = asyncio.create_task(service.ready.wait())
            done, _ = await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                ready.cancel()
                task.result()  # raises the startup error
        yield task
    finally:
        service.request_stop()
        async with asyncio.timeout(30):
            await task
    if check_tasks:
        others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        assert not [t.get_name() for t in others if not t.done()], others


@pytest.fixture
async def observer(
    endpoint: str, client: Callable[[str], Awaitable[zenoh.Session]]
) -> AsyncIterator[Callable[[], Awaitable[Observer]]]:
    made: list[Observer] = []

    async def make() -> Observer:
        obs = Observer(await client(endpoint), asyncio.get_running_loop())
        obs.start()
        made.append(obs)
        return obs

    yield make
    for obs in made:
        for sub in obs.subscribers:
            sub.undeclare()


def _near(a: Any, b: Any, tol: float = 0.02) -> bool:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) < tol


async def test_service_accepts_and_completes_a_job(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        async with running(service):
            obs = await observer()
            first = await obs.state(lambda s: s.robot == "r1" and s.mode is m.Mode.IDLE)
            ok, reply = await obs.job({"job_id": "j-1", "pick": "L2", "place": "L1"})
            assert ok and reply == {
                "accepted": True,
                "job_id": "j-1",
                "queued": 0,
                "status": "queued",
            }
            assert (await obs.event(lambda e: e.event is m.EventKind.ACCEPTED)).job_id == "j-1"
            started = await obs.event(lambda e: e.event is m.EventKind.STARTED)
            assert started.job_id == "j-1"
            moving = await obs.state(lambda s: s.mode is m.Mode.MOVING)
            assert moving.job == "j-1" and moving.problem is m.Problem.P1
            assert moving.strategy == "fold"
            status = await obs.status()
            assert status.active is not None and status.active.job_id == "j-1"
            done = await obs.event(lambda e: e.event in (m.EventKind.DONE, m.EventKind.FAILED))
            assert done.event is m.EventKind.DONE and done.job_id == "j-1"
            last = await obs.state(lambda s: s.mode is m.Mode.IDLE)
            assert last.seq > moving.seq > first.seq
            assert _near(sim.joint_radians(), cell.spot("r1", "L1"))
            status = await obs.status()
            assert status.active is None and status.queue == ()
            assert status.tick is not None and status.tick.ticks > 0
            # a retry of the finished job is accepted again and does not run again
            ok, again = await obs.job({"job_id": "j-1", "pick": "L2", "place": "L1"})
            assert ok and again["status"] == "done" and again["queued"] == 0
            assert obs.encodings == {m.ENCODING}


async def test_stop_requested_during_startup_ends_cleanly(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        task = asyncio.create_task(service.run())
        service.request_stop()
        async with asyncio.timeout(30):
            await task
        assert not service.ready.is_set()


async def test_startup_fails_clearly_without_a_controller(
    tmp_path: Path, endpoint: str, service_config: Callable[..., ServiceConfig]
) -> None:
    config = service_config(tmp_path, str(tmp_path / "no-such-port"), endpoint)
    with pytest.raises(ConfigError, match=r"serial\.port = .*no such device"):
        build_service(config)  # the preflight, before anything opens
    # a port that goes away after the preflight: the start fails naming it
    cell, chooser, params = load_parts(config, host=False)
    service = Service(
        config,
        cell,
        chooser,
        lambda: AclArm(config.serial, config.tick.period_s, cell.robot.angles),
        params,
    )
    with pytest.raises(ServiceError, match="no-such-port"):
        async with asyncio.timeout(30):
            await service.run()


async def test_malformed_requests_get_error_replies_and_ticking_goes_on(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        async with running(service):
            obs = await observer()
            before = await obs.state(lambda s: s.robot == "r1")
            cases: list[tuple[bytes, str, str]] = [
                (b"this is not json", "bad_json", "strict JSON"),
                (b"[1, 2, 3]", "bad_json", "object"),
                (b"", "bad_json", ""),
                (b'{"pick": 5, "place": "L1"}', "invalid", "pick"),
                (b'{"pick": "L2"}', "invalid", "place"),
                (b'{"pick": "L9", "place": "L1"}', "unknown_table", "L9"),
                (b'{"pick": "L3", "place": "L1"}', "unknown_table", "serves tables L1, L2"),
                (b'{"pick": "L2", "place": "L1", "job_id": "a/b"}', "invalid", "job_id"),
                (b'{"pick": "L2", "place": "L1", "job_id": NaN}', "bad_json", "NaN"),
                (b'{"pick": "L2", "place": "L1", "x": Infinity}', "bad_json", "Infinity"),
                (b'{"pick": "' + b"L" * 100_000 + b'", "place": "L1"}', "too_large", "limit"),
                (b"\xff\xfe\x00", "bad_json", "UTF-8"),
            ]
            for payload, code, needle in cases:
                ok, reply = await obs.job(payload)
                assert not ok, (payload[:40], reply)
                assert reply["error"] == code, (payload[:40], reply)
                assert needle in reply["detail"], (payload[:40], reply)
            # conflict: same id, other content
            estop = m.EStop(engage=True, reason="keep the arm still for this test")
            obs.put(m.estop_key(CELL), estop)
            await obs.state(lambda s: s.mode is m.Mode.ESTOPPED)
            ok, _ = await obs.job({"job_id": "same", "pick": "L2", "place": "L1"})
            assert ok
            ok, again = await obs.job({"job_id": "same", "pick": "L2", "place": "L1"})
            assert ok and again["queued"] == 0
            ok, conflict = await obs.job({"job_id": "same", "pick": "L1", "place": "L2"})
            assert not ok and conflict["error"] == "conflict"
            ok, auto = await obs.job({"pick": "L1", "place": "L2"})
            assert ok and auto["queued"] == 1 and auto["job_id"].startswith("r1-")
            # a malformed e-stop is ignored (logged), the latch holds
            obs.session.put(m.estop_key(CELL), b'{"engage": "no"}')
            after = await obs.state(lambda s: s.seq > before.seq + 3)
            assert after.mode is m.Mode.ESTOPPED
            status = await obs.status()
            assert [e.job_id for e in status.queue] == ["same", auto["job_id"]]
            assert status.estop


async def test_frozen_peer_makes_the_robot_hold(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        async with running(service):
            obs = await observer()
            # a peer r2 parked at its L3 spot, alive, publishing, then frozen
            token = obs.session.liveliness().declare_token(m.alive_key(CELL, "r2"))
            q2 = tuple(float(x) for x in cell.spot("r2", "L3"))

            def peer_state(seq: int) -> m.RobotState:
                return m.RobotState(
                    robot="r2",
                    seq=seq,
                    stamp=time.time(),  # peers take only states stamped about now
                    q=q2,
                    q_cmd=q2,
                    mode=m.Mode.IDLE,  # type: ignore[arg-type]
                )

            seq = 1
            obs.put(m.state_key(CELL, "r2"), peer_state(seq))
            ok, _ = await obs.job({"job_id": "h-1", "pick": "L2", "place": "L1"})
            assert ok
            # keep r2 fresh until r1 moves, then freeze it
            async with asyncio.timeout(30):
                while True:
                    seq += 1
                    obs.put(m.state_key(CELL, "r2"), peer_state(seq))
                    state = await obs.state(lambda s: s.robot == "r1")
                    if state.mode is m.Mode.MOVING:
                        break
            held = await obs.state(lambda s: s.robot == "r1" and s.mode is m.Mode.HOLDING)
            assert held.job == "h-1"
            assert held.q_cmd == (await obs.state(lambda s: s.robot == "r1")).q_cmd
            # the peer comes back: r1 carries on and finishes
            async with asyncio.timeout(60):
                while True:
                    seq += 1
                    obs.put(m.state_key(CELL, "r2"), peer_state(seq))
                    state = await obs.state(lambda s: s.robot == "r1")
                    if state.mode is m.Mode.IDLE:
                        break
            done = await obs.event(lambda e: e.event in (m.EventKind.DONE, m.EventKind.FAILED))
            assert done.event is m.EventKind.DONE
            token.undeclare()


async def test_gone_peer_is_a_stopped_obstacle(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        async with running(service):
            obs = await observer()
            # r2 parked at its spot on the shared table L2, then its token goes away
            token = obs.session.liveliness().declare_token(m.alive_key(CELL, "r2"))
            q2 = tuple(float(x) for x in cell.spot("r2", "L2"))
            parked = m.RobotState.model_validate(
                {
                    "robot": "r2",
                    "seq": 1,
                    "stamp": time.time(),
                    "q": q2,
                    "q_cmd": q2,
                    "mode": "idle",
                }
            )
            obs.put(m.state_key(CELL, "r2"), parked)
            await obs.state(lambda s: s.robot == "r1" and s.clearance is not None)
            token.undeclare()
            # r2's state grows old, but a gone peer does not make r1 hold: it is an obstacle
            ok, _ = await obs.job({"job_id": "g-1", "pick": "L2", "place": "L1"})
            assert ok
            seen: list[m.RobotState] = []

            def record(state: m.RobotState) -> bool:
                if state.robot == "r1" and state.job == "g-1":
                    seen.append(state)
                return state.robot == "r1" and state.job is None and bool(seen)

            await obs.state(record, wait_s=60)
            done = await obs.event(lambda e: e.event in (m.EventKind.DONE, m.EventKind.FAILED))
            assert done.event is m.EventKind.DONE
            # held for no peer (a slow line or an old reading may hold it a tick: not r2)
            assert service.controller.stats.peer_holds == 0
            assert any(s.mode is m.Mode.MOVING for s in seen)
            assert all(s.problem is m.Problem.P1 for s in seen if s.problem is not None)
            clearances = [s.clearance for s in seen if s.clearance is not None]
            assert clearances and min(clearances) > 0.0
            assert min(clearances) < 0.5  # r2's parked arm was near r1's path at L2


async def test_two_services_cross_at_a_shared_table_without_overlap(
    tmp_path: Path,
    endpoint: str,
    new_endpoint: Callable[[], str],
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    from spp_service.model.geometry import Capsules, capsule_clearance
    from spp_service.model.robot import capsules

    with (
        sim_controller(cell, tmp_path, "scorbot-r1", "r1", "L1") as sim1,
        sim_controller(cell, tmp_path, "scorbot-r2", "r2", "L3") as sim2,
    ):
        c1 = service_config(tmp_path, sim1.port, endpoint, "r1")
        c2 = service_config(tmp_path, sim2.port, new_endpoint(), "r2")
        c2 = c2.model_copy(update={"zenoh": c2.zenoh.model_copy(update={"connect": [endpoint]})})
        s1, s2 = build_service(c1), build_service(c2)
        async with running(s1), running(s2, check_tasks=False):
            obs = await observer()
            latest: dict[str, m.RobotState] = {}
            problems: set[m.Problem] = set()
            radii = np.asarray(cell.robot.radii_m)

            def geometry(state: m.RobotState) -> tuple[Any, Any]:
                place = cell.placement(state.robot)
                return capsules(cell.robot, np.asarray(place.base_m), place.yaw_rad, state.q)

            clearances: list[float] = []
            done: set[str] = set()
            assert (await obs.job({"job_id": "x-1", "pick": "L2", "place": "L1"}))[0]
            reply = await obs.query(
                m.jobs_key(CELL, "r2"),
                json.dumps({"job_id": "x-2", "pick": "L2", "place": "L3"}).encode(),
            )
            assert reply.ok is not None

            def watch(state: m.RobotState) -> bool:
                latest[state.robot] = state
                if state.problem is not None:
                    problems.add(state.problem)
                if {"r1", "r2"} <= set(latest):
                    a, b = geometry(latest["r1"]), geometry(latest["r2"])
                    other = Capsules(b[0], b[1], radii)
                    clearances.append(float(capsule_clearance(a[0], a[1], radii, other)))
                return False

            async def until_done() -> None:
                while len(done) < 2:
                    event = await obs.events.get()
                    if event.event in (m.EventKind.DONE, m.EventKind.FAILED):
                        assert event.event is m.EventKind.DONE, event
                        done.add(event.robot)

            watcher = asyncio.create_task(obs.state(watch, wait_s=90))
            try:
                async with asyncio.timeout(90):
                    await until_done()
            finally:
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await watcher
            assert done == {"r1", "r2"}
            assert clearances and min(clearances) > 0.0
            assert m.Problem.P2 in problems  # each saw the other moving


async def test_estop_engages_within_one_tick_keeps_queue_and_releases(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    # the real 0.2 s tick (with longer steps so that the jobs stay short)
    period = 0.2
    with sim_controller(cell, tmp_path) as sim:
        config = service_config(
            tmp_path, sim.port, endpoint, tick={"period_s": period}, planner={"delta_rad": 0.1}
        )
        service = build_service(config)
        async with running(service):
            obs = await observer()
            assert (await obs.job({"job_id": "e-1", "pick": "L2", "place": "L1"}))[0]
            assert (await obs.job({"job_id": "e-2", "pick": "L2", "place": "L1"}))[0]
            await obs.state(lambda s: s.mode is m.Mode.MOVING and s.job == "e-1")
            put_at = time.time()
            obs.put(m.estop_key(CELL), m.EStop(engage=True, reason="operator"))
            # within one tick of the put (plus delivery), and estopped from then on
            first = await obs.state(lambda s: s.mode is m.Mode.ESTOPPED)
            assert first.stamp <= put_at + period + DELIVERY_S
            later = await obs.state(lambda s: s.stamp > first.stamp + period)
            assert later.mode is m.Mode.ESTOPPED
            failed = await obs.event(lambda e: e.event is m.EventKind.FAILED)
            assert failed.job_id == "e-1" and failed.detail == "estop"
            # the arm stands still: the emulator's joints match what the robot reports
            assert sim.wait_for(lambda c: not c.state()["moving"], 5)
            still_at = time.time()
            stopped = await obs.state(lambda s: s.stamp > still_at + period)
            assert stopped.mode is m.Mode.ESTOPPED
            assert _near(sim.joint_radians(), stopped.q)
            status = await obs.status()
            assert status.estop and [e.job_id for e in status.queue] == ["e-2"]
            obs.put(m.estop_key(CELL), m.EStop(engage=False))
            # released; that the queued job then runs: tests/contract/test_zenoh_contract.py
            await obs.state(lambda s: s.mode is not m.Mode.ESTOPPED)


async def test_estop_is_taken_from_the_peers_at_start(
    tmp_path: Path,
    endpoint: str,
    new_endpoint: Callable[[], str],
    cell: Cell,
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    peer_estop = {"engage": True}

    def answerer(robot: str) -> Callable[[zenoh.Query], None]:
        q = tuple(float(x) for x in cell.spot(robot, "L3"))  # both serve L3

        def answer(query: zenoh.Query) -> None:
            state = m.RobotState.model_validate(
                {"robot": robot, "seq": 1, "stamp": 0.0, "q": q, "q_cmd": q, "mode": "idle"}
            )
            reply = m.StatusReply(
                state=state,
                active=None,
                queue=(),
                estop=peer_estop["engage"],
                estop_reason="door" if peer_estop["engage"] else None,
            )
            # the service asks robots/*/status/r1 (identity-bound): reply on our own key
            key = m.request_key(CELL, robot, "status", "r1")
            query.reply(key, m.encode(reply), encoding=m.ENCODING)

        return answer

    # the peers' PC: listens, answers status for r2 and r3 (the cell is estopped)
    peer_endpoint = new_endpoint()
    conf = session_config("peer", listen=[peer_endpoint])
    peer = await asyncio.to_thread(zenoh.open, conf)
    try:
        queryables = {
            robot: peer.declare_queryable(
                m.request_selector(CELL, robot, "status"), answerer(robot)
            )
            for robot in ("r2", "r3")
        }
        obs = Observer(peer, asyncio.get_running_loop())
        obs.start()
        with sim_controller(cell, tmp_path) as sim:
            config = service_config(
                tmp_path,
                sim.port,
                endpoint,
                zenoh={"listen": [endpoint], "connect": [peer_endpoint]},
            )

            async def first_state(started: float) -> m.RobotState:
                """r1's first state stamped after ``started`` (the queue may still hold
                states the service before sent on its way out)."""
                return await obs.state(lambda s: s.robot == "r1" and s.stamp > started)

            started = time.time()
            async with running(build_service(config)):
                assert (await first_state(started)).mode is m.Mode.ESTOPPED
                assert (await obs.status()).estop_reason == "door"
            # released while r1 was down, but only r2 answers: one peer's word is not
            # enough to undo the journal's latch
            peer_estop["engage"] = False
            queryables.pop("r3").undeclare()
            started = time.time()
            async with running(build_service(config)):
                assert (await first_state(started)).mode is m.Mode.ESTOPPED
            # every peer answers that the cell is released: the latch gives way
            queryables["r3"] = peer.declare_queryable(
                m.request_selector(CELL, "r3", "status"), answerer("r3")
            )
            started = time.time()
            async with running(build_service(config)):
                assert (await first_state(started)).mode is m.Mode.IDLE
                assert not (await obs.status()).estop
        for queryable in queryables.values():
            queryable.undeclare()
        for sub in obs.subscribers:
            sub.undeclare()
    finally:
        await asyncio.to_thread(peer.close)


async def test_driver_fault_fails_the_job_with_the_reason_and_recovers(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        service = build_service(service_config(tmp_path, sim.port, endpoint))
        async with running(service):
            obs = await observer()
            assert (await obs.job({"job_id": "f-1", "pick": "L2", "place": "L1"}))[0]
            await obs.state(lambda s: s.mode is m.Mode.MOVING)
            sim.unplug()
            failed = await obs.event(lambda e: e.event is m.EventKind.FAILED)
            assert failed.job_id == "f-1"
            assert failed.detail is not None and "driver fault" in failed.detail
            assert "link" in failed.detail or "port" in failed.detail
            faulted = await obs.state(lambda s: s.mode is m.Mode.FAULTED)
            assert faulted.q == faulted.q_cmd
            sim.replug()
            await obs.state(lambda s: s.mode is m.Mode.IDLE)
            assert (await obs.job({"job_id": "f-2", "pick": "L2", "place": "L1"}))[0]
            done = await obs.event(lambda e: e.event in (m.EventKind.DONE, m.EventKind.FAILED))
            assert done.event is m.EventKind.DONE and done.job_id == "f-2"


async def test_restart_resumes_the_journaled_job(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        config = service_config(tmp_path, sim.port, endpoint)
        service = build_service(config)
        async with running(service):
            obs = await observer()
            assert (await obs.job({"job_id": "r-1", "pick": "L2", "place": "L1"}))[0]
            await obs.state(lambda s: s.mode is m.Mode.MOVING and s.job == "r-1")
        # stopped mid-job (as by SIGTERM or a crash): the journal still has it active
        again = build_service(config)
        async with running(again):
            started = await obs.event(
                lambda e: e.event is m.EventKind.STARTED and e.job_id == "r-1"
            )
            assert started.detail is not None
            done = await obs.event(lambda e: e.event in (m.EventKind.DONE, m.EventKind.FAILED))
            assert done.event is m.EventKind.DONE and done.job_id == "r-1"
        assert _near(sim.joint_radians(), cell.spot("r1", "L1"))


class Spawned:
    """``spp service`` as a subprocess, with systemd's notify socket played by the test."""

    def __init__(self, config_path: Path, notify_path: Path) -> None:
        self.config_path = config_path
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(notify_path))
        self.notify.setblocking(False)
        self.env = {**os.environ, "NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": "1000000"}
        self.proc: asyncio.subprocess.Process | None = None
        self.messages: list[bytes] = []

    async def start(self) -> None:
        spp = Path(sys.executable).with_name("spp")
        self.messages = []
        self.proc = await asyncio.create_subprocess_exec(
            str(spp),
            "service",
            "--config",
            str(self.config_path),
            stdout=subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            env=self.env,
        )

    async def notified(self, *needles: bytes) -> None:
        """Wait until systemd would have seen every one of ``needles``."""
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(60):
            while not all(any(n in x for x in self.messages) for n in needles):
                self.messages.append(await loop.sock_recv(self.notify, 4096))

    async def finish(self, sig: int) -> tuple[int, str]:
        assert self.proc is not None
        self.proc.send_signal(sig)
        async with asyncio.timeout(30):
            _, stderr = await self.proc.communicate()
        assert self.proc.returncode is not None
        while True:  # what it sent on the way out
            try:
                self.messages.append(self.notify.recv(4096))
            except BlockingIOError:
                break
        return self.proc.returncode, stderr.decode()

    async def close(self) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()
        self.notify.close()


async def test_sigterm_of_spp_service_exits_zero(
    tmp_path: Path,
    endpoint: str,
    cell: Cell,
    observer: Callable[[], Awaitable[Observer]],
    write_toml: Callable[[ServiceConfig, Path], None],
    service_config: Callable[..., ServiceConfig],
    sim_controller: Callable[..., SimController],
) -> None:
    with sim_controller(cell, tmp_path) as sim:
        config_path = tmp_path / "r1.toml"
        write_toml(service_config(tmp_path, sim.port, endpoint), config_path)
        service = Spawned(config_path, tmp_path / "notify.sock")
        try:
            await service.start()
            await service.notified(b"READY=1", b"WATCHDOG=1", b"STATUS=")
            obs = await observer()
            await obs.state(lambda s: s.robot == "r1")
            status, stderr = await service.finish(signal.SIGTERM)
        finally:
            await service.close()
        assert status == 0, stderr[-2000:]
        assert any(b"STOPPING=1" in x for x in service.messages)
        logs = [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]
        names = [entry.get("event") for entry in logs]
        assert "service.ready" in names and "service.stopped" in names
        assert names.index("zenoh.closed") < names.index("driver.closed")
        assert all(entry.get("robot") == "r1" for entry in logs if "event" in entry)
