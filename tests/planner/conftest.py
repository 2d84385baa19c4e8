"""Fixtures of the planner tests: the paper-1.1 cell."""

from __future__ import annotations

import pytest

from spp_service.model.cell import Cell, load_cell


@pytest.fixture(scope="session")
def cell() -> Cell:
    return load_cell("paper-1.1")
