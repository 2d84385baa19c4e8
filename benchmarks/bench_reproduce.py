"""The simulator's pace: ticks per second and Table III wall time, before and now.

Usage::

    .venv/bin/python benchmarks/bench_reproduce.py [--tasks 300] [--field-tasks 50]
                                                   [--seed 1] [--workers 2] [--rounds 2]
                                                   [--ticks python,before,compiled]

The simulators (``--ticks``) run the same rows in the same minutes, alternately,
``--rounds`` times each: ``python`` is the reference tick (every decision through
``Scene``, ``plan_step`` and the capsules in Python); ``before`` the simulator
before its strategy tick loop, the fields' motion test and the audit's distances
were compiled (each decision of :mod:`spp_service.sim.compiled_tick` in a Python
loop, the other two in numpy);
``compiled`` the simulator now (the loop of :mod:`spp_service.sim.compiled_loop`,
the motion test of :mod:`spp_service.sim.compiled_field`, the audit's compiled
distances). All give the same outcome bit for bit
(tests/sim/test_simulation_speed.py, tests/sim/test_compiled_field.py,
tests/sim/test_audit_compiled.py); the
script checks the task records, audits and alone runs of each row agree too.

Printed, as one JSON document:

- ``rows``: per Table III row and simulator, the median in-process wall time of
  ``run_batch`` with and without the audit, of the field rows' alone runs
  (``alone_s``), the simulated cell's ticks per second (simulated ticks over
  the wall time without the audit) and how much of the row the audit takes;
- ``table3``: the wall time of the whole table as ``spp reproduce table3``
  runs it (every row, then the field rows' alone runs) in-process and through a
  process pool of ``--workers`` (start-up included), per simulator;
- the 1-minute load average beside every timing (the machine is shared).

``--commands BEFORE`` instead times the commands themselves, each as a process of its
own (imports, numba's cache, pool start-up included), alternately with the sources at
``BEFORE`` (a checkout of the simulator to compare with, e.g. ``git archive <commit> | tar
-x -C BEFORE``) and this checkout, ``--rounds`` times after one untimed run of each (which
fills a cold cache): ``spp reproduce table3 --tasks N --json --workers 1`` and ``--workers
2``, and ``spp reproduce cell --cell line-6 --tasks N --seed 1 --no-pairs --json
--workers 2`` (``--finished stay`` here: the before's behaviour). Printed per command and
checkout: the wall and user+system CPU seconds of each round (the process and its
children), the 1-minute load beside it, and whether the two checkouts' JSON documents are
the same (``wall_s``, ``finished`` and the strategy table's path left out).

Nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

from spp_service.model.cell import load_cell
from spp_service.offline.executor import open_executor
from spp_service.sim import audit as sim_audit
from spp_service.sim import potential_fields, simulation
from spp_service.sim.field_time import AloneOutcome, alone_outcomes, with_free_space_rule
from spp_service.sim.simulation import BatchResult, SimSpec, run_batch
from spp_service.sim.tables import table3_rows

TICKS = ("python", "before", "compiled")
"""The simulators compared: ``python`` the reference tick everywhere; ``before`` the
simulator before its tick loop, the fields' motion test and the audit's distances were
compiled (the strategy decision compiled, its loop Python, the other two numpy);
``compiled`` the simulator now."""


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _run(item: tuple[SimSpec, int, str]) -> tuple[BatchResult, float, float]:
    """``run_batch`` on the named simulator: result, wall and CPU seconds (the function the
    pool maps)."""
    spec, seed, tick = item
    chosen, motion = simulation._fused, potential_fields.COMPILED_MOTION_TEST
    distances, loop = sim_audit.COMPILED_BOX_DISTANCE, simulation.COMPILED_LOOP
    simulation.COMPILED_LOOP = tick == "compiled"
    if tick == "python":
        simulation._fused = lambda *_: False
    potential_fields.COMPILED_MOTION_TEST = tick == "compiled"
    sim_audit.COMPILED_BOX_DISTANCE = tick == "compiled"
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        result = run_batch(spec, seed)
        return result, time.perf_counter() - t0, time.process_time() - c0
    finally:
        simulation._fused = chosen
        potential_fields.COMPILED_MOTION_TEST = motion
        sim_audit.COMPILED_BOX_DISTANCE = distances
        simulation.COMPILED_LOOP = loop


def _run_alone(item: tuple[SimSpec, int, str]) -> tuple[tuple[AloneOutcome, ...], float, float]:
    """A field row's alone runs (``spp reproduce``'s default) on the named simulator, timed."""
    spec, seed, tick = item
    motion = potential_fields.COMPILED_MOTION_TEST
    potential_fields.COMPILED_MOTION_TEST = tick == "compiled"
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        result = alone_outcomes(spec, seed)
        return result, time.perf_counter() - t0, time.process_time() - c0
    finally:
        potential_fields.COMPILED_MOTION_TEST = motion


def _table(specs: list[SimSpec], seed: int, workers: int, tick: str) -> dict[str, Any]:
    """The whole table as ``spp reproduce table3`` runs it: every row, then the field rows'
    alone runs, through ``workers`` processes (1: in-process), pool start-up included."""
    load = _load()
    t0 = time.perf_counter()
    with open_executor(workers=workers) as executor:
        runs = executor.map(_run, [(spec, seed, tick) for spec in specs])
        fields = [spec for spec in specs if spec.planner.is_field]
        alone = executor.map(_run_alone, [(spec, seed, tick) for spec in fields])
    return {
        "tick": tick,
        "workers": workers,
        "wall_s": round(time.perf_counter() - t0, 3),
        # CPU of the runs themselves (in their processes; start-up not counted)
        "runs_cpu_s": round(sum(r[2] for r in runs) + sum(a[2] for a in alone), 3),
        "load_1min": load,
    }


def _timed_command(argv: list[str], tree: str) -> tuple[float, float, dict[str, Any]]:
    """Run ``argv`` with the package at ``tree``: wall s, CPU s (user + system of the
    process and its children) and its JSON document without the wall times."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([tree, os.path.join(tree, "drivers")])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, _without_walls(json.loads(done.stdout))


