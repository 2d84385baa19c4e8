"""``spp reproduce table2|table3``: the paper's on-line results (Section 3.2, Tables II and III).

Prints each table laid out like the paper's (method or robots' strategies,
no. tests, no. success) plus, per row, the safety audit's overlaps, the fault
causes, how often the robots met, the smallest robot-to-robot clearance
along the continuous motion, the mean time over the direct time, and the
wall time. ``--json`` prints one document instead (docs/design.md §10)::

    {"seed", "wall_s", "rows": [{"name", "method", "tests", "success",
     "overlaps", "met_fraction", "min_clearance_m", ...}]}

``spp reproduce cell`` (a cell of N arms with its strategy table's choices) and
``spp reproduce alone`` (a field's tasks alone, each missed one with its cause)
are in :mod:`spp_service.cli.reproduce_cell`.

Exit status: 0, or 1 when a strategy row shows an overlap (a safety defect;
the potential-field baseline's overlaps are a result, not a defect), 2 on
bad input. The rows run on ``min(2, cores)`` workers unless ``--workers``
says otherwise (:func:`default_workers`).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import structlog

from spp_service.atomic import check_writable
from spp_service.cli.common import add_report_flags, fail, print_json
from spp_service.cli.progress_map import ProgressMapper, progress_wanted
from spp_service.errors import SppError
from spp_service.model.cell import load_cell
from spp_service.model.robot import ANGLE_CONVENTIONS
from spp_service.offline.executor import batch_seed, fork_if_available, open_executor
from spp_service.sim.potential_fields import DEFAULT_CENTRAL_PF, DEFAULT_PF, WELL_POINTS
from spp_service.sim.simulation import BatchResult, PlannerKind, StartMode, trace_header
from spp_service.sim.tables import (
    DEFAULT_START,
    DIRECT_TIMES,
    RowSummary,
    SweepPoint,
    WorkloadParams,
    pf_sweep,
    run_rows,
    table2_rows,
    table3_rows,
)
from spp_service.sim.trace import write_trace
from spp_service.sim.workload import BALL_RADIUS_RAD, DELAY_MAX_S

log = structlog.get_logger(__name__)

DEFAULT_TASKS = 300
DEFAULT_SWEEP_TASKS = 60
DEFAULT_FIELD_TASKS = 50
"""The paper ran its potential-field baseline on 50 tests (Table III)."""


#: Seed stream of the potential-field tuning tasks (``batch_seed``).
PF_TUNING_STREAM = 7


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "reproduce", help="reproduce the paper's Tables II and III (simulated cell)"
    )
    parser.add_argument(
        "table",
        choices=("table2", "table3", "cell", "alone"),
        help="which table; cell: Tables II/III-style rows of a cell of N arms with its "
        "strategy table's choices (--cell line-6); alone: a field's tasks alone in the "
        "cell, each missed one with its cause (--of, --field)",
    )
    parser.add_argument(
        "--of",
        choices=("table2", "table3"),
        default="table3",
        help="alone: whose workload (default table3)",
    )
    parser.add_argument(
        "--field",
        choices=("central", "per-robot"),
        default="central",
        help="alone: which field (default the centralised one, the paper's)",
    )
    parser.add_argument(
        "--central-well",
        "--well",
        dest="well",
        choices=tuple(WELL_POINTS),
        default=DEFAULT_CENTRAL_PF.well,
        help="the centralised field's operational-space well: the points pulled to their "
        f"places at the goal, wrist and tool tip or elbow, wrist and tool tip (default "
        f"{DEFAULT_CENTRAL_PF.well}; docs/reproduction.md); table2, table3 and alone",
    )
    parser.add_argument(
        "--strategy-table",
        type=Path,
        default=None,
        help="cell: the strategy table to plan with (default: the cell's shipped one)",
    )
    parser.add_argument(
        "--no-pairs", action="store_true", help="cell: skip the rows of each pair alone"
    )
    parser.add_argument(
        "--finished",
        choices=("rest", "stay"),
        default=None,
        help="where a robot that has done its tasks waits for the others: its rest posture, "
        "the arm upright over its base (default of cell), or its last task end (default of "
        "table2 and table3, as the paper's tables were run; docs/reproduction.md)",
    )
    parser.add_argument(
        "--tasks", type=int, default=DEFAULT_TASKS, help="tasks per robot per row (default 300)"
    )
    parser.add_argument(
        "--cell", default="paper-1.1", help="cell file (TOML) or shipped name (default paper-1.1)"
    )
    parser.add_argument(
        "--trace",
        type=Path,
        default=None,
        help="write the first row's trace here (JSON Lines, docs/design.md §10); "
        "other rows go to <stem>-<n><suffix> next to it",
    )
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        help="write every row's motion to one MCAP recording, a channel per row "
        "(needs spp[record]; docs/recording.md)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes running rows in parallel (1: no pool; default: table2 and table3 "
        "1, as starting a pool takes longer than their compiled rows, min(2, cores) with "
        "--pf-sweep and for cell)",
    )
    parser.add_argument(
        "--pf-sweep",
        action="store_true",
        help="table3: first sweep the potential field's gains, then run the best setting",
    )
    parser.add_argument(
        "--sweep-tasks",
        type=int,
        default=DEFAULT_SWEEP_TASKS,
        help=f"tasks per robot for each sweep setting (default {DEFAULT_SWEEP_TASKS})",
    )
    parser.add_argument(
        "--ball-rad",
        type=float,
        default=BALL_RADIUS_RAD,
        help=f"radius of the joint-space ball of task ends around a spot, rad "
        f"(default {BALL_RADIUS_RAD}; docs/reproduction.md)",
    )
    parser.add_argument(
        "--ball-scale",
        choices=("rad", "range"),
        default="rad",
        help="how --ball-rad reads: radians, or a fraction of each joint's range "
        "(docs/reproduction.md)",
    )
    parser.add_argument(
        "--start",
        choices=[m.value for m in StartMode],
        default=DEFAULT_START.value,
        help=f"task starts: every robot together, or each after its own delay "
        f"(default {DEFAULT_START.value}; docs/reproduction.md)",
    )
    parser.add_argument(
        "--angles",
        choices=ANGLE_CONVENTIONS,
        default=None,
        help="joint convention of the robot model (default: the cell file's, relative "
        "unless it says otherwise; docs/reproduction.md)",
    )
    parser.add_argument(
        "--field-tasks",
        type=int,
        default=None,
        help=f"tasks per robot of the two potential-field rows (default: --tasks, at most "
        f"{DEFAULT_FIELD_TASKS}, the paper's 50 tests of its baseline)",
    )
    parser.add_argument(
        "--central-attraction",
        choices=("operational", "joint"),
        default=DEFAULT_CENTRAL_PF.attraction,
        help="the centralised field's well: Khatib's operational space (default) or the "
        "joint-space variant",
    )
    parser.add_argument(
        "--direct-time",
        choices=DIRECT_TIMES,
        default="free-space",
        help="what a field row's tasks are measured against: the field's own time alone in "
        "the cell (default) or the M-line time, as the strategy rows (docs/reproduction.md)",
    )
    parser.add_argument(
        "--rows",
        choices=("all", "strategy", "fields"),
        default="all",
        help="run every row (default), only the strategy rows or only the two field rows",
    )
    parser.add_argument(
        "--no-alone",
        action="store_true",
        help="skip the field rows' tasks run with each robot alone in the cell",
    )
    parser.add_argument(
        "--delay-max-s",
        type=float,
        default=DELAY_MAX_S,
        help=f"longest random wait before a task, s (default {DELAY_MAX_S})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    add_report_flags(parser)
    parser.set_defaults(func=run)


def _trace_paths(first: Path, n: int) -> list[Path]:
    return [first] + [first.with_name(f"{first.stem}-{i + 1}{first.suffix}") for i in range(1, n)]


def default_workers() -> int:
    """The processes ``spp reproduce`` runs its rows on when ``--workers`` is not given:
    ``min(2, cores)``.

    Table II and III run their rows on workers forked from this process
    (:func:`~spp_service.offline.executor.fork_if_available`): each starts with
    the simulator imported and loads its compiled kernels beside the other, so
    the rows (under a second each) are not behind a spawned interpreter's start.
    """
    return min(2, os.cpu_count() or 1)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "workers", None) is None:
        args.workers = default_workers()
    if args.table == "cell":
        from spp_service.cli.reproduce_cell import run as run_cell

        return run_cell(args)
    if args.table == "alone":
        from spp_service.cli.reproduce_cell import run_alone

        return run_alone(args)
    if args.tasks < 1:
        return fail(f"--tasks must be >= 1, got {args.tasks}")
    if args.workers < 1:
        return fail(f"--workers must be >= 1, got {args.workers}")
    if args.sweep_tasks < 1:
        return fail(f"--sweep-tasks must be >= 1, got {args.sweep_tasks}")
    if args.seed < 0:
        return fail(f"--seed must be >= 0, got {args.seed}")
    if not (math.isfinite(args.ball_rad) and args.ball_rad >= 0):
        return fail(f"--ball-rad must be >= 0, got {args.ball_rad}")
    if not (math.isfinite(args.delay_max_s) and args.delay_max_s >= 0):
        return fail(f"--delay-max-s must be >= 0, got {args.delay_max_s}")
    field_tasks = (
        min(args.tasks, DEFAULT_FIELD_TASKS) if args.field_tasks is None else args.field_tasks
    )
    if field_tasks < 1:
        return fail(f"--field-tasks must be >= 1, got {field_tasks}")
    if args.pf_sweep and args.table != "table3":
        return fail("--pf-sweep applies to table3 only")
    t0 = time.perf_counter()
    # one pool for the sweep and the rows, forked from here: nothing has started a thread
    executor = open_executor(workers=args.workers, start_method=fork_if_available())
    try:
        if args.trace is not None:
            check_writable(args.trace, "the trace")
        if args.record is not None:
            check_writable(args.record, "the recording")
        cell = load_cell(args.cell)
        if args.angles is not None:
            cell = cell.with_angles(args.angles)
        work = WorkloadParams(
            ball_radius_rad=args.ball_rad,
            delay_max_s=args.delay_max_s,
            ball_scale=args.ball_scale,
            start=StartMode(args.start),
            park=args.finished == "rest",
        )
        sweep: tuple[SweepPoint, list[SweepPoint]] | None = None
        central_pf = replace(DEFAULT_CENTRAL_PF, attraction=args.central_attraction, well=args.well)
        if args.table == "table2":
            rows = table2_rows(
                cell, args.tasks, work, central_pf=central_pf, field_tasks=field_tasks
            )
        else:
            pf = DEFAULT_PF
            if args.pf_sweep:
                # tuned on tasks of their own, not on the ones the table reports
                tuning_seed = batch_seed(args.seed, 0, stream=PF_TUNING_STREAM)
                sweep = pf_sweep(cell, args.sweep_tasks, tuning_seed, executor, work=work)
                pf = sweep[0].params
                log.info("pf_sweep_best", eta=pf.eta, rho0_m=pf.rho0_m, k_att=pf.k_att)
            rows = table3_rows(
                cell, args.tasks, pf, work, central_pf=central_pf, field_tasks=field_tasks
            )
        if args.rows != "all":
            want_field = args.rows == "fields"
            rows = [r for r in rows if r.spec.planner.is_field == want_field]
        n_runs = len(rows) + (0 if args.no_alone else sum(r.spec.planner.is_field for r in rows))
        mapper = ProgressMapper(executor, n_runs, f"reproduce {args.table}", progress_wanted(args))
        with mapper:
            results = run_rows(
                rows,
                args.seed,
                mapper,
                keep_trajectory=args.trace is not None or args.record is not None,
                direct_time=args.direct_time,
                alone=not args.no_alone,
            )
        traces: list[str | None] = [None] * len(rows)
        if args.trace is not None:
            for i, (path, (_s, result)) in enumerate(
                zip(_trace_paths(args.trace, len(rows)), results, strict=True)
            ):
                _write(path, cell, result)
                traces[i] = str(path)
        if args.record is not None:
            _record(args.record, cell, results)
    except SppError as exc:
        return fail(str(exc))
    finally:
        executor.close()
    wall = time.perf_counter() - t0
    summaries = [s for s, _ in results]
    if args.json:
        doc: dict[str, Any] = {
            "table": args.table,
            "seed": args.seed,
            "cell": cell.name,
            "angles": cell.robot.angles,
            "start": args.start,
            "ball_scale": args.ball_scale,
            "h_m": rows[0].spec.step.h_m,
            "tasks_per_robot": args.tasks,
            "field_tasks_per_robot": field_tasks,
            "ball_radius_rad": args.ball_rad,
            "delay_max_s": args.delay_max_s,
            "direct_time": args.direct_time,
            "central_well": central_pf.well,
            "wall_s": round(wall, 3),
            "rows": [
                {**s.to_json(), **({"trace": t} if t is not None else {})}
                for s, t in zip(summaries, traces, strict=True)
            ],
        }
        if sweep is not None:
            doc["pf_sweep"] = {
                "tasks_per_robot": args.sweep_tasks,
                "best": sweep[0].to_json(),
                "points": [p.to_json() for p in sweep[1]],
            }
        print_json(doc)
    else:
        if sweep is not None:
            _print_sweep(sweep, args.sweep_tasks)
        _print_table(args.table, summaries, args.seed, cell.name)
        print(
            f"workload: {args.tasks} tasks per robot, {args.start} starts, task ends in a "
            f"{args.ball_rad} {'rad' if args.ball_scale == 'rad' else 'x joint range'} ball "
            f"around the spots, random delays 0-{args.delay_max_s} s; "
            f"joint angles {cell.robot.angles}"
        )
        print(f"wall time {wall:.1f} s")
    unsafe = [s.name for s in summaries if s.method == PlannerKind.STRATEGY.value and s.overlaps]
    if unsafe:
        log.error("overlaps_in_strategy_rows", rows=unsafe)
        return 1
    return 0


def _record(path: Path, cell: Any, results: list[tuple[Any, BatchResult]]) -> None:
    """Every row's trajectory into one MCAP file, a channel per row (the ``record`` extra)."""
    from spp_service.recording.convert import record_rows

    rows = []
    for summary, result in results:
        assert result.trajectory is not None
        rows.append((summary.name, trace_header(cell, result.robot_ids), result.trajectory))
    record_rows(path, rows)


