"""A robot that has done its tasks: stays at its last task end, or goes to its rest posture."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.model.robot import RobotParams, joint_points, within_limits
from spp_service.sim import simulation
from spp_service.sim.simulation import run_batch
from spp_service.sim.tables import WorkloadParams, table3_rows
from spp_service.sim.workload import rest_posture


def _strategy_spec(tasks: int, park: bool) -> simulation.SimSpec:
    row = table3_rows(load_cell("paper-1.1"), tasks, work=WorkloadParams(park=park))[0]
    return dataclasses.replace(row.spec, keep_trajectory=True)


@pytest.mark.parametrize("angles", ["relative", "absolute"])
def test_the_rest_posture_is_upright_over_the_base_and_within_the_limits(angles: str) -> None:
    robot = RobotParams(angles=angles)  # type: ignore[arg-type]
    q = rest_posture(robot)
    assert bool(within_limits(robot, q[None])[0])
    pts = joint_points(robot, np.zeros(3), 0.0, q[None])[0]
    # every joint point above the shoulder or on it, near the waist axis
    assert float(np.min(pts[1:, 2])) >= robot.d1_m - 1e-12
    reach = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    assert reach <= robot.a1_m + robot.a3_m * math.cos(math.radians(60.0)) + 1e-9


def test_with_park_every_robot_ends_at_its_rest_posture_and_no_task_is_added() -> None:
    spec = _strategy_spec(4, park=True)
    result = run_batch(spec, 1)
    assert result.trajectory is not None
    rest = rest_posture(spec.cell.robot)
    assert len(result.tasks) == 4 * len(spec.robots)
    for i in range(len(spec.robots)):
        # arrived: the subspace gives the goal back to within rounding
        assert np.allclose(result.trajectory[-1, i], rest, rtol=0.0, atol=1e-9)
    assert result.audit is not None and result.audit.overlaps == 0


def test_without_park_the_tasks_and_the_end_are_the_last_task_ends() -> None:
    staying = run_batch(_strategy_spec(4, park=False), 1)
    parking = run_batch(_strategy_spec(4, park=True), 1)
    assert staying.trajectory is not None
    # the robots' first robot to finish changes nothing before it finishes
    first_done = min(t.start_tick + t.ticks for t in staying.tasks if t.index == 3)
    assert np.array_equal(
        staying.trajectory[: first_done + 1], parking.trajectory[: first_done + 1]
    )
    assert staying.ticks < parking.ticks


def test_the_compiled_loop_and_the_python_tick_park_alike(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    spec = _strategy_spec(4, park=True)
    compiled = run_batch(spec, 2)
    monkeypatch.setattr(simulation, "COMPILED_LOOP", False)
    fused = run_batch(spec, 2)
    monkeypatch.setattr(simulation, "_fused", lambda *_: False)
    reference = run_batch(spec, 2)
    for other in (fused, reference):
        assert other.tasks == compiled.tasks
        assert other.trajectory is not None and compiled.trajectory is not None
        assert np.array_equal(other.trajectory, compiled.trajectory)
