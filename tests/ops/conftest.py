"""Fixtures of the operator-tool tests: a real service on an emulated controller, a hostile robot.

``cell`` starts robot r1 of the paper's cell (a ``Service`` in this process,
its emulated controller on a pty, Zenoh peer mode on a loopback port) and,
beside it, ``r2``: not a service but a hostile Zenoh session that holds r2's
liveliness token and answers r2's status queries with whatever the test
chooses (an oversized reply, malformed JSON, an error, or nothing). Operator
tools reach both through the one endpoint.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import zenoh

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.cellrun.layout import free_tcp_ports
from spp_service.model.cell import load_cell
from spp_service.service.app import Service
from spp_service.service.build import build_service
from spp_service.service.config import parse_config
from spp_service.wire.zenoh_config import session_config

CELL = "opstest"
BAUD = 115200
PERIOD_S = 0.05

Behaviour = Literal["oversized", "malformed", "error", "silent", "good"]


@dataclass
class HostileRobot:
    """A Zenoh session posing as robot ``r2``: a liveliness token and status queryables.

    ``behaviour`` decides each answer; ``keys`` records the key and the
    attachment of every query it got (on Zenoh's thread, under a lock).
    """

    session: zenoh.Session
    behaviour: Behaviour = "oversized"
    keys: list[tuple[str, str | None]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    held: list[zenoh.Query] = field(default_factory=list)
    token: zenoh.LivelinessToken | None = None

    def withdraw_token(self) -> None:
        """Take r2's liveliness token away (a robot alive without states makes r1 hold)."""
        if self.token is not None:
            token, self.token = self.token, None
            token.undeclare()

    def answer(self, query: zenoh.Query) -> None:
        attachment = query.attachment
        with self.lock:
            self.keys.append(
                (str(query.key_expr), None if attachment is None else attachment.to_string())
            )
        key = str(query.key_expr).replace("/*/", "/r2/")  # the concrete key asked for
        if self.behaviour == "oversized":
            body = {"state": None, "active": None, "queue": [], "pad": "x" * 20_000}
            query.reply(key, json.dumps(body).encode(), encoding="application/json")
        elif self.behaviour == "malformed":
            query.reply(key, b'{"state": [oops', encoding="application/json")
        elif self.behaviour == "error":
            query.reply_err(b'{"error": "internal", "detail": "compromised"}')
        elif self.behaviour == "good":
            body = {"state": None, "active": None, "queue": []}
            query.reply(key, json.dumps(body).encode(), encoding="application/json")
        else:  # silent: keep the query unanswered until the end of the test
            with self.lock:
                self.held.append(query)


@dataclass(frozen=True)
class OpsCell:
    endpoint: str
    hostile: HostileRobot
    service: Service

    def flags(self) -> list[str]:
        return ["--cell", CELL, "--connect", self.endpoint, "--mode", "peer", "--timeout", "3"]


def _session(connect: list[str], listen: list[str]) -> zenoh.Session:
    return zenoh.open(session_config("peer", listen=listen, connect=connect))


@pytest.fixture
async def cell(tmp_path: Path) -> AsyncIterator[OpsCell]:
    """Robot r1 (a real service) and a hostile r2, both reached at one endpoint."""
    layout = load_cell("paper-1.1")
    port, hostile_port = free_tcp_ports(2)
    endpoint = f"tcp/127.0.0.1:{port}"
    start = np.degrees(layout.spot("r1", "L1"))
    sim = SimController(
        SimConfig(baud=BAUD, homing_s=0.2, initial_deg=tuple(float(x) for x in start)),
        link=tmp_path / "scorbot",
    )
    with sim:
        config = parse_config(
            {
                "robot": "r1",
                "state_dir": str(tmp_path / "state-r1"),
                "cell": {"name": CELL, "layout": "paper-1.1"},
                "serial": {"port": sim.port, "baud": BAUD, "timeout_s": 2.0},
                "zenoh": {"mode": "peer", "listen": [endpoint], "multicast_scouting": False},
                "tick": {"period_s": PERIOD_S, "stale_after_ticks": 10},
                "planner": {"delta_rad": 0.06},
            }
        )
        service = build_service(config)
        task = asyncio.create_task(service.run(), name="ops-test-service")
        async with asyncio.timeout(300):  # hang guards, here and below: a loaded machine
            ready = asyncio.create_task(service.ready.wait())
            done, _ = await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                ready.cancel()
                task.result()
        session = await asyncio.to_thread(_session, [endpoint], [f"tcp/127.0.0.1:{hostile_port}"])
        hostile = HostileRobot(session)
        declared: list[zenoh.Queryable[None]] = []
        try:
            for key in (f"spp/{CELL}/robots/r2/status", f"spp/{CELL}/robots/r2/status/*"):
                declared.append(session.declare_queryable(key, hostile.answer))
            hostile.token = session.liveliness().declare_token(f"spp/{CELL}/robots/r2/alive")
            yield OpsCell(endpoint, hostile, service)
        finally:
            with hostile.lock:
                hostile.held.clear()
            hostile.withdraw_token()
            for item in declared:
                item.undeclare()
            await asyncio.to_thread(session.close)
            service.request_stop()
            async with asyncio.timeout(120):
                with contextlib.suppress(asyncio.CancelledError):
                    await task