def _write(path: Path, cell: Any, result: BatchResult) -> None:
    assert result.trajectory is not None
    write_trace(path, trace_header(cell, result.robot_ids), result.trajectory)


def _fmt_clearance(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _stats(s: RowSummary) -> list[str]:
    f = s.faults
    return [
        str(s.tests),
        str(s.success),
        f"{s.robot_task_success}/{s.robot_tasks}",
        str(s.overlaps),
        f"{f['direction-changed']}/{f['slow']}/{f['deadline']}/{f['stuck']}",
        f"{s.met_fraction:.1%}",
        f"{s.within_h_fraction:.0%}/{s.within_2h_fraction:.0%}",
        _fmt_clearance(s.min_clearance_m),
        f"{s.mean_time_over_direct:.2f}",
        f"{s.wall_s:.1f}",
    ]


def _alone_stats(s: RowSummary) -> list[str]:
    a = s.alone
    assert a is not None
    cells = [str(a.tests), str(a.success), f"{a.robot_task_success}/{a.robot_tasks}"]
    cells.append(f"within 5x M-line: {a.within_line_deadline} tests")
    cells += [""] * (len(_STAT_HEAD) - len(cells) - 2)
    return [*cells, f"{a.median_time_over_line:.2f} (M-line)", f"{a.wall_s:.1f}"]


_STAT_HEAD = [
    "no. tests",
    "no. success",
    "robot tasks ok",
    "overlaps",
    "faults dir/slow/dl/stuck",
    "met",
    "within h/2h",
    "min clear m",
    "time/direct",
    "wall s",
]


def _print_table(
    table: str, summaries: list[RowSummary], seed: int, cell: str, title: str | None = None
) -> None:
    if table == "table2":
        print(
            f"Table II. Results of several strategies on problem 2 (two robots cross); cell {cell}"
        )
        head = ["ROBOT 1", "ROBOT 2", *_STAT_HEAD]
        body = []
        for s in summaries:
            if s.method == PlannerKind.STRATEGY.value:
                names = [_robot_label(r) for r in s.robots]
                body.append([names[0], names[1], *_stats(s)])
            else:
                body.append([s.name, "(both robots)", *_stats(s)])
                if s.alone is not None:
                    body.append(["  each robot alone in the cell", "", *_alone_stats(s)])
    else:
        print(
            title
            or "Table III. Comparison of potential fields and strategy-based path planning, "
            f"problem 3 (three robots cross); cell {cell}"
        )
        head = ["PATH PLANNING METHOD", *_STAT_HEAD]
        body = []
        for s in summaries:
            body.append([s.name, *_stats(s)])
            if s.alone is not None:
                body.append(["  each robot alone in the cell", *_alone_stats(s)])
            if s.method == PlannerKind.STRATEGY.value:
                for i, r in enumerate(s.robots):
                    body.append([f"  robot {i + 1} {_robot_label(r)}"] + [""] * len(_STAT_HEAD))
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=True)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
    for line in body:
        print("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)))
    print(
        f"seed {seed}; a test = the i-th task of every robot, a success = none of them faulted; "
        "faults: direction changed / over twice the direct time / abandoned at the deadline / "
        "a field stuck; within h/2h: share of tests in which two robots came that close"
    )
    if any(s.method != PlannerKind.STRATEGY.value for s in summaries):
        print(
            f"field rows: time/direct and 'slow' against the {summaries[-1].direct_time} time"
            " (free-space: the field's own ticks for the task alone in the cell); alone: the "
            "same tasks with no peer, by the same rule, and how many arrive within 5 x M-line"
        )


def _robot_label(r: dict[str, Any]) -> str:
    if "strategy" not in r:
        return str(r["id"])
    v2 = ", ".join(f"{x:g}" for x in r["v2"])
    return f"{r['strategy']} v2 = ({v2}) s={r['local_direction']:+d}"


def _print_sweep(sweep: tuple[SweepPoint, list[SweepPoint]], tasks: int) -> None:
    best, points = sweep
    print(f"Potential-field sweep ({tasks} tasks per robot per setting)")
    print("eta      rho0_m  k_att  robot tasks ok  overlaps  faults slow/dl  time/direct")
    for p in points:
        s = p.summary
        mark = "  <- best" if p is best else ""
        print(
            f"{p.params.eta:<8g} {p.params.rho0_m:<7g} {p.params.k_att:<6g} "
            f"{s.robot_task_success:>4}/{s.robot_tasks:<9} {s.overlaps:<9} "
            f"{s.faults['slow']}/{s.faults['deadline']:<11} {s.mean_time_over_direct:.2f}{mark}"
        )
    print()
