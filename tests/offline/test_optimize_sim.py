"""The strategy search on the real continuous simulation (small runs)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import pytest

from spp_service.cli import epf_stats
from spp_service.cli.common import configure_logging
from spp_service.errors import ConfigError
from spp_service.model.cell import Cell, load_cell
from spp_service.offline.executor import open_executor
from spp_service.offline.optimize import (
    PENALTY,
    Parametrisation,
    SimObjective,
    evaluate_batch,
    optimize_strategies,
    result_entries,
)
from spp_service.planner.strategy_table import load_table
from spp_service.planner.subspace import STRATEGIES, Strategy
from spp_service.sim.simulation import RobotSpec, SimSpec

START = [
    ("fold", STRATEGIES["fold"].v2, 1),
    ("fold-r2", STRATEGIES["fold-r2"].v2, 1),
]


@pytest.fixture(scope="module")
def cell() -> Cell:
    return load_cell("paper-1.1")


def _run(cell: Cell, workers: int, dask: str | None = None) -> dict[str, Any]:
    with open_executor(dask=dask, workers=workers) as executor:
        result = optimize_strategies(
            executor, cell, 2, START, tasks=2, max_evals=3, batch_tasks=1, seed=4
        )
    document = result.to_json()
    document.pop("wall_s")
    assert result.search.evaluations <= 3
    entries = result_entries(result)
    assert [e.robot for e in entries] == ["r1", "r2"]
    assert all(e.method == "nelder-mead" and e.n == 2 and e.task == "*" for e in entries)
    return document


def test_search_is_bit_identical_in_process_and_on_dask(cell: Cell, dask_scheduler: str) -> None:
    # Batches are seeded by their index, so where they run cannot change the
    # search (that any executor keeps order and bits: tests/offline/test_executor.py).
    inline = _run(cell, workers=1)
    on_dask = _run(cell, workers=2, dask=dask_scheduler)
    assert inline == on_dask
    assert inline["fresh_tasks_per_robot"] == 2
    assert inline["best"]["fresh"]["n"] == 4


def test_a_strategy_parallel_to_the_task_is_a_degenerate_batch_not_a_crash(cell: Cell) -> None:
    # ball radius 0: every task is a pure waist move, u1 = ±e1, so v2 = e1 spans no plane
    waist = Strategy(name="waist-only", v2=(1.0, 0.0, 0.0, 0.0, 0.0), local_direction=1)
    spec = SimSpec(
        cell=cell,
        robots=(RobotSpec("r1", waist), RobotSpec("r2", STRATEGIES["fold-r2"])),
        tasks_per_robot=1,
        ball_radius_rad=0.0,
        audit=False,
    )
    outcome = evaluate_batch(spec, 3)
    assert outcome.degenerate is not None
    assert "parallel" in outcome.degenerate


def test_a_zero_point_of_the_search_is_penalised(cell: Cell) -> None:
    param = Parametrisation(
        robots=("r1", "r2"),
        base_v2=(STRATEGIES["fold"].v2, STRATEGIES["fold-r2"].v2),
        local_directions=(1, 1),
    )
    base = SimSpec(
        cell=cell,
        robots=(RobotSpec("r1", STRATEGIES["fold"]), RobotSpec("r2", STRATEGIES["fold-r2"])),
        audit=False,
    )
    with open_executor(workers=1) as executor:
        objective = SimObjective(executor, base, param, tasks=1, batch_tasks=1, run_seed=1)
        assert objective([0.0, 0.0, 0.0, 0.51, -1.0, -1.0]) == PENALTY
        assert objective.evaluations == 0  # no simulation was run for it
        assert 0.0 <= objective(param.x0()) <= 1.0
        assert objective.evaluations == 1


def test_a_zero_start_strategy_is_refused(cell: Cell) -> None:
    zero = [("zero", (0.0, 0.0, 0.0, 0.0, 0.0), 1), START[1]]
    with open_executor(workers=1) as executor, pytest.raises(ConfigError, match="zero"):
        optimize_strategies(executor, cell, 2, zero, tasks=1, max_evals=1)


def _cli(argv: list[str]) -> int:
    configure_logging()  # as spp's main does: logs on stderr, results on stdout
    parser = argparse.ArgumentParser(prog="spp epf")
    epf_stats.register(parser.add_subparsers(dest="epf_command", required=True))
    args = parser.parse_args(argv)
    status: int = args.func(args)
    return status


def test_cli_writes_and_updates_a_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "strategies.json"
    common = ["--tasks", "1", "--max-evals", "2", "--workers", "1", "--out", str(out), "--json"]
    assert _cli(["optimize", "--problem", "2", *common]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["problem"] == "p2"
    assert document["evaluations"] <= 2
    assert document["fresh_verdict"] in ("same strategy", "better", "worse", "indistinguishable")
    assert {"seed", "wall_s", "start", "best", "entries", "out"} <= document.keys()
    assert _cli(["optimize", "--problem", "3", "--manual", "--start", "go-up", *common]) == 0
    table = load_table(out)
    assert [(e.problem, e.robot, e.method) for e in table.entries] == [
        ("p2", "r1", "nelder-mead"),
        ("p2", "r2", "nelder-mead"),
        ("p3", "r1", "manual"),
        ("p3", "r2", "manual"),
        ("p3", "r3", "manual"),
    ]
    assert table.entries[2].v2 == STRATEGIES["go-up"].v2
    assert table.created_by.count("optimize --problem") == 2


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--start", "jump"], "--start: unknown strategy 'jump'"),
        (["--start", "fold,fold,fold"], "--start must name one strategy or one per robot"),
        (["--tasks", "0"], "tasks must be at least 1, got 0"),
        (["--max-evals", "0"], "max_evals must be at least 1, got 0"),
        (["--free", "alpha,omega"], "free must be distinct names"),
        (["--workers", "0"], "workers must be at least 1, got 0"),
        (["--fresh-tasks", "0"], "fresh_tasks must be at least 1, got 0"),
        (["--step", "-1"], "step must be positive, got -1.0"),
        (["--cell", "no-such-cell"], "no-such-cell"),
    ],
)
def test_cli_bad_input_is_named(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.json"
    assert _cli(["optimize", "--problem", "2", "--out", str(out), "--workers", "1", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_cli_refuses_a_bad_out_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "no" / "t.json"
    assert _cli(["optimize", "--problem", "2", "--out", str(missing)]) == 2
    assert "is missing or not writable" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(
        json.dumps({"format": "spp-strategy-table/1", "cell": "lab", "created_by": "x"})
    )
    assert _cli(["optimize", "--problem", "2", "--out", str(other)]) == 2
    assert "for cell 'lab', not 'paper-1.1'" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    assert _cli(["optimize", "--problem", "2", "--out", str(broken)]) == 2
    assert "broken.json" in capsys.readouterr().err


def test_the_initial_simplex_is_handed_ahead_once_the_start_is_known() -> None:
    from spp_service.offline.optimize import nelder_mead

    def fn(x: Any) -> float:
        return float(((x - 0.7) ** 2).sum()) + 0.1

    calls: list[bytes] = []

    def recorded(x: Any) -> float:
        calls.append(x.tobytes())
        return fn(x)

    handed: list[list[bytes]] = []
    found = nelder_mead(
        recorded, [0.0, 0.5, 1.9], max_evals=12, bound=2.0,
        prefetch=lambda xs: handed.append([x.tobytes() for x in xs]),
    )  # fmt: skip
    alone = nelder_mead(fn, [0.0, 0.5, 1.9], max_evals=12, bound=2.0)
    assert found.history == alone.history and found.x.tobytes() == alone.x.tobytes()
    assert len(handed) == 1 and handed[0] == calls[1:4]  # the next three vertices, as asked


def test_points_estimated_together_are_the_points_estimated_one_by_one(cell: Cell) -> None:
    from spp_service.offline.executor import InlineExecutor

    maps: list[int] = []

    class Counting(InlineExecutor):
        def map(self, fn: Any, items: Any) -> Any:
            maps.append(len(items))
            return super().map(fn, items)

    param = Parametrisation(
        robots=("r1", "r2"),
        base_v2=tuple(tuple(v2) for _, v2, _ in START),
        local_directions=(1, 1),
    )
    robots = (RobotSpec("r1", STRATEGIES["fold"]), RobotSpec("r2", STRATEGIES["fold-r2"]))
    base = SimSpec(cell=cell, robots=robots, audit=True, delay_max_s=0.0)
    points = [param.to_v2(param.x0() + d) for d in (0.0, 0.4, -0.4, 0.0)]
    together = SimObjective(Counting(), base, param, 4, 2, 5, stream=1).estimate_many(points)
    assert maps == [3 * 2]  # three distinct points of two batches, one map
    maps.clear()
    one = SimObjective(Counting(), base, param, 4, 2, 5, stream=1)
    assert together == [one.estimate_v2(p) for p in points]
    assert maps == [2, 2, 2]


def test_a_start_at_the_least_value_evaluates_nothing_ahead(cell: Cell) -> None:
    with open_executor(workers=1) as executor:
        objective_calls: list[int] = []
        real = SimObjective.prefetch

        def counted(self: SimObjective, xs: Any) -> None:
            objective_calls.append(len(xs))
            real(self, xs)

        with pytest.MonkeyPatch.context() as m:
            m.setattr(SimObjective, "prefetch", counted)
            result = optimize_strategies(
                executor, cell, 2, START, tasks=2, max_evals=8, batch_tasks=1, seed=4
            )
    assert result.search.history == (0.0,) and objective_calls == []
