"""The cell monitor with the neighbour filter: a state costs with its robot's neighbours, and
the closest pair and the overlaps are those of the monitor that evaluates every pair."""

from __future__ import annotations

import numpy as np

from spp_service.cellrun.monitor import CellMonitor, Placement
from spp_service.model.cell import Cell, load_cell
from spp_service.planner.neighbours import neighbours
from spp_service.wire.messages import Mode, RobotState


def _placements(cell: Cell) -> list[Placement]:
    out = []
    for r in cell.robots:
        b = tuple(float(v) for v in r.base_m)
        out.append(Placement(r.id, (b[0], b[1], b[2]), float(r.yaw_rad)))
    return out


def _state(robot: str, seq: int, q: np.ndarray) -> RobotState:
    return RobotState(
        robot=robot,
        seq=seq,
        stamp=100.0 + 0.2 * seq,
        q=tuple(float(x) for x in q),
        q_cmd=tuple(float(x) for x in q),
        mode=Mode.MOVING,
    )  # type: ignore[arg-type]


def _feed(monitors: list[CellMonitor], cell: Cell, ticks: int) -> None:
    rng = np.random.default_rng(3)
    lower, upper = np.asarray(cell.robot.lower_rad), np.asarray(cell.robot.upper_rad)
    for k in range(ticks):
        for r in cell.robots:
            spot = cell.spot(r.id, cell.placement(r.id).tables[k % 2])
            q = np.clip(spot + rng.normal(0.0, 0.6, 5), lower, upper)
            for m in monitors:
                m.on_state(_state(r.id, k, q), 100.0 + 0.2 * k + 0.01)


def test_ring8_evaluates_neighbour_pairs_only_and_finds_the_same_closest_pair() -> None:
    cell = load_cell("ring-8")
    near = neighbours(cell)
    filtered = CellMonitor(cell.robot, _placements(cell), 0.2, neighbours=near)
    everyone = CellMonitor(cell.robot, _placements(cell), 0.2)
    ticks = 30
    _feed([filtered, everyone], cell, ticks)
    # each robot has two neighbours: after the first round every state evaluates two pairs
    first_round = sum(
        sum(1 for p in near[r.id] if [x.id for x in cell.robots].index(p) < i)
        for i, r in enumerate(cell.robots)
    )
    assert filtered.evaluations == first_round + (ticks - 1) * 8 * 2
    assert everyone.evaluations == 28 + (ticks - 1) * 8 * 7
    assert set(filtered.pair_clearance()) == {
        (min(a, b), max(a, b)) for a, peers in near.items() for b in peers
    }
    # the pairs left out stay apart, so the closest approach and the overlaps agree
    assert filtered.minimum is not None and everyone.minimum is not None
    assert filtered.minimum.clearance_m == everyone.minimum.clearance_m
    assert filtered.minimum.pair == everyone.minimum.pair
    assert filtered.overlaps == everyone.overlaps
    far = {p: d for p, d in everyone.pair_clearance().items() if p not in filtered.pair_clearance()}
    assert far and min(far.values()) > cell.planner_h_m()


def test_without_neighbours_every_pair_is_evaluated() -> None:
    cell = load_cell("paper-1.1")
    monitor = CellMonitor(cell.robot, _placements(cell), 0.2, neighbours=neighbours(cell))
    _feed([monitor], cell, 2)
    assert len(monitor.pair_clearance()) == 3
