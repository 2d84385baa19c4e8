"""OMPL RRT-Connect against the grid planner on constructed scenes."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from spp_service.errors import ConfigError
from spp_service.model.geometry import Capsules
from spp_service.offline.complete import GridSpec, solve, static_field
from spp_service.offline.ompl_baseline import rrt_connect
from spp_service.offline.problem1 import Problem1, empty_scene, make_problem1, scene_with


@pytest.fixture(scope="module")
def problem() -> Problem1:
    return make_problem1("paper-0.8")


def test_ompl_and_grid_agree_on_constructed_scenes(
    problem: Problem1, wall: Callable[[Problem1], Capsules]
) -> None:
    field = static_field(problem, GridSpec(resolution_rad=0.2))
    h = problem.params.h_m
    free_scene = empty_scene(problem)
    walled = wall(problem)
    walled_scene = scene_with(problem, walled)

    rrt_free = rrt_connect(free_scene, problem.a_start, problem.a_goal, h, time_limit_s=2.0)
    grid_free = solve(field, free_scene, Capsules.empty(), problem.a_start, problem.a_goal)
    assert rrt_free.found and grid_free.found
    assert rrt_free.path_states >= 2

    rrt_wall = rrt_connect(walled_scene, problem.a_start, problem.a_goal, h, time_limit_s=0.3)
    grid_wall = solve(field, walled_scene, walled, problem.a_start, problem.a_goal)
    assert not rrt_wall.found and not grid_wall.found


def test_bad_ompl_parameters_are_refused(problem: Problem1) -> None:
    scene = empty_scene(problem)
    with pytest.raises(ConfigError, match="time_limit_s"):
        rrt_connect(scene, problem.a_start, problem.a_goal, 0.01, time_limit_s=0.0)
    with pytest.raises(ConfigError, match="margin_m"):
        rrt_connect(scene, problem.a_start, problem.a_goal, -1.0)
