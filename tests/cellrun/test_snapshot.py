"""The cell snapshot marks the two closest points of the arms and says the distance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from spp_service.cellrun.monitor import Placement
from spp_service.cellrun.snapshot import draw_cell
from spp_service.console.scene import Scene
from spp_service.model.cell import load_cell


def _red_pixels(path: Path) -> int:
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.count_nonzero((r > 200) & (g < 60) & (b < 60)))


def test_the_snapshot_marks_the_closest_points_and_the_distance(tmp_path: Path) -> None:
    cell = load_cell("paper-1.1")
    placements = [Placement(r.id, r.base_m, r.yaw_rad) for r in cell.robots]
    # r1 and r2 both reach over the table they share
    q = {r: list(cell.spot(r, t)) for r, t in (("r1", "L2"), ("r2", "L2"), ("r3", "L3"))}
    both = tmp_path / "both.png"
    found = draw_cell(both, cell.robot, placements, q, cell.boxes(), title="t")
    expected = min(Scene.from_cell(cell).robot_distances(q), key=lambda row: row["distance_m"])
    assert found is not None and (found.a, found.b) == (expected["a"], expected["b"])
    assert found.distance_m == pytest.approx(expected["distance_m"], abs=1e-4)
    assert np.linalg.norm(np.subtract(found.point_a, found.point_b)) == pytest.approx(
        abs(found.distance_m), abs=1e-9
    )
    # the mark (red) is drawn; with one robot there is no pair and no mark
    alone = tmp_path / "alone.png"
    assert draw_cell(alone, cell.robot, placements, {"r3": q["r3"]}, cell.boxes()) is None
    assert _red_pixels(both) > 50 > _red_pixels(alone)