_NOT_COMPARED = ("wall_s", "finished", "strategy_table")


def _without_walls(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _without_walls(v) for k, v in doc.items() if k not in _NOT_COMPARED}
    if isinstance(doc, list):
        return [_without_walls(v) for v in doc]
    return doc


def _commands(before: str, tasks: int, rounds: int) -> dict[str, Any]:
    """The ``--commands`` comparison (module docstring)."""
    spp = os.path.join(os.path.dirname(sys.executable), "spp")
    now = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    table3 = [spp, "reproduce", "table3", "--tasks", str(tasks), "--json"]
    cell = [spp, "reproduce", "cell", "--cell", "line-6", "--tasks", str(tasks)]
    cell += ["--seed", "1", "--no-pairs", "--json", "--workers", "2"]
    commands = {
        "table3, 1 worker": ([*table3, "--workers", "1"], []),
        "table3, 2 workers": ([*table3, "--workers", "2"], []),
        "cell line-6, 2 workers": (cell, ["--finished", "stay"]),
    }
    out: dict[str, Any] = {"before": before, "now": now, "commands": {}}
    for name, (argv, now_only) in commands.items():
        runs: dict[str, list[dict[str, float]]] = {"before": [], "now": []}
        docs: dict[str, Any] = {}
        for rnd in range(rounds + 1):
            for label, tree, extra in (("before", before, []), ("now", now, now_only)):
                load = _load()
                wall, cpu, docs[label] = _timed_command(argv + extra, tree)
                if rnd:  # the first round fills numba's cache
                    runs[label].append(
                        {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "load_1min": load}
                    )
        out["commands"][name] = {
            "argv": argv[1:],
            **runs,
            "median_wall_s": {
                k: statistics.median(r["wall_s"] for r in v) for k, v in runs.items()
            },
            "median_cpu_s": {k: statistics.median(r["cpu_s"] for r in v) for k, v in runs.items()},
            "same_document": docs["before"] == docs["now"],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=300)
    parser.add_argument("--field-tasks", type=int, default=50, help="as spp reproduce's default")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--cell", default="paper-1.1")
    parser.add_argument(
        "--ticks", default=",".join(TICKS), help=f"the simulators compared (of {', '.join(TICKS)})"
    )
    parser.add_argument(
        "--commands",
        metavar="BEFORE",
        default=None,
        help="time the commands against the sources at BEFORE instead (module docstring)",
    )
    args = parser.parse_args()
    if args.commands is not None:
        print(json.dumps(_commands(args.commands, args.tasks, args.rounds), indent=2))
        return
    ticks_run = tuple(t for t in args.ticks.split(",") if t)
    if not ticks_run or any(t not in TICKS for t in ticks_run):
        parser.error(f"--ticks: a comma-separated choice of {', '.join(TICKS)}")
    cell = load_cell(args.cell)
    rows = table3_rows(cell, args.tasks, field_tasks=args.field_tasks)
    specs = [with_free_space_rule(row.spec, args.seed) for row in rows]  # as spp reproduce
    for spec in specs:  # imports and compiled code loaded before any timing
        for tick in ticks_run:
            _run((dataclasses.replace(spec, tasks_per_robot=2), args.seed, tick))
    out: dict[str, Any] = {
        "tasks_per_robot": args.tasks,
        "field_tasks_per_robot": args.field_tasks,
        "seed": args.seed,
        "rounds": args.rounds,
        "cores": os.cpu_count(),
        "load_1min_start": _load(),
        "rows": [],
    }
    for row, row_spec in zip(rows, specs, strict=True):
        walls: dict[str, dict[str, list[float]]] = {
            t: {"audit": [], "no_audit": [], "alone": []} for t in ticks_run
        }
        cpus: dict[str, dict[str, list[float]]] = {
            t: {"audit": [], "no_audit": [], "alone": []} for t in ticks_run
        }
        loads: list[float] = []
        tasks: dict[str, object] = {}
        alone: dict[str, object] = {}
        ticks = 0
        for _ in range(args.rounds):
            for tick in ticks_run:
                for audit in (True, False):
                    loads.append(_load())
                    spec = dataclasses.replace(row_spec, audit=audit)
                    result, wall, cpu = _run((spec, args.seed, tick))
                    walls[tick]["audit" if audit else "no_audit"].append(wall)
                    cpus[tick]["audit" if audit else "no_audit"].append(cpu)
                    tasks[tick] = (result.tasks, result.audit) if audit else tasks.get(tick)
                    ticks = result.ticks
                if row.spec.planner.is_field:
                    alone[tick], wall, cpu = _run_alone((row.spec, args.seed, tick))
                    walls[tick]["alone"].append(wall)
                    cpus[tick]["alone"].append(cpu)
        entry: dict[str, Any] = {"name": row.name, "ticks": ticks, "load_1min": loads}
        for tick in ticks_run:
            with_audit = statistics.median(walls[tick]["audit"])
            without = statistics.median(walls[tick]["no_audit"])
            entry[tick] = {
                "wall_s": round(with_audit, 3),
                "wall_no_audit_s": round(without, 3),
                "ticks_per_s": round(ticks / without, 1),
                "audit_share": round(1.0 - without / with_audit, 3),
                "cpu_s": round(statistics.median(cpus[tick]["audit"]), 3),
                "cpu_no_audit_s": round(statistics.median(cpus[tick]["no_audit"]), 3),
            }
            if walls[tick]["alone"]:
                entry[tick]["alone_s"] = round(statistics.median(walls[tick]["alone"]), 3)
                entry[tick]["alone_cpu_s"] = round(statistics.median(cpus[tick]["alone"]), 3)
        first, last = ticks_run[0], ticks_run[-1]
        entry["speedup_no_audit"] = round(
            entry[first]["wall_no_audit_s"] / entry[last]["wall_no_audit_s"], 2
        )
        entry["speedup_with_audit"] = round(entry[first]["wall_s"] / entry[last]["wall_s"], 2)
        entry["cpu_speedup_with_audit"] = round(entry[first]["cpu_s"] / entry[last]["cpu_s"], 2)
        # the task records and the audit (overlaps, distances) of every simulator agree
        entry["identical_tasks"] = all(tasks[t] == tasks[first] for t in ticks_run)
        if alone:
            entry["identical_alone"] = all(alone[t] == alone[first] for t in ticks_run)
        out["rows"].append(entry)
    out["table3"] = [
        _table(specs, args.seed, workers, tick)
        for _ in range(args.rounds)
        for workers in sorted({1, args.workers})
        for tick in ticks_run
    ]
    out["load_1min_end"] = _load()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
