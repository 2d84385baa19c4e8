"""The fair field: no permanent hold at a table, no dip between ticks, its own free-space time."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.model.robot import joint_points
from spp_service.model.scene import Scene
from spp_service.planner.params import derive_step_params
from spp_service.sim import potential_fields as pfm
from spp_service.sim.field_time import (
    alone_outcomes,
    free_run,
    free_space_rule,
    with_free_space_rule,
    workload_goals,
)
from spp_service.sim.simulation import (
    PlannerKind,
    RobotSpec,
    SimSpec,
    make_workload,
    run_batch,
    seed_workload,
)

CELL = load_cell("paper-1.1")
STEP = derive_step_params(CELL.robot)


def _lowest_between(scene: Scene, a: np.ndarray, b: np.ndarray, samples: int = 64) -> float:
    """Lowest height of tool tip and wrist along the joint-linear motion a -> b (m)."""
    t = np.linspace(0.0, 1.0, samples + 1)[:, None]
    pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, a[None] + t * (b - a)[None])
    return float(pts[:, [4, 5], 2].min())


def _tool_just_above_the_table() -> np.ndarray:
    """r1's spot on L1 with the shoulder lowered until the tool tip is 1 mm above the top."""
    scene = Scene.in_cell(CELL, "r1")
    q = CELL.spot("r1", "L1").copy()
    lo, hi = q[1] - 0.5, q[1]
    for _ in range(60):  # bisection on the shoulder: tip height 1 mm
        mid = 0.5 * (lo + hi)
        trial = q.copy()
        trial[1] = mid
        z = joint_points(scene.robot, scene.base_m, scene.yaw_rad, trial[None])[0, 5, 2]
        lo, hi = (mid, hi) if z < 1e-3 else (lo, mid)
    q[1] = hi
    return q


def test_a_step_into_the_table_slides_instead_of_holding() -> None:
    scene = Scene.in_cell(CELL, "r1")
    q = _tool_just_above_the_table()
    goal = CELL.spot("r1", "L2")
    # the field's raw step would push the tool into the table here
    raw = q - pfm._central_gradient(scene, q, goal, pfm.DEFAULT_CENTRAL_PF, tuple(CELL.boxes()))
    assert _lowest_between(scene, q, raw) < 0.0
    x = q
    for _ in range(5):
        fs = pfm.central_step(scene, x, goal, pfm.DEFAULT_CENTRAL_PF, STEP.delta_rad, STEP.h_m)
        assert not fs.held
        assert float(np.linalg.norm(fs.q_next - x)) > 1e-3
        assert _lowest_between(scene, x, fs.q_next) >= -1e-6
        x = fs.q_next


@pytest.mark.parametrize("planner", [PlannerKind.POTENTIAL_FIELDS_CENTRAL])
def test_free_runs_arrive_and_never_dip_into_a_table(planner: PlannerKind) -> None:
    scene = Scene.in_cell(CELL, "r1")
    rng = np.random.default_rng(5)
    a, b = CELL.spot("r1", "L1"), CELL.spot("r1", "L2")
    for _ in range(3):
        qi = a + rng.uniform(-0.2, 0.2, 5)
        qf = b + rng.uniform(-0.2, 0.2, 5)
        if not scene.valid(np.stack([qi, qf])).all():
            continue
        x, lowest = qi.copy(), np.inf
        for _k in range(2000):
            fs = pfm.central_step(scene, x, qf, pfm.DEFAULT_CENTRAL_PF, STEP.delta_rad, STEP.h_m)
            lowest = min(lowest, _lowest_between(scene, x, fs.q_next, 16))
            x = fs.q_next
            if fs.arrived:
                break
        assert fs.arrived
        assert lowest >= -1e-6
        run = free_run(CELL, "r1", planner, pfm.DEFAULT_CENTRAL_PF, qi, qf, STEP.delta_rad, 0.0)
        assert run.arrived and run.ticks == _k + 1


def _field_spec(tasks: int = 3) -> SimSpec:
    return SimSpec(
        cell=CELL,
        robots=(RobotSpec("r1"), RobotSpec("r2")),
        planner=PlannerKind.POTENTIAL_FIELDS_CENTRAL,
        pf=pfm.DEFAULT_CENTRAL_PF,
        tasks_per_robot=tasks,
        step=STEP,
        audit=False,
    )


