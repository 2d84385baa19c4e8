"""OMPL RRT-Connect against the grid planner on constructed scenes."""

from __future__ import annotations

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model.geometry import Capsules
from spp_service.offline.complete import GridSpec, solve, static_field
from spp_service.offline.ompl_baseline import rrt_connect
from spp_service.offline.problem1 import Problem1, empty_scene, make_problem1, scene_with


@pytest.fixture(scope="module")
def problem() -> Problem1:
    return make_problem1("paper-0.8")


def _wall(problem: Problem1) -> Capsules:
    """A wall in the vertical plane of the ray from A's base towards the cell's centre.

    Vertical capsules from the floor to above A's reach, from 0.3 m out along
    the ray to beyond A's reach, and a horizontal bar over A's waist axis
    (0.63 m high, clear of A's base by more than h). With the waist at 0
    every posture of A's arm lies in that plane and meets the wall or the
    bar, and the waist (±150°) cannot go round the back: no path from one
    side table to the other.
    """
    place = problem.cell.placement(problem.a_id)
    base = np.asarray(place.base_m, dtype=np.float64)
    heading = np.array([np.cos(place.yaw_rad), np.sin(place.yaw_rad), 0.0])
    radii = np.arange(0.30, 1.05, 0.04)
    starts = base + radii[:, None] * heading
    ends = starts + np.array([0.0, 0.0, 1.6])
    bar_z = np.array([0.0, 0.0, 0.63])
    bar = (base + bar_z - 0.45 * heading, base + bar_z + 0.30 * heading)
    return Capsules(
        np.vstack([starts, bar[0]]), np.vstack([ends, bar[1]]), np.full(radii.size + 1, 0.05)
    )


def test_ompl_and_grid_agree_on_constructed_scenes(problem: Problem1) -> None:
    field = static_field(problem, GridSpec(resolution_rad=0.2))
    h = problem.params.h_m
    free_scene = empty_scene(problem)
    walled = _wall(problem)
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
