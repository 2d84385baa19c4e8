"""The moving robots of Problems 2 and 3 in a cell (the search runs the cell's own problems)."""

from __future__ import annotations

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.offline.optimize import PROBLEM_ROBOTS, nelder_mead, problem_robots

TRIANGLE = load_cell("paper-1.1")
LINE6 = load_cell("line-6")


def test_on_the_paper_triangle_the_robots_are_the_papers() -> None:
    assert problem_robots(TRIANGLE, 3) == PROBLEM_ROBOTS[3]
    assert problem_robots(TRIANGLE, 2) == PROBLEM_ROBOTS[2]


def test_in_a_cell_of_six_problem_3_moves_every_robot() -> None:
    assert problem_robots(LINE6, 3) == ("r1", "r2", "r3", "r4", "r5", "r6")
    assert problem_robots(LINE6, 2) == ("r1", "r2")
    assert problem_robots(LINE6, 2, ["r1", "r4"]) == ("r1", "r4")  # across the aisle end
    assert problem_robots(LINE6, 3, ["r2", "r1", "r3", "r5"]) == ("r2", "r1", "r3", "r5")


@pytest.mark.parametrize(
    ("problem", "robots", "match"),
    [
        (2, ["r1", "r6"], "interact"),  # the two ends of the cell share nothing
        (2, ["r1", "r2", "r3"], "interact"),
        (3, ["r1", "r2"], "three robots or more"),
        (3, ["r1", "r2", "r9"], "robot of cell"),
        (3, ["r1", "r2", "r2"], "once"),
        (1, None, "problem must be 2 or 3"),
    ],
)
def test_robots_that_make_no_such_problem_are_refused(
    problem: int, robots: list[str] | None, match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        problem_robots(LINE6, problem, robots)


def test_a_point_with_the_least_value_ends_the_search() -> None:
    calls: list[float] = []

    def fn(x: np.ndarray) -> float:
        value = float(np.sum(np.abs(x)))
        calls.append(value)
        return value

    found = nelder_mead(fn, [0.0, 0.0], max_evals=20, least=0.0)
    assert calls == [0.0] and found.evaluations == 1 and "least" in found.message
    more = nelder_mead(fn, [0.5, 0.5], max_evals=20)
    assert more.evaluations > 1
