"""Default Δ and h (docs/planner.md): the numbers and the bound they rest on."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules
from spp_service.model.robot import RobotParams, capsules
from spp_service.planner.params import (
    DEFAULT_DELTA_RAD,
    TICK_S,
    default_step_params,
    derive_step_params,
)

sys.path.insert(0, str(Path(__file__).parent))
from planner_helpers import make_scene


def test_default_numbers() -> None:
    p = default_step_params()
    assert TICK_S == 0.2
    assert p.delta_rad == DEFAULT_DELTA_RAD == 0.05
    lever = math.sqrt(0.776**2 + 0.496**2 + 0.266**2)
    assert p.h_m == pytest.approx(2 * lever * 0.05)
    assert 0.09 < p.h_m < 0.10  # about the prototype's h = 0.10 m


def test_h_scales_with_steps_and_peers() -> None:
    own = derive_step_params(delta_rad=0.1)
    assert own.h_m == pytest.approx(2 * default_step_params().h_m)
    short_peer = RobotParams(lt_m=0.1)
    mixed = derive_step_params(delta_rad=0.05, peer=short_peer, peer_delta_rad=0.1)
    assert mixed.h_m < derive_step_params(delta_rad=0.05, peer_delta_rad=0.1).h_m


def test_speed_limit_caps_delta() -> None:
    # 100°/s for 0.2 s is 0.349 rad per tick.
    assert derive_step_params(delta_rad=0.34).delta_rad == 0.34
    with pytest.raises(ConfigError, match=r"delta_rad=0\.4 .*exceeds"):
        derive_step_params(delta_rad=0.4)
    with pytest.raises(ConfigError, match="peer_delta_rad"):
        derive_step_params(peer_delta_rad=1.0)
    with pytest.raises(ConfigError, match="tick_s"):
        derive_step_params(tick_s=0.0)


def test_clearance_changes_at_most_one_bound_per_step(cell: Cell) -> None:
    # What h rests on: along a joint-linear step of length Δ the clearance to any
    # obstacle changes by at most L·Δ at every intermediate instant.
    rng = np.random.default_rng(3)
    p = default_step_params()
    bound = p.h_m / 2  # L·Δ
    pl = cell.placement("r2")
    s, e = capsules(cell.robot, np.array(pl.base_m), pl.yaw_rad, rng.uniform(-1, 1, (6, 5)))
    obstacles = Capsules(s.reshape(-1, 3), e.reshape(-1, 3), np.tile(cell.robot.radii_m, 6))
    scene = make_scene(cell, obstacles)
    lo, hi = np.array(cell.robot.lower_rad), np.array(cell.robot.upper_rad)
    t = np.linspace(0.0, 1.0, 21)[:, None]
    for _ in range(200):
        q0 = rng.uniform(lo, hi)
        u = rng.normal(size=5)
        q1 = q0 + p.delta_rad * u / np.linalg.norm(u)
        c = scene.clearance(q0 + t * (q1 - q0))
        assert np.all(np.abs(c - c[-1]) <= (1.0 - t[:, 0]) * bound + 1e-12)
