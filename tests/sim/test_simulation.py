"""The Problem 2/3 simulation: deterministic per seed, picklable, safe, faithful to its workload."""

from __future__ import annotations

import pickle
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.offline.executor import batch_seeds
from spp_service.planner.subspace import STRATEGIES
from spp_service.sim.simulation import (
    PlannerKind,
    RobotSpec,
    SimSpec,
    _pairwise_clearance,
    _placed,
    make_workload,
    run_batch,
    seed_workload,
)


@pytest.fixture(scope="module")
def spec() -> SimSpec:
    cell = load_cell("paper-1.1")
    return SimSpec(
        cell=cell,
        robots=(
            RobotSpec("r1", STRATEGIES["fold"]),
            RobotSpec("r2", STRATEGIES["fold-r2"]),
            RobotSpec("r3", STRATEGIES["fold-r2"]),
        ),
        tasks_per_robot=8,
        keep_trajectory=True,
    )


def test_same_seed_same_result_other_seed_other_result(spec: SimSpec) -> None:
    a = run_batch(spec, 11)
    b = run_batch(spec, 11)
    c = run_batch(spec, 12)
    assert a == b
    assert a.trajectory is not None and b.trajectory is not None
    assert np.array_equal(a.trajectory, b.trajectory)
    assert a.tasks != c.tasks


def test_bit_identical_through_a_process_pool(spec: SimSpec) -> None:
    here = run_batch(spec, 5)
    assert pickle.loads(pickle.dumps(here)) == here
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        there = pool.submit(run_batch, spec, 5).result()
    assert there == here
    assert there.trajectory is not None and here.trajectory is not None
    assert np.array_equal(there.trajectory, here.trajectory)


def test_every_task_is_recorded_and_the_audit_is_clean(spec: SimSpec) -> None:
    result = run_batch(spec, 3)
    for rid in ("r1", "r2", "r3"):
        mine = result.tasks_of(rid)
        assert [t.index for t in mine] == list(range(spec.tasks_per_robot))
        for t in mine:
            assert t.ticks >= t.direct_ticks >= 1
            assert t.success == (not t.causes)
    assert result.audit is not None
    assert result.audit.overlaps == 0
    assert result.audit.uncertified == 0
    assert result.audit.min_robot_distance_m > 0


def test_steps_never_exceed_delta(spec: SimSpec) -> None:
    result = run_batch(spec, 4)
    assert result.trajectory is not None
    steps = np.linalg.norm(np.diff(result.trajectory, axis=0), axis=-1)
    assert steps.max() <= spec.step.delta_rad + 1e-9


def test_workload_chains_tasks_inside_the_ball(spec: SimSpec) -> None:
    work = make_workload(spec, np.random.default_rng(0))
    cell = spec.cell
    for w in work.robots:
        tables = cell.placement(w.robot_id).tables[:2]
        for n, end in enumerate(w.ends):
            spot = cell.spot(w.robot_id, tables[n % 2])
            assert np.linalg.norm(end - spot) <= spec.ball_radius_rad + 1e-12
        assert w.delay_ticks.min() >= 0
        assert w.delay_ticks.max() <= round(spec.delay_max_s / spec.tick_s)
    # task ends do not depend on the planner: the baseline faces the same tasks
    pf_spec = SimSpec(
        cell=cell,
        robots=tuple(RobotSpec(r.robot_id) for r in spec.robots),
        planner=PlannerKind.POTENTIAL_FIELDS,
        tasks_per_robot=spec.tasks_per_robot,
    )
    other = make_workload(pf_spec, np.random.default_rng(0))
    for a, b in zip(work.robots, other.robots, strict=True):
        assert np.array_equal(a.ends, b.ends)


def test_bad_specs_are_refused(spec: SimSpec) -> None:
    with pytest.raises(ConfigError, match="r9"):
        SimSpec(cell=spec.cell, robots=(RobotSpec("r9", STRATEGIES["fold"]),))
    with pytest.raises(ConfigError, match="needs a strategy"):
        SimSpec(cell=spec.cell, robots=(RobotSpec("r1"),))
    with pytest.raises(ConfigError, match="tasks_per_robot"):
        SimSpec(cell=spec.cell, robots=(RobotSpec("r1", STRATEGIES["fold"]),), tasks_per_robot=0)
    with pytest.raises(ConfigError, match="seed"):
        run_batch(spec, -1)


def test_pruning_far_peers_and_boxes_changes_nothing(spec: SimSpec) -> None:
    pruned = run_batch(spec, 9)
    full = run_batch(replace(spec, prune=False), 9)
    assert pruned.trajectory is not None and full.trajectory is not None
    assert np.array_equal(pruned.trajectory, full.trajectory)
    assert pruned.tasks == full.tasks


def test_potential_fields_face_the_same_cell_safely(spec: SimSpec) -> None:
    pf = replace(
        spec,
        robots=tuple(RobotSpec(r.robot_id) for r in spec.robots),
        planner=PlannerKind.POTENTIAL_FIELDS,
        tasks_per_robot=4,
    )
    result = run_batch(pf, 3)
    assert len(result.tasks) == 12
    assert result.audit is not None
    assert result.trajectory is not None
    steps = np.linalg.norm(np.diff(result.trajectory, axis=0), axis=-1)
    assert steps.max() <= spec.step.delta_rad + 1e-9


@pytest.mark.slow
def test_table3_strategy_row_full_run() -> None:
    """Table III strategy row at 300 tasks: >= 297 successes, no overlap, robots meet."""
    from spp_service.sim.tables import run_rows, table3_rows

    row = table3_rows(load_cell("paper-1.1"), 300)[0]
    summary, _ = run_rows([row], seed=1)[0]
    assert summary.overlaps == 0
    assert summary.uncertified == 0
    assert summary.met_fraction >= 0.10
    assert summary.success >= 297


def test_robots_sharing_a_table_start_clear_of_each_other() -> None:
    # line-6: r1 and r4 both work at the aisle-end table E1; drawn independently, their
    # starts there overlapped in one of these 60 short batches and came within h in four
    cell = load_cell("line-6")
    robots = tuple(RobotSpec(f"r{i}", STRATEGIES["fold"]) for i in range(1, 7))
    spec = SimSpec(cell=cell, robots=robots, tasks_per_robot=10, park=True)
    radii = np.asarray(cell.robot.radii_m)
    closest = np.inf
    for stream in (0, 1):
        for seed in batch_seeds(1, 30, stream):
            work = seed_workload(spec, seed)
            caps = [
                _placed(cell, r.robot_id, spec.step.h_m, spec.step.delta_rad).capsules(w.ends[0])
                for r, w in zip(robots, work.robots, strict=True)
            ]
            closest = min(closest, float(_pairwise_clearance(caps, radii).min()))
    assert closest >= spec.step.h_m
