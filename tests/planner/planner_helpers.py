"""Helpers shared by the planner tests (imported by path; not a test module)."""

from __future__ import annotations

import numpy as np

from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules
from spp_service.model.scene import Scene


def make_scene(cell: Cell, obstacles: Capsules, robot_id: str = "r1") -> Scene:
    pl = cell.placement(robot_id)
    return Scene(
        robot=cell.robot,
        base_m=np.array(pl.base_m),
        yaw_rad=pl.yaw_rad,
        obstacles=obstacles,
        boxes=tuple(cell.boxes()),
        table_top_z_m=cell.table_top_z_m(robot_id),
    )


def points(*xyz: np.ndarray, radius: float = 0.0) -> Capsules:
    """Point obstacles (zero-length capsules)."""
    p = np.array(xyz).reshape(-1, 3)
    return Capsules(p, p.copy(), np.full(len(p), radius))