def test_every_task_is_judged_against_the_fields_own_free_time() -> None:
    spec = _field_spec()
    rule = free_space_rule(spec, seed=4)
    result = run_batch(dataclasses.replace(spec, faults=rule), seed=4)
    assert rule.misses == 0  # run_batch ran in this process: the rule saw every task
    goals = workload_goals(spec, 4)
    assert len(goals) == 2 * spec.tasks_per_robot
    line = run_batch(spec, seed=4)
    for t, t_line in zip(result.tasks, line.tasks, strict=True):
        assert t.direct_ticks >= t_line.direct_ticks  # the field's own path is not shorter
    # the free time of the first task of r1 is what the field needs alone
    first = next(t for t in result.tasks if t.robot_id == "r1" and t.index == 0)
    assert first.direct_ticks > first.ticks / 3


def test_an_unknown_task_falls_back_to_the_m_line_and_is_counted() -> None:
    rule = free_space_rule(_field_spec(), seed=4)
    q = CELL.spot("r1", "L1")
    assert rule.direct_ticks(q, q + 0.3, STEP.delta_rad) == 14  # ceil(0.3 sqrt(5) / 0.05)
    assert rule.misses == 1


def test_alone_the_field_reaches_its_goals() -> None:
    outcomes = alone_outcomes(_field_spec(tasks=4), seed=2)
    assert len(outcomes) == 8
    assert sum(o.within_line_deadline for o in outcomes) >= 7
    assert all(o.ticks >= o.line_ticks for o in outcomes)
    assert all(o.success or not o.within_line_deadline for o in outcomes)


def test_alone_is_the_row_with_peers_run_without_them() -> None:
    spec = _field_spec(tasks=4)
    alone = [o for o in alone_outcomes(spec, seed=2) if o.robot_id == "r1"]
    # r1 is drawn first: alone in a spec of its own it has the same tasks
    single = with_free_space_rule(dataclasses.replace(spec, robots=(RobotSpec("r1"),)), 2)
    result = run_batch(single, seed=2)
    assert [t.success for t in result.tasks] == [o.success for o in alone]
    assert [t.ticks for t in result.tasks] == [o.ticks for o in alone if o.arrived]


def test_the_rule_and_the_run_share_one_read_only_workload_draw() -> None:
    spec = _field_spec(tasks=3)
    shared = seed_workload(spec, 6)
    assert seed_workload(with_free_space_rule(spec, 6), 6) is shared  # the faults change no task
    work_ss, _order = np.random.SeedSequence(6).spawn(2)
    drawn = make_workload(spec, np.random.default_rng(work_ss))
    for got, want in zip(shared.robots, drawn.robots, strict=True):
        np.testing.assert_array_equal(got.ends, want.ends)
        np.testing.assert_array_equal(got.delay_ticks, want.delay_ticks)
        assert not got.ends.flags.writeable and not got.delay_ticks.flags.writeable
        with pytest.raises(ValueError):
            got.ends[0, 0] = 0.0
    goals = workload_goals(spec, 6)
    assert set(goals) == {e.tobytes() for w in drawn.robots for e in w.ends[1:]}
    assert run_batch(spec, seed=6).ticks > 0  # runs on the read-only arrays
    assert [o.index for o in alone_outcomes(spec, 6) if o.robot_id == "r1"] == [0, 1, 2]
    assert seed_workload(spec, 7) is not shared


def test_a_free_run_is_made_once_per_step_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = _field_spec(tasks=1)
    q_from, q_to = CELL.spot("r1", "L1"), CELL.spot("r1", "L2")

    def run() -> object:
        return free_run(CELL, "r1", spec.planner, spec.pf, q_from, q_to, STEP.delta_rad, STEP.h_m)

    first = run()
    assert run() is first
    monkeypatch.setattr(pfm, "COMPILED_FIELD_STEP", False)
    by_steps = run()
    assert by_steps is not first and by_steps == first  # the Python step, the same run
