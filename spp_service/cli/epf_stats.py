"""``spp epf nmin`` and ``spp epf optimize``: EPF statistics and the strategy search.

- ``nmin`` prints eq. 11 (docs/design.md §10: ``{"n_min", "n_min_ceil"}``).
- ``optimize`` runs the Nelder–Mead search of Section 2.2.3 for Problem 2 or 3
  and writes (or updates) a strategy table (docs/design.md §5).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
from pathlib import Path
from typing import Any

import structlog

from spp_service.cli.common import add_report_flags, fail, print_json
from spp_service.cli.progress_map import progress_wanted
from spp_service.errors import ConfigError, SppError
from spp_service.offline.executor import fork_if_available, open_executor
from spp_service.offline.optimize import (
    DEFAULT_FREE,
    Estimate,
    OptimizeResult,
    Progress,
    optimize_strategies,
    problem_robots,
    result_entries,
)
from spp_service.offline.stats import n_min
from spp_service.planner.strategy_table import load_table, update_table_file


def register(subparsers: Any) -> None:
    """Add ``nmin`` and ``optimize`` to the ``spp epf`` group."""
    nmin = subparsers.add_parser(
        "nmin",
        help="minimum number of trials to tell two fault probabilities apart (eq. 11)",
        description=(
            "Eq. 11 of the paper as printed, with one-sided quantiles z_{1-alpha}, z_{1-beta}. "
            "With the paper's p0=0.5, pa=0.45, alpha=beta=0.3 it gives 109.4, not the "
            "paper's 157 (which matches alpha=beta~0.265); the sweeps keep N=157 by default."
        ),
    )
    nmin.add_argument("--p0", type=float, required=True, help="fault probability under H0")
    nmin.add_argument("--pa", type=float, required=True, help="fault probability under Ha")
    nmin.add_argument("--alpha", type=float, required=True, help="type I error, in (0, 1)")
    nmin.add_argument("--beta", type=float, required=True, help="type II error, in (0, 1)")
    add_report_flags(nmin)
    nmin.set_defaults(func=_nmin)

    opt = subparsers.add_parser(
        "optimize",
        help="Nelder-Mead search of the strategies of Problem 2 or 3; writes a strategy table",
        description=(
            "Section 2.2.3: minimise the estimated probability of fault P(Lambda) of the moving "
            "robots' strategies over the continuous simulation, with common random numbers "
            "(every evaluation runs the same tasks), then re-estimate the start and the best "
            "strategy on fresh tasks with a Wilson 90%% interval and write/update a strategy "
            "table (docs/design.md section 5)."
        ),
    )
    opt.add_argument("--problem", type=int, choices=(2, 3), required=True)
    opt.add_argument(
        "--tasks", type=int, default=60, help="tasks per robot per evaluation (default 60)"
    )
    opt.add_argument(
        "--fresh-tasks",
        type=int,
        default=None,
        help="tasks per robot for the final fresh estimates (default: --tasks)",
    )
    opt.add_argument(
        "--batch-tasks",
        type=int,
        default=10,
        help="tasks per robot in one simulation batch (default 10; results do not depend "
        "on the number of workers)",
    )
    opt.add_argument(
        "--max-evals", type=int, default=20, help="objective evaluations at most (default 20)"
    )
    opt.add_argument(
        "--start",
        default="paper",
        help="start strategy: a name (go-up, fold, fold-r2, ...) for every robot, a comma "
        "list with one name per robot, or 'paper' (fold for r1, fold-r2 for the others, "
        "the paper's Table III; default)",
    )
    opt.add_argument(
        "--free",
        default=",".join(DEFAULT_FREE),
        help="components of v2 searched, from nu,alpha,beta,gamma,delta (default alpha,beta,"
        "gamma: nu = delta = 0)",
    )
    opt.add_argument("--step", type=float, default=0.3, help="initial simplex step (default 0.3)")
    opt.add_argument(
        "--bound",
        type=float,
        default=None,
        help="each component stays in [-bound, bound] (default 2, or 1.25 x the largest "
        "start component)",
    )
    opt.add_argument("--cell", default="paper-1.1", help="cell name or TOML file")
    opt.add_argument(
        "--robots",
        default=None,
        help="the moving robots, a comma list (default: Problem 3 every robot of the cell, "
        "Problem 2 the first robot and its first interacting peer)",
    )
    opt.add_argument(
        "--finished",
        choices=("rest", "stay"),
        default="stay",
        help="where a robot that has done its batch's tasks waits: its last task end "
        "(default, as the paper's tables) or its rest posture (docs/reproduction.md)",
    )
    opt.add_argument(
        "--delay-max", type=float, default=None, help="longest random delay before a task, s"
    )
    opt.add_argument(
        "--out",
        default="strategies.json",
        help="strategy table to write or update (default strategies.json)",
    )
    opt.add_argument(
        "--manual",
        action="store_true",
        help="no search: estimate the start strategies and record them as method 'manual'",
    )
    opt.add_argument(
        "--dask",
        default=None,
        metavar="ADDR",
        help="run batches on the Dask scheduler at ADDR (tcp://host:8786), or 'local' for a "
        "private LocalCluster",
    )
    opt.add_argument("--workers", type=int, default=None, help="local processes (default: cores)")
    add_report_flags(opt)
    opt.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    opt.set_defaults(func=_optimize)


def _command_line(args: argparse.Namespace) -> str:
    """The optimize command with every effective option spelled out (for ``created_by``).

    Defaults are written too, so the run can be repeated even if a default
    changes later. ``--json`` and ``--dask``/``--workers`` are left out: they
    change neither the strategies nor the numbers.
    """
    parts = ["spp", "epf", "optimize", "--problem", str(args.problem)]
    for flag, value in (
        ("--tasks", args.tasks),
        ("--fresh-tasks", args.tasks if args.fresh_tasks is None else args.fresh_tasks),
        ("--batch-tasks", args.batch_tasks),
        ("--max-evals", args.max_evals),
        ("--start", args.start),
        ("--free", args.free),
        ("--step", args.step),
        ("--bound", args.bound),
        ("--cell", args.cell),
        ("--robots", args.robots),
        ("--finished", None if args.finished == "stay" else args.finished),
        ("--delay-max", args.delay_max),
        ("--out", args.out),
        ("--seed", args.seed),
    ):
        if value is not None:
            parts += [flag, str(value)]
    if args.manual:
        parts.append("--manual")
    return shlex.join(parts)


def _check_out(out: str, cell: str) -> None:
    """Refuse an ``--out`` that could not be written or merged, before the run starts.

    Raises:
        ConfigError: the directory is missing or not writable, or the existing
            table is invalid or belongs to another cell.
    """
    path = Path(out)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir() or not os.access(directory, os.W_OK):
        raise ConfigError(f"--out {out!r}: directory {str(directory)!r} is missing or not writable")
    if path.exists():
        existing = load_table(path)
        if existing.cell != cell:
            raise ConfigError(
                f"--out {out!r} is a strategy table for cell {existing.cell!r}, not {cell!r}"
            )


def _start_strategies(
    spec: str, robots: tuple[str, ...]
) -> list[tuple[str, tuple[float, ...], int]]:
    """Resolve ``--start`` to (name, v2, local_direction) per robot.

    Raises:
        ConfigError: an unknown name or a list of the wrong length.
    """
    from spp_service.planner.subspace import STRATEGIES

    if spec == "paper":
        names = ["fold" if r == "r1" else "fold-r2" for r in robots]
    else:
        names = [n.strip() for n in spec.split(",")]
        if len(names) == 1:
            names = names * len(robots)
    if len(names) != len(robots):
        raise ConfigError(
            f"--start must name one strategy or one per robot {list(robots)}, got {spec!r}"
        )
    out = []
    for name in names:
        if name not in STRATEGIES:
            raise ConfigError(
                f"--start: unknown strategy {name!r} (known: {', '.join(sorted(STRATEGIES))})"
            )
        strategy = STRATEGIES[name]
        out.append((name, tuple(float(c) for c in strategy.v2), int(strategy.local_direction)))
    return out


def _optimize(args: argparse.Namespace) -> int:
    from spp_service.model.cell import load_cell

    log = structlog.get_logger("spp.epf.optimize")
    try:
        cell = load_cell(args.cell)
        named = None if args.robots is None else [r.strip() for r in args.robots.split(",")]
        robots = problem_robots(cell, args.problem, named)
        start = _start_strategies(args.start, robots)
        free = tuple(n.strip() for n in args.free.split(",") if n.strip())
        _check_out(args.out, cell.name)  # before minutes of simulation, not after
        sim_options: dict[str, Any] = {"park": args.finished == "rest"}
        if args.delay_max is not None:
            sim_options["delay_max_s"] = args.delay_max
        # the pool forked from here (nothing has started a thread): its workers begin with
        # the simulator imported
        with open_executor(args.dask, args.workers, fork_if_available()) as executor:
            log.info("optimize", problem=args.problem, executor=repr(executor), tasks=args.tasks)
            result = optimize_strategies(
                executor,
                cell,
                args.problem,
                start,
                tasks=args.tasks,
                max_evals=args.max_evals,
                fresh_tasks=args.fresh_tasks,
                batch_tasks=args.batch_tasks,
                seed=args.seed,
                free=free,
                step=args.step,
                bound=args.bound,
                progress=None
                if args.manual
                else Progress(args.max_evals, enabled=progress_wanted(args)),
                sim_options=sim_options,
                search=not args.manual,
                robots=robots,
            )
        entries = result_entries(result, "manual" if args.manual else "nelder-mead")
        table = update_table_file(args.out, cell.name, entries, _command_line(args))
    except SppError as exc:
        return fail(str(exc))
    document = result.to_json()
    document["out"] = str(args.out)
    document["entries"] = [e.model_dump(mode="json") for e in entries]
    document["created_by"] = table.created_by
    if args.json:
        print_json(document)
    else:
        _print_summary(result, args.out)
    return 0


def _fmt(estimate: Estimate) -> str:
    if estimate.degenerate is not None:
        return f"degenerate ({estimate.degenerate})"
    e = estimate.interval()
    return f"P = {e.p:.3f} [{e.ci[0]:.3f}, {e.ci[1]:.3f}] ({e.faults}/{e.n} tasks)"


def _print_summary(result: OptimizeResult, out: str) -> None:
    print(
        f"Problem {result.problem} on {result.cell}: {result.search.evaluations} evaluations "
        f"of {result.tasks} tasks/robot, {result.wall_s:.1f} s ({result.search.message})"
    )
    for robot, name, v2, best in zip(
        result.robots, result.start_names, result.start_v2, result.best_v2, strict=True
    ):
        start = ", ".join(f"{c:.2f}" for c in v2)
        found = ", ".join(f"{c:.3f}" for c in best)
        print(f"  {robot}: start {name} ({start}) -> v2 = ({found})")
    print(f"  search tasks: start {_fmt(result.search_start)}; best {_fmt(result.search_best)}")
    print(
        f"  fresh tasks ({result.fresh_tasks}/robot, 90% Wilson): start "
        f"{_fmt(result.fresh_start)}; best {_fmt(result.fresh_best)}"
    )
    print(f"  best vs start on fresh tasks: {result.fresh_verdict}")
    print(f"  strategy table written: {out}")


def _nmin(args: argparse.Namespace) -> int:
    try:
        value = n_min(args.p0, args.pa, args.alpha, args.beta)
    except SppError as exc:
        return fail(str(exc))
    ceil = math.ceil(value - 1e-9)
    if args.json:
        print_json({"n_min": value, "n_min_ceil": ceil})
    else:
        print(
            f"N_min = {value:.1f} (eq. 11; at least {ceil} trials) for p0={args.p0:g}, "
            f"pa={args.pa:g}, alpha={args.alpha:g}, beta={args.beta:g}"
        )
    return 0
