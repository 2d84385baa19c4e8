"""Fixtures of the cell-runner tests: free ports, and a cell that is always ended."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator

import pytest

from spp_service.cellrun.process import CellProcess


@pytest.fixture
def free_endpoint() -> str:
    """A loopback TCP endpoint nobody listened on a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


@pytest.fixture
def start_cell() -> Iterator[Callable[..., CellProcess]]:
    """Start ``spp cell ARGS``; every cell started is ended after the test."""
    cells: list[CellProcess] = []

    def start(*args: str) -> CellProcess:
        cell = CellProcess(list(args))
        cells.append(cell)
        return cell

    yield start
    for cell in cells:
        cell.close()
