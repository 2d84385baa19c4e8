"""Shared fixtures of the service tests: Zenoh sessions (endpoints: tests/conftest.py).

(Import mode is importlib, so helpers are fixtures, not imports.)
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service.build import load_parts
from spp_service.service.config import ServiceConfig, ZenohConfig, parse_config
from spp_service.service.motion import StrategyLookup
from spp_service.wire.zenoh_config import session_config


@pytest.fixture
def peer_config() -> Callable[[list[str], list[str]], ZenohConfig]:
    """Peer mode, multicast scouting off, explicit loopback endpoints."""

    def make(listen: list[str], connect: list[str]) -> ZenohConfig:
        return ZenohConfig(mode="peer", listen=listen, connect=connect, multicast_scouting=False)

    return make


#: The test services' cell name, controller baud and tick: a fast line and tick, so
#: that a job takes seconds (the pacing stays real). The test files name the cell too.
TEST_CELL = "t"
TEST_BAUD = 115200
TEST_PERIOD_S = 0.05


@pytest.fixture
def service_config() -> Callable[..., ServiceConfig]:
    """``make(tmp_path, port, listen, robot="r1", **over)``: a test service's config
    (peer mode on ``listen``, the controller on ``port``, a fast tick)."""

    def make(
        tmp_path: Path, port: str, listen: str, robot: str = "r1", **over: object
    ) -> ServiceConfig:
        data: dict[str, object] = {
            "robot": robot,
            "state_dir": str(tmp_path / f"state-{robot}"),
            "cell": {"name": TEST_CELL, "layout": "paper-1.1"},
            "serial": {"port": port, "baud": TEST_BAUD, "timeout_s": 2.0},
            "zenoh": {"mode": "peer", "listen": [listen], "multicast_scouting": False},
            "tick": {"period_s": TEST_PERIOD_S, "stale_after_ticks": 10},
            "planner": {"delta_rad": 0.06},
            "metrics": {"port": 0},  # no endpoint unless a test asks (parallel runs)
        }
        data.update(over)
        return parse_config(data)

    return make


@pytest.fixture
def sim_controller() -> Callable[..., SimController]:
    """``make(cell, tmp_path, name="scorbot", robot="r1", table="L1")``: an emulated
    controller whose arm starts at the robot's spot over ``table``."""

    def make(
        cell: Cell, tmp_path: Path, name: str = "scorbot", robot: str = "r1", table: str = "L1"
    ) -> SimController:
        start = np.degrees(cell.spot(robot, table))
        return SimController(
            SimConfig(baud=TEST_BAUD, homing_s=0.2, initial_deg=tuple(float(x) for x in start)),
            link=tmp_path / name,
        )

    return make


@pytest.fixture
def write_toml() -> Callable[[ServiceConfig, Path], None]:
    """Write a config as the TOML file ``spp service --config`` reads (the fields tests set)."""

    def write(config: ServiceConfig, path: Path) -> None:
        path.write_text(
            "\n".join(
                [
                    f'robot = "{config.robot}"',
                    f'state_dir = "{config.state_dir}"',
                    "[cell]",
                    f'name = "{config.cell.name}"',
                    f'layout = "{config.cell.layout}"',
                    "[serial]",
                    f'port = "{config.serial.port}"',
                    f"baud = {config.serial.baud}",
                    "[zenoh]",
                    f"listen = {json.dumps(config.zenoh.listen)}",
                    "multicast_scouting = false",
                    "[tick]",
                    f"period_s = {config.tick.period_s}",
                    "[planner]",
                    f"delta_rad = {config.planner.delta_rad}",
                    "[metrics]",
                    f"port = {config.metrics.port or 0}",
                    "",
                ]
            )
        )

    return write


@pytest.fixture
async def client() -> AsyncIterator[Callable[[str], Awaitable[zenoh.Session]]]:
    """Open plain Zenoh sessions (as an operator tool would) connected to an endpoint.

    Every session opened is closed at teardown.
    """
    sessions: list[zenoh.Session] = []

    async def open_session(connect: str) -> zenoh.Session:
        conf = session_config("peer", connect=[connect])
        session = await asyncio.to_thread(zenoh.open, conf)
        sessions.append(session)
        return session

    yield open_session
    for session in sessions:
        await asyncio.to_thread(session.close)


@pytest.fixture
def spp_config_cli() -> Callable[[list[str]], int]:
    """Run ``spp config ...`` through its own module (independent of other groups)."""
    import argparse

    from spp_service.cli import config as config_cli

    def run(argv: list[str]) -> int:
        parser = argparse.ArgumentParser(prog="spp")
        config_cli.register(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(argv)
        status: int = args.func(args)
        return status

    return run


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> tuple[Cell, StrategyLookup, StepParams]:
    """Robot r1's cell, strategy lookup and step parameters (paper-1.1, a 0.2 s tick)."""
    config = parse_config(
        {
            "robot": "r1",
            "state_dir": str(tmp_path_factory.mktemp("parts")),
            "cell": {"name": "t", "layout": "paper-1.1"},
            "serial": {"port": "/dev/null", "baud": 115200},
            "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:1"]},
            "tick": {"period_s": 0.2},
        }
    )
    return load_parts(config)
