"""``spp reproduce cell``: Tables II/III-style rows for a cell of N arms with the table's choices.

See :mod:`spp_service.reproduce_cell` for the rows and docs/reproduction.md
"A cell of six arms". ``--strategy-table FILE`` (default: the shipped table of
the cell, ``spp_service/data/strategies-<cell>.json``, or the default table for
``paper-1.1``). Exit status as ``spp reproduce table3``: 1 when a strategy
row has an overlap, 2 on bad input.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from spp_service.cli.common import fail, print_json
from spp_service.errors import ConfigError, SppError

__all__ = ["cell_table_path", "run", "run_alone"]


def cell_table_path(cell: str) -> Path:
    """The shipped strategy table of a shipped cell (the default one for ``paper-1.1``)."""
    from spp_service.planner.strategy_table import cell_table_path as shipped

    return shipped(cell)


def run(args: argparse.Namespace) -> int:
    """The ``cell`` choice of ``spp reproduce`` (``--strategy-table``, ``--no-pairs``)."""
    from spp_service.cli.progress_map import ProgressMapper, progress_wanted
    from spp_service.cli.reproduce import _print_table, _robot_label
    from spp_service.model.cell import load_cell
    from spp_service.offline.executor import open_executor
    from spp_service.planner.strategy_table import load_table
    from spp_service.reproduce_cell import cell_rows, parked_blocks, tests_lost_only_to_parking
    from spp_service.sim.simulation import PlannerKind, StartMode
    from spp_service.sim.tables import WorkloadParams, run_rows

    if args.tasks < 1:
        return fail(f"--tasks must be >= 1, got {args.tasks}")
    if args.workers < 1:
        return fail(f"--workers must be >= 1, got {args.workers}")
    if args.seed < 0:
        return fail(f"--seed must be >= 0, got {args.seed}")
    t0 = time.perf_counter()
    try:
        cell = load_cell(args.cell)
        if args.angles is not None:
            cell = cell.with_angles(args.angles)
        path = args.strategy_table or cell_table_path(cell.name)
        if not Path(path).is_file():
            raise ConfigError(f"no strategy table for cell {cell.name!r} at {path}")
        table = load_table(path)
        work = WorkloadParams(
            ball_radius_rad=args.ball_rad,
            delay_max_s=args.delay_max_s,
            ball_scale=args.ball_scale,
            start=StartMode(args.start),
            park=getattr(args, "finished", None) != "stay",
        )
        rows, choices = cell_rows(cell, table, args.tasks, work, pairs=not args.no_pairs)
        with (
            open_executor(workers=args.workers) as executor,
            ProgressMapper(
                executor, len(rows), f"reproduce cell {cell.name}", progress_wanted(args)
            ) as mapper,
        ):
            results = run_rows(rows, args.seed, mapper)
    except SppError as exc:
        return fail(str(exc))
    blocked = [
        parked_blocks(row.spec, args.seed, r) for row, (_s, r) in zip(rows, results, strict=True)
    ]
    lost = [tests_lost_only_to_parking(r, b) for (_s, r), b in zip(results, blocked, strict=True)]
    wall = time.perf_counter() - t0
    summaries = [s for s, _ in results]
    if args.json:
        doc: dict[str, Any] = {
            "table": "cell",
            "seed": args.seed,
            "cell": cell.name,
            "angles": cell.robot.angles,
            "start": args.start,
            "strategy_table": str(path),
            "tasks_per_robot": args.tasks,
            "ball_radius_rad": args.ball_rad,
            "delay_max_s": args.delay_max_s,
            "finished": "rest" if work.park else "stay",
            "h_m": rows[0].spec.step.h_m,
            "wall_s": round(wall, 3),
            "rows": [
                {
                    **s.to_json(),
                    "choices": [c.to_json() for c in ch],
                    "goal_blocked_by_parked": [x.to_json() for x in b],
                    "tests_lost_only_to_parking": n,
                }
                for s, ch, b, n in zip(summaries, choices, blocked, lost, strict=True)
            ],
        }
        print_json(doc)
    else:
        title = (
            f"Cell {cell.name}: every robot with the strategy table's choice for its problem, "
            "then the fold for all, then each interacting pair alone"
        )
        _print_table("table3", summaries, args.seed, cell.name, title)
        for s, ch in zip(summaries, choices, strict=True):
            for c in ch:
                label = _robot_label(c.to_json())
                print(
                    f"  {s.name}: {c.robot} {c.problem} case {c.case}: {label}"
                    f" (table p_fault {c.entry.p_fault:.3f}, n {c.entry.n})"
                )
        for s, b, n in zip(summaries, blocked, lost, strict=True):
            if b:
                print(
                    f"  {s.name}: {len(b)} faulted tasks end within h of a peer parked after "
                    f"its last task; {n} tests lost only to that"
                )
        print(f"strategy table {path}; {args.tasks} tasks per robot; wall time {wall:.1f} s")
    unsafe = [s.name for s in summaries if s.method == PlannerKind.STRATEGY.value and s.overlaps]
    return 1 if unsafe else 0


def run_alone(args: argparse.Namespace) -> int:
    """``spp reproduce alone``: a field row's tasks alone, each missed one with its cause."""
    from spp_service.model.cell import load_cell
    from spp_service.reproduce_alone import diagnose_alone, summary
    from spp_service.sim.simulation import PlannerKind, StartMode
    from spp_service.sim.tables import WorkloadParams, table2_rows, table3_rows

    if args.tasks < 1:
        return fail(f"--tasks must be >= 1, got {args.tasks}")
    if args.seed < 0:
        return fail(f"--seed must be >= 0, got {args.seed}")
    t0 = time.perf_counter()
    try:
        cell = load_cell(args.cell)
        if args.angles is not None:
            cell = cell.with_angles(args.angles)
        work = WorkloadParams(
            ball_radius_rad=args.ball_rad,
            delay_max_s=args.delay_max_s,
            ball_scale=args.ball_scale,
            start=StartMode(args.start),
        )
        make = table2_rows if args.of == "table2" else table3_rows
        rows = make(cell, args.tasks, work=work, field_tasks=args.tasks)
        kind = (
            PlannerKind.POTENTIAL_FIELDS_CENTRAL
            if args.field == "central"
            else PlannerKind.POTENTIAL_FIELDS
        )
        (row,) = [r for r in rows if r.spec.planner is kind]
        tasks = diagnose_alone(row.spec, args.seed, args.well)
    except SppError as exc:
        return fail(str(exc))
    wall = time.perf_counter() - t0
    counts = summary(tasks)
    missed = [t for t in tasks if not t.ok]
    if args.json:
        print_json(
            {
                "table": "alone",
                "of": args.of,
                "field": args.field,
                "well": args.well,
                "row": row.name,
                "seed": args.seed,
                "cell": cell.name,
                "angles": cell.robot.angles,
                "tasks_per_robot": args.tasks,
                "wall_s": round(wall, 3),
                **counts,
                "missed": [t.to_json() for t in missed],
            }
        )
        return 0
    print(
        f"{row.name}, {args.well} well: each robot alone in cell {cell.name}, "
        f"{args.of} workload, seed {args.seed}"
    )
    print(
        f"reached within 5x the M-line time: {counts['ok']}/{counts['robot_tasks']} "
        f"(chained as the row counts them), {counts['independent_ok']}/{counts['robot_tasks']} "
        "from each task's own start"
    )
    for t in missed:
        print(
            f"  {t.robot_id} task {t.index}: {t.cause}; hand {t.hand_error_m:.3f} m from its goal, "
            f"waist travel {t.waist_travel_rad:.2f} rad, over its back {t.over_back}, "
            f"joints at a limit {list(t.at_limits)}, started where a given-up task left it "
            f"{t.chained_start}"
        )
    print(f"joint angles {cell.robot.angles}; wall time {wall:.1f} s")
    return 0
