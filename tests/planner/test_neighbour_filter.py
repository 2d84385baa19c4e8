"""The neighbour filter where the live robot plans: a ring-8 robot's planner sees only its
neighbours, and leaving the others out changes nothing it decides."""

from __future__ import annotations

import numpy as np

from spp_service.model.cell import load_cell
from spp_service.model.robot import capsules
from spp_service.planner.neighbours import neighbours
from spp_service.planner.params import default_step_params
from spp_service.planner.subspace import STRATEGIES
from spp_service.service.motion import MotionPlanner
from spp_service.service.peers import PeerView

CELL = load_cell("ring-8")
PARAMS = default_step_params()


def _spot(robot: str, k: int = 0) -> np.ndarray:
    return CELL.spot(robot, CELL.placement(robot).tables[k])


def _view(peers: list[str]) -> PeerView:
    """Every listed peer at its first spot and on its way to its second (q, q_cmd), moving."""
    rows, names = [], []
    for r in peers:
        a, b = _spot(r, 0), _spot(r, 1)
        rows += [a, a + 0.05 * (b - a)]
        names += [r, r]
    return PeerView(
        obstacles=np.array(rows),
        obstacle_robots=tuple(names),
        moving=tuple(peers),
        stale=(),
        gone=(),
    )


def _planner(robot: str) -> MotionPlanner:
    return MotionPlanner(CELL, robot, PARAMS, lambda p, r, t: STRATEGIES["fold"])


def test_a_ring8_robot_plans_among_its_two_neighbours_only() -> None:
    planner = _planner("r1")
    assert planner.neighbours == ("r2", "r8") == neighbours(CELL, PARAMS.h_m)["r1"]
    everyone = [r.id for r in CELL.robots if r.id != "r1"]
    assert len(everyone) == 7
    obstacles = planner.obstacles(_view(everyone))
    # two neighbours, each at q and q_cmd, four capsules each
    assert obstacles.starts.shape == (2 * 2 * 4, 3)
    # ... exactly the capsules of r2 and r8 at those configurations
    view = _view(["r2", "r8"])
    want = []
    for rid, q in zip(view.obstacle_robots, view.obstacles, strict=True):
        pl = CELL.placement(rid)
        starts, _ends = capsules(CELL.robot, np.asarray(pl.base_m), float(pl.yaw_rad), q)
        want.append(starts)
    got, expected = obstacles.starts.round(9), np.concatenate(want).round(9)
    np.testing.assert_array_equal(got[np.lexsort(got.T)], expected[np.lexsort(expected.T)])


def test_far_peers_change_no_step_nor_the_motion_problem() -> None:
    everyone = [r.id for r in CELL.robots if r.id != "r1"]
    goal, start = _spot("r1", 1), _spot("r1", 0)
    outcomes = []
    for peers in (everyone, ["r2", "r8"]):
        planner = _planner("r1")
        planner.start_leg(goal, f"{CELL.placement('r1').tables[0]}->L2", 0, start)
        view = _view(peers)
        outcome = planner.step(start, view, 0)
        assert planner.leg is not None
        outcomes.append((outcome.q_next.tobytes(), outcome.behaviour, planner.leg.problem))
        # the far peers are not even classified: the problem is among r2 and r8
        assert planner.classify(planner.leg, start, view) == planner.classify(
            planner.leg, start, _view(["r2", "r8"])
        )
    assert outcomes[0] == outcomes[1]


def test_the_paper_cell_keeps_every_peer() -> None:
    planner = MotionPlanner(
        load_cell("paper-1.1"), "r2", PARAMS, lambda p, r, t: STRATEGIES["fold"]
    )
    assert planner.neighbours == ("r1", "r3")
