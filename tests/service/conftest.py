"""Shared fixtures of the service tests: free loopback endpoints, Zenoh sessions.

(Import mode is importlib, so helpers are fixtures, not imports.)
"""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest
import zenoh

from spp_service.service.config import ZenohConfig


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def endpoint() -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago."""
    return f"tcp/127.0.0.1:{_free_port()}"


@pytest.fixture
def new_endpoint() -> Callable[[], str]:
    """Factory of further free loopback endpoints."""
    return lambda: f"tcp/127.0.0.1:{_free_port()}"


@pytest.fixture
def peer_config() -> Callable[[list[str], list[str]], ZenohConfig]:
    """Peer mode, multicast scouting off, explicit loopback endpoints."""

    def make(listen: list[str], connect: list[str]) -> ZenohConfig:
        return ZenohConfig(mode="peer", listen=listen, connect=connect, multicast_scouting=False)

    return make


@pytest.fixture
async def client() -> AsyncIterator[Callable[[str], Awaitable[zenoh.Session]]]:
    """Open plain Zenoh sessions (as an operator tool would) connected to an endpoint.

    Every session opened is closed at teardown.
    """
    sessions: list[zenoh.Session] = []

    async def open_session(connect: str) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
        conf.insert_json5("scouting/multicast/enabled", "false")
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
