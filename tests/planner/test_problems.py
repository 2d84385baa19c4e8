"""Classifying a live motion problem the way the EPF stage defines it (paper §2.2.1)."""

from __future__ import annotations

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.planner.problems import (
    PeerPose,
    case_of,
    classify,
    crossing_peers,
    in_the_way,
    interacting_peers,
)

CELL = load_cell("paper-1.1")


def _pose(robot: str, table: str, moving: bool) -> PeerPose:
    q = tuple(float(x) for x in CELL.spot(robot, table))
    return PeerPose(q=q, q_cmd=q, moving=moving)


def _home(moving: bool = False) -> PeerPose:
    """Arm straight up over the base: far from every neighbour's path."""
    q = (0.0, 1.5707963, 0.0, 0.0, 0.0)
    return PeerPose(q=q, q_cmd=q, moving=moving)


def test_moving_neighbours_make_problems_2_and_3() -> None:
    q, goal = CELL.spot("r1", "L1"), CELL.spot("r1", "L2")
    two = classify(CELL, "r1", "L1", "L2", q, goal, {"r2": _pose("r2", "L3", True)})
    assert (two.problem, two.case, two.task) == ("p2", "r2", "L1->L2")
    assert [(s.peer, s.table, s.role) for s in two.shared] == [("r2", "L2", "goal")]
    three = classify(
        CELL,
        "r1",
        "L1",
        "L2",
        q,
        goal,
        {"r2": _pose("r2", "L3", True), "r3": _pose("r3", "L3", True)},
    )
    assert (three.problem, three.case) == ("p3", "r2+r3")
    assert {(s.peer, s.role) for s in three.shared} == {("r2", "goal"), ("r3", "start")}


def test_stopped_peers_in_the_way_make_problem_1_and_far_ones_do_not_count() -> None:
    q, goal = CELL.spot("r1", "L1"), CELL.spot("r1", "L2")
    parked_on_goal_table = _pose("r2", "L2", False)
    p = classify(CELL, "r1", "L1", "L2", q, goal, {"r2": parked_on_goal_table, "r3": _home()})
    assert (p.problem, p.case, p.stopped) == ("p1", "r2", ("r2",))
    alone = classify(CELL, "r1", "L1", "L2", q, goal, {"r2": _home(), "r3": _home()})
    assert (alone.problem, alone.case) == ("p1", "none")
    # a moving peer in its way wins over a stopped one: Problem 2, keyed by the mover
    mixed = classify(
        CELL, "r1", "L1", "L2", q, goal, {"r2": parked_on_goal_table, "r3": _home(moving=True)}
    )
    assert (mixed.problem, mixed.case, mixed.stopped) == ("p2", "r3", ("r2",))


def test_in_the_way_is_a_distance_to_the_straight_path() -> None:
    q, goal = CELL.spot("r1", "L1"), CELL.spot("r1", "L2")
    near = np.array([CELL.spot("r2", "L2")])
    assert in_the_way(CELL, "r1", q, goal, "r2", near)
    assert not in_the_way(CELL, "r1", q, goal, "r2", near, margin_m=-1.0)
    assert not in_the_way(CELL, "r1", q, goal, "r2", np.array([_home().q]))


def test_case_keys_are_sorted_and_bad_tables_refused() -> None:
    assert case_of(("r3", "r2")) == "r2+r3"
    assert case_of(()) == "none"
    q = CELL.spot("r1", "L1")
    with pytest.raises(ConfigError, match="L9"):
        classify(CELL, "r1", "L9", "L2", q, q, {})


LINE6 = load_cell("line-6")


def test_in_a_line_of_six_the_facing_middle_robots_cross_and_nobody_else_without_a_table() -> None:
    crossing = crossing_peers(LINE6)
    assert {r: p for r, p in crossing.items() if p} == {"r2": ("r5",), "r5": ("r2",)}
    peers = interacting_peers(LINE6)
    assert peers["r2"] == ("r1", "r3", "r5")
    assert peers["r1"] == ("r2", "r4")  # r4 across the aisle shares E1
    assert all(not p for p in crossing_peers(CELL).values())  # the triangle shares every pair


def test_a_moving_peer_that_crosses_without_a_shared_table_is_in_the_way() -> None:
    q, goal = LINE6.spot("r2", "A1"), LINE6.spot("r2", "A2")
    far = (0.0, 1.5707963, 0.0, 0.0, 0.0)  # r5 straight up: far from r2's straight path
    up = PeerPose(q=far, q_cmd=far, moving=True)
    crossing = classify(LINE6, "r2", "A1", "A2", q, goal, {"r5": up})
    assert (crossing.problem, crossing.case, crossing.crossing) == ("p2", "r5", ("r5",))
    assert crossing.shared == ()  # no table in common
    stopped = classify(LINE6, "r2", "A1", "A2", q, goal, {"r5": PeerPose(far, far, False)})
    assert (stopped.problem, stopped.case) == ("p1", "none")
    everyone = {
        rid: PeerPose(q=far, q_cmd=far, moving=True) for rid in ("r1", "r3", "r4", "r5", "r6")
    }
    three = classify(LINE6, "r2", "A1", "A2", q, goal, everyone)
    assert (three.problem, three.case) == ("p3", "r1+r3+r5")  # r4, r6: neither table nor path
