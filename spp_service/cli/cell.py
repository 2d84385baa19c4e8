"""``spp cell``: run the simulated cell (the main job, README's first command).

Flags and JSON keys are a contract (docs/design.md §10); see
:mod:`spp_service.cellrun.runner` for what runs and
:mod:`spp_service.cellrun.summary` for every key of the summary.
Exit status: 0 when every job is done and no overlap was seen; 1 otherwise
(failed or unfinished jobs, an overlap, a child that failed for good); 2 bad
arguments; 130 on Ctrl-C and 143 on SIGTERM (children are stopped first).
The process exits at most :data:`EXIT_GRACE_S` after the summary is printed,
whatever a library's thread still waits for.

Paths (``--pki``, ``--trace``, ``--record``, ``--snapshot``, a ``--layout`` file) are taken
as the user typed them: ``~`` expanded, relative to the working directory.
On a terminal a progress bar shows the jobs done (``--quiet``, ``--json`` or
no terminal: none). Its stderr is a display for people: the log format
defaults to console (``--log-format json`` for JSON log lines).
"""

from __future__ import annotations

import argparse
import asyncio
import atexit
import contextlib
import os
import signal
import sys
import threading

from spp_service.cellrun.runner import CellRun, CellRunOptions
from spp_service.cellrun.summary import CellSummary
from spp_service.cli.common import add_report_flags, fail, print_json, say, user_path
from spp_service.cli.progress import progress
from spp_service.errors import ConfigError
from spp_service.ops.client import DEFAULT_ENDPOINT, DEFAULT_TLS_ENDPOINT
from spp_service.security.pki import Role

#: Seconds the process may take to exit after the summary (threads of Zenoh, atexit).
EXIT_GRACE_S = 5.0


def _exit_promptly(status: int) -> None:
    """End the process with ``status`` if its exit still hangs ``EXIT_GRACE_S`` from now.

    Only once the program is ending (the main thread has finished, and the
    interpreter waits on another thread or an exit handler): an in-process
    caller that goes on is left alone.
    """

    def force() -> None:
        if threading.main_thread().is_alive():
            return
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(status)

    timer = threading.Timer(EXIT_GRACE_S, force)
    timer.daemon = True
    timer.start()


def _layout(text: str) -> str:
    """A built-in cell's name as it is, a cell file as a path from here."""
    return str(user_path(text)) if "/" in text or text.endswith(".toml") else text


def _duration(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


async def _run_with_signals(run: CellRun) -> tuple[CellSummary, int | None]:
    """Run the cell; the first SIGINT/SIGTERM cancels it (clean stop), later ones are ignored."""
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    caught: list[int] = []

    def on_signal(signum: int) -> None:
        if not caught:
            caught.append(signum)
            say("spp cell: stopping (children first) ...", level="warning")
            task.cancel()

    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, on_signal, signum)
    try:
        summary = await run.run()
        return summary, None
    except asyncio.CancelledError:
        if not caught:
            raise
        return run.summary, caught[0]
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(signum)


def _render(args: argparse.Namespace) -> int:
    from spp_service.cellrun.inventory import load_inventory, render

    try:
        inventory = load_inventory(args.inventory)
        summary = render(inventory, args.out)
    except ConfigError as exc:
        return fail(str(exc))
    if args.json:
        print_json(summary)
        return 0
    print(f"cell {summary['cell']}: rendered into {summary['out']}")
    rows = [("provisioning/pki", "the PKI with the CA key: keep it off the robot PCs")]
    rows += [
        (f"{r}/", f"{r}'s PC: config, pki/, Zenoh config, install.sh") for r in summary["robots"]
    ]
    rows += [(f"people/{n}/", "pki/ and a Zenoh client config") for n in summary["people"]]
    rows.append(("README.md", "what goes where"))
    width = max(len(where) for where, _ in rows) + 2
    for where, what in rows:
        print(f"  {where.ljust(width)}{what}")
    return 0


