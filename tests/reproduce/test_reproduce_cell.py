"""``spp reproduce cell``: a cell of N arms planned with its strategy table's choices."""

from __future__ import annotations

import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.planner.problems import case_of, interacting_peers
from spp_service.planner.strategy_table import StrategyEntry, StrategyTable
from spp_service.reproduce_cell import cell_rows, choice_of
from spp_service.sim.simulation import run_batch

LINE6 = load_cell("line-6")
GO_UP = (0.0, 0.64, 1.0, 1.0, 0.0)
FOLD = (0.0, 1.0, -1.0, -1.0, 0.0)


def _entry(problem: str, robot: str, case: str, v2: tuple[float, ...]) -> StrategyEntry:
    return StrategyEntry(
        problem=problem,  # type: ignore[arg-type]
        robot=robot,
        task="*",
        case=case,
        v2=v2,  # type: ignore[arg-type]
        local_direction=1,
        p_fault=0.0,
        ci90=(0.0, 0.1),
        ci_method="wilson",
        n=20,
        method="sweep",
        seed=1,
    )


def _table(skip: str | None = None) -> StrategyTable:
    peers = interacting_peers(LINE6)
    entries = []
    for robot, mine in peers.items():
        if robot != skip:  # r2 gets go-up where it has all its peers moving, the rest fold
            v2 = GO_UP if robot == "r2" else FOLD
            entries.append(_entry("p3", robot, case_of(mine), v2))
        for p in mine:
            entries.append(_entry("p2", robot, p, FOLD))
    return StrategyTable(cell="line-6", created_by="test", entries=tuple(entries))


def test_every_robot_of_the_whole_cell_plans_with_its_problem_3_entry() -> None:
    rows, choices = cell_rows(LINE6, _table(), tasks=2)
    whole = {c.robot: c for c in choices[0]}
    assert whole["r2"].case == "r1+r3+r5" and whole["r2"].strategy.name == "go-up"
    assert whole["r1"].case == "r2+r4" and whole["r1"].strategy.name == "fold"
    assert [r.robot_id for r in rows[0].spec.robots] == ["r1", "r2", "r3", "r4", "r5", "r6"]
    assert rows[0].spec.robots[1].strategy == whole["r2"].strategy
    assert all(r.strategy is not None and r.strategy.name == "fold" for r in rows[1].spec.robots)
    pairs = [tuple(r.robot_id for r in row.spec.robots) for row in rows[2:]]
    assert ("r2", "r5") in pairs and ("r1", "r4") in pairs and len(pairs) == 7
    assert all(c.problem == "p2" for ch in choices[2:] for c in ch)


def test_a_problem_without_an_entry_is_refused_as_uncertified() -> None:
    with pytest.raises(ConfigError, match=r"no entry for p3 robot r4 case r1\+r5"):
        cell_rows(LINE6, _table(skip="r4"), tasks=2)
    with pytest.raises(ConfigError, match=r"not 'paper-1\.1'"):
        cell_rows(load_cell("paper-1.1"), _table(), tasks=2)
    assert choice_of(_table(), "r1", ("r2",)).problem == "p2"


def test_a_tiny_whole_cell_run_moves_every_robot_with_the_choices() -> None:
    rows, _choices = cell_rows(LINE6, _table(), tasks=1, pairs=False)
    result = run_batch(rows[0].spec, seed=3)
    assert sorted({t.robot_id for t in result.tasks}) == ["r1", "r2", "r3", "r4", "r5", "r6"]
    assert result.audit is not None and result.audit.overlaps == 0


def test_a_test_is_lost_only_to_parking_when_every_faulted_task_of_it_is_blocked() -> None:
    from dataclasses import replace

    from spp_service.reproduce_cell import Blocked, parked_blocks, tests_lost_only_to_parking

    rows, _ = cell_rows(LINE6, _table(), tasks=1, pairs=False)
    result = run_batch(rows[0].spec, seed=3)
    assert all(t.success for t in result.tasks)
    assert parked_blocks(rows[0].spec, 3, result) == ()  # nothing faulted, nothing named
    r2, r5 = (next(t for t in result.tasks if t.robot_id == r) for r in ("r2", "r5"))
    faked = replace(
        result,
        tasks=tuple(
            replace(t, success=False) if t.robot_id in ("r2", "r5") else t for t in result.tasks
        ),
    )
    only_r5 = (Blocked("r5", r5.index, "r6", 0.05),)
    assert tests_lost_only_to_parking(faked, only_r5) == 0  # r2 faulted for another reason
    both = (*only_r5, Blocked("r2", r2.index, "r3", 0.01))
    assert tests_lost_only_to_parking(faked, both) == 1


@pytest.mark.slow
def test_every_lost_test_of_the_six_arm_cell_seed_1_is_a_goal_beside_a_parked_peer() -> None:
    from dataclasses import replace

    from spp_service.cli.reproduce_cell import cell_table_path
    from spp_service.planner.strategy_table import load_table
    from spp_service.reproduce_cell import parked_blocks, tests_lost_only_to_parking

    rows, _ = cell_rows(LINE6, load_table(cell_table_path("line-6")), 300, pairs=False)
    spec = replace(rows[0].spec, audit=False)
    result = run_batch(spec, seed=1)
    blocked = parked_blocks(spec, 1, result)
    lost = {t.index for t in result.tasks if not t.success}
    assert len(lost) == 10 and len(blocked) == 10
    assert tests_lost_only_to_parking(result, blocked) == 10


@pytest.mark.slow
def test_no_goal_of_the_six_arm_cell_seed_1_is_beside_a_peer_at_rest() -> None:
    from dataclasses import replace

    from spp_service.cli.reproduce_cell import cell_table_path
    from spp_service.planner.strategy_table import load_table
    from spp_service.reproduce_cell import parked_blocks
    from spp_service.sim.tables import WorkloadParams

    work = WorkloadParams(park=True)
    rows, _ = cell_rows(LINE6, load_table(cell_table_path("line-6")), 300, work, pairs=False)
    spec = replace(rows[0].spec, audit=False)
    result = run_batch(spec, seed=1)
    assert parked_blocks(spec, 1, result) == ()
    assert len(result.tasks) == 6 * 300
