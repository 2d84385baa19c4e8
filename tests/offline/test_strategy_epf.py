"""``spp epf table``: the strategy table from EPF runs, against the shipped file."""

from __future__ import annotations

import contextlib
import io
import json
import shlex
from pathlib import Path
from typing import Any

import pytest

from spp_service.cli.main import main
from spp_service.model.cell import load_cell
from spp_service.offline.executor import open_executor
from spp_service.offline.strategy_epf import TableConfig, build_table, plan_jobs
from spp_service.planner.strategy_table import default_table_path, load_default_table, load_table

TINY = ["--tasks", "2", "--situations", "1", "--workers", "1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("table") / "t.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = main(["epf", "table", "--out", str(out), "--json", "--seed", "5", *TINY])
    assert status == 0
    return out, json.loads(buf.getvalue())


def test_the_command_writes_every_key_the_shipped_table_has(
    tiny: tuple[Path, dict[str, Any]],
) -> None:
    out, doc = tiny
    made = load_table(out)
    shipped = load_default_table()
    assert {e.key for e in made.entries} == {e.key for e in shipped.entries}
    assert [e["problem"] for e in doc["entries"]] == [e.problem for e in made.entries]
    # every run reports every candidate it tried, and the one it chose
    assert all(len(r["candidates"]) >= 3 and r["chosen"] for r in doc["runs"])


def test_the_shipped_table_is_this_commands_output_with_its_recorded_options() -> None:
    shipped = load_default_table()
    args = shlex.split(shipped.created_by)
    assert args[:3] == ["spp", "epf", "table"]
    opts = dict(zip(args[3::2], args[4::2], strict=True))
    config = TableConfig(
        cell=opts["--cell"],
        tasks=int(opts["--tasks"]),
        situations=int(opts["--situations"]),
        seed=int(opts["--seed"]),
    )
    assert config.command(opts["--out"]) == shipped.created_by
    assert Path(opts["--out"]).name == default_table_path().name
    seeds = {j.seed for j in plan_jobs(load_cell(config.cell), config)}
    assert {e.seed for e in shipped.entries} <= seeds | {config.seed}


def test_a_run_is_a_function_of_its_seed(tiny: tuple[Path, dict[str, Any]]) -> None:
    out, _doc = tiny
    config = TableConfig(tasks=2, situations=1, seed=5)
    with open_executor(workers=1) as ex:
        again = build_table(config, load_cell("paper-1.1"), ex.map, str(out))
    assert again.table == load_table(out)


def test_a_shipped_problem_1_run_regenerates_from_its_recorded_options() -> None:
    from spp_service.offline.strategy_epf import run_job
    from spp_service.planner.problems import case_of
    from spp_service.planner.subspace import STRATEGIES

    shipped = load_default_table()
    args = shlex.split(shipped.created_by)
    opts = dict(zip(args[3::2], args[4::2], strict=True))
    config = TableConfig(
        cell=opts["--cell"],
        tasks=int(opts["--tasks"]),
        situations=int(opts["--situations"]),
        seed=int(opts["--seed"]),
    )
    job = plan_jobs(load_cell(config.cell), config)[0]
    assert job.problem == "p1"
    counts = run_job(job)
    robot, case = job.robots[0], case_of(job.robots[1:])
    faults = [sum(c.faults.values()) for c in counts]
    chosen = job.strategies[min(range(len(faults)), key=lambda k: (faults[k], k))]
    for entry in shipped.entries:
        if (entry.problem, entry.robot, entry.case) != ("p1", robot, case):
            continue
        assert entry.v2 == STRATEGIES[chosen].v2 and entry.seed == job.seed
        best = counts[job.strategies.index(chosen)]
        if entry.task == "*":
            assert (round(entry.p_fault * entry.n), entry.n) == (
                sum(best.faults.values()),
                sum(best.trials.values()),
            )
        else:
            key = (robot, entry.task)
            assert (round(entry.p_fault * entry.n), entry.n) == (best.faults[key], best.trials[key])


def test_problem_3_of_a_line_of_six_runs_every_robot_with_two_or_more_of_its_peers() -> None:
    from spp_service.model.cell import load_cell
    from spp_service.offline.strategy_epf import TableConfig, p3_groups, p3_members, plan_jobs

    line = load_cell("line-6")
    groups = p3_groups(line)
    # r2 and r5 have three peers each (two in the row, one across): four groups each;
    # the end robots one each
    assert ("r1", "r2", "r3") in groups and ("r1", "r2", "r3", "r5") in groups
    assert ("r1", "r2", "r4") in groups and len(groups) == 12
    assert p3_members(line, ("r1", "r2", "r3", "r5")) == {"r2": ("r1", "r3", "r5")}
    jobs = plan_jobs(line, TableConfig(cell="line-6", tasks=1, situations=1))
    p2 = {j.robots for j in jobs if j.problem == "p2"}
    assert ("r2", "r5") in p2 and ("r1", "r5") not in p2 and len(p2) == 7
    triangle = p3_groups(load_cell("paper-1.1"))
    assert triangle == [("r1", "r2", "r3")]


def test_the_shipped_line_6_table_covers_every_problem_and_sub_case_of_the_cell() -> None:
    import itertools

    from spp_service.cli.reproduce_cell import cell_table_path
    from spp_service.planner.problems import case_of, interacting_peers

    line = load_cell("line-6")
    table = load_table(cell_table_path("line-6"))
    assert table.cell == "line-6"
    args = shlex.split(table.created_by)
    opts = dict(zip(args[3::2], args[4::2], strict=True))
    assert opts["--cell"] == "line-6" and Path(opts["--out"]).name == "strategies-line-6.json"
    keys = {(e.problem, e.robot, e.task, e.case) for e in table.entries}
    for robot, peers in interacting_peers(line).items():
        subsets = [c for k in range(1, len(peers) + 1) for c in itertools.combinations(peers, k)]
        for subset in subsets:
            assert ("p1", robot, "*", case_of(subset)) in keys
            if len(subset) == 1:
                assert ("p2", robot, "*", case_of(subset)) in keys
            else:
                assert ("p3", robot, "*", case_of(subset)) in keys
        for problem in ("p1", "p2", "p3"):
            assert (problem, robot, "*", "*") in keys