def _cell(args: argparse.Namespace) -> int:
    robot_ids: tuple[str, ...] | None = None
    people: tuple[tuple[str, Role], ...] | None = None
    name, layout = args.name, args.layout
    if args.inventory is not None:
        from spp_service.cellrun.inventory import load_inventory

        try:
            inventory = load_inventory(args.inventory)
        except ConfigError as exc:
            return fail(str(exc))
        robot_ids = tuple(inventory.robots)
        people = tuple((n, r) for n, r in inventory.identities() if r is not Role.ROBOT)
        name, layout = inventory.cell.name, inventory.cell.layout
    options = CellRunOptions(
        robots=args.robots,
        jobs_per_robot=args.jobs,
        name=name,
        listen=args.listen,
        pki=args.pki,
        identity=args.identity,
        insecure=args.insecure,
        router=args.router,
        duration_s=args.duration,
        trace=args.trace,
        record=args.record,
        seed=args.seed,
        snapshot=args.snapshot,
        layout=layout,
        robot_ids=robot_ids,
        people=people,
        max_delay_s=args.max_delay,
        restart=not args.no_restart,
        keep_dir=args.keep,
        progress=False,
        console=args.console,
    )
    idle = args.jobs == 0
    bar = progress(
        0, "idle cell" if idle else "jobs", unit="s" if idle else "job", json=args.json,
        quiet=args.quiet,
    )  # fmt: skip

    def on_progress(done: int, total: int, status: str) -> None:
        bar.set(done, total)
        bar.note(status.split(" | ", 1)[-1])

    try:
        out = bar.write if bar.active else say
        run = CellRun(options, progress_out=out, on_progress=on_progress)
    except ConfigError as exc:
        bar.close()
        return fail(str(exc))

    def last_resort() -> None:  # interpreter exit with children still there
        if run.supervisor is not None:
            run.supervisor.kill_all_now()

    atexit.register(last_resort)
    try:
        summary, signum = asyncio.run(_run_with_signals(run))
    finally:
        bar.close()
        last_resort()
        atexit.unregister(last_resort)
    if summary.error is not None:
        say(f"spp cell: error: {summary.error}", level="error")
    if args.json:
        print_json(summary.to_json())
    else:
        for line in summary.to_text():
            print(line)
    status = 128 + signum if signum is not None else 0 if summary.success else 1
    _exit_promptly(status)
    return status


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``spp cell``."""
    p = subparsers.add_parser(
        "cell",
        help="run the simulated cell: emulated controllers, services, dispatcher, monitor",
        description="Run the simulated multi-robot cell to completion (docs/design.md §10).",
    )
    add_report_flags(p)
    p.add_argument(
        "--robots", type=int, default=3, help="robots to run (default 3, the paper's cell)"
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=3,
        help="pick-and-place jobs PER ROBOT, back and forth between its side tables "
        "(default 3; 0 = idle cell for --duration)",
    )
    p.add_argument("--name", default="lab", help="cell name, keys under spp/<name>/ (default lab)")
    p.add_argument(
        "--listen",
        default=None,
        help="Zenoh endpoint for outside clients like spp dispatch "
        f"(default {DEFAULT_TLS_ENDPOINT}; {DEFAULT_ENDPOINT} with --insecure)",
    )
    p.add_argument(
        "--pki",
        type=user_path,
        default=None,
        metavar="DIR",
        help="use this PKI folder (spp pki init) instead of a fresh one in the run folder, "
        "so outside operator tools can join with --pki DIR --as NAME",
    )
    p.add_argument(
        "--as",
        dest="identity",
        default="cell",
        metavar="NAME",
        help="the runner's own identity in the PKI, an operator (default cell)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP, no authentication or access control (debugging only; said at start)",
    )
    p.add_argument(
        "--router",
        action="store_true",
        help="run the cell through a Zenoh router (spp router on --listen, its identity "
        "'router' an observer in the PKI); services and the runner are its clients",
    )
    p.add_argument(
        "--duration",
        type=_duration,
        default=None,
        help="seconds: how long an idle cell (--jobs 0) runs (default 10); with jobs, the time "
        "limit of the run (default 60 + 40 per job)",
    )
    p.add_argument(
        "--trace",
        type=user_path,
        default=None,
        help="write a trace (JSON Lines, docs/design.md §10)",
    )
    p.add_argument(
        "--record",
        type=user_path,
        default=None,
        metavar="FILE.mcap",
        help="record the run as MCAP for Foxglove: states, events, liveliness, serial use, "
        "trace rows and the cell's scene (docs/recording.md; needs spp[record])",
    )
    p.add_argument(
        "--snapshot",
        type=user_path,
        default=None,
        help="PNG of the cell at the moment of minimum clearance",
    )
    p.add_argument(
        "--layout",
        type=_layout,
        default="paper-1.1",
        help="built-in cell or cell TOML file (default paper-1.1)",
    )
    p.add_argument(
        "--max-delay",
        type=float,
        default=2.0,
        help="random pause before each job, 0..S s (default 2)",
    )
    p.add_argument("--no-restart", action="store_true", help="do not restart a crashed service")
    p.add_argument(
        "--keep", action="store_true", help="keep the run folder (configs, journals, logs)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--console",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="ADDR",
        help="also serve the operator console (spp console) at HOST:PORT on the loopback "
        "(default 127.0.0.1:8765; port 0 = a free one) and print its URL",
    )
    p.add_argument(
        "--inventory",
        type=user_path,
        default=None,
        metavar="FILE",
        help="run the cell of this inventory (its name, layout, robots and people) on this "
        "machine (deploy/inventory.toml)",
    )
    p.set_defaults(func=_cell, default_log_format="console")
    sub = p.add_subparsers(dest="cell_command", metavar="[render]", required=False)
    r = sub.add_parser(
        "render",
        help="render every PC's files from a cell inventory",
        description="From one inventory (deploy/inventory.toml): each robot PC's service "
        "config, PKI copy, Zenoh config and install steps, the people's identities, and the "
        "provisioning PKI (docs/cell.md).",
    )
    r.add_argument("inventory", type=user_path, metavar="INVENTORY", help="inventory TOML")
    r.add_argument(
        "--out", type=user_path, required=True, metavar="DIR", help="folder to write (new)"
    )
    r.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    r.set_defaults(func=_render)
