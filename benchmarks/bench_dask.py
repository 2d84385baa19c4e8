"""Throughput of the off-line stage's batch work on each executor.

The work is what ``spp epf optimize --problem 3`` fans out: continuous
simulations of the paper's cell (r1, r2, r3 with the paper's strategies),
one batch = one simulation of ``--batch-tasks`` tasks per robot, seeds from
``batch_seeds(seed, i)``. The same batches run in-process, on the local
process pool (2 workers) and on a Dask ``LocalCluster`` with 1 and 2
single-threaded worker processes (loopback, dashboard off). For each
executor the script prints the median wall time of ``--repeats`` maps (the
executor is started once, before timing; its start-up is printed apart —
the local pool starts its processes lazily, inside the untimed warm-up),
the throughput in batches per second, and the Dask 2-worker / 1-worker
ratio. It also checks that every executor returned bit-identical results.

Usage::

    .venv/bin/python benchmarks/bench_dask.py [--batches 8] [--batch-tasks 10] [--repeats 3]
                                              [--json]

Numbers depend on the machine and on what else runs on it (this one has 2
cores shared with other work); nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

from spp_service.model.cell import load_cell
from spp_service.offline.executor import map_seeded, open_executor
from spp_service.offline.optimize import BatchOutcome, evaluate_batch
from spp_service.planner.subspace import STRATEGIES
from spp_service.sim.simulation import RobotSpec, SimSpec


def _specs(batches: int, batch_tasks: int) -> list[SimSpec]:
    cell = load_cell("paper-1.1")
    robots = tuple(
        RobotSpec(r, STRATEGIES["fold" if r == "r1" else "fold-r2"]) for r in ("r1", "r2", "r3")
    )
    spec = SimSpec(cell=cell, robots=robots, tasks_per_robot=batch_tasks, audit=False)
    return [spec] * batches


def _measure(
    name: str, dask: str | None, workers: int, specs: list[SimSpec], repeats: int, seed: int
) -> tuple[dict[str, Any], list[BatchOutcome]]:
    began = time.perf_counter()
    with open_executor(dask=dask, workers=workers) as executor:
        startup_s = time.perf_counter() - began
        map_seeded(executor, evaluate_batch, specs[:1], seed)  # warm the workers' imports
        walls, results = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            results = map_seeded(executor, evaluate_batch, specs, seed)
            walls.append(time.perf_counter() - t0)
    median = statistics.median(walls)
    row = {
        "executor": name,
        "workers": workers,
        "startup_s": round(startup_s, 3),
        "median_s": round(median, 3),
        "walls_s": [round(w, 3) for w in walls],
        "batches_per_s": round(len(specs) / median, 3),
    }
    return row, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--batch-tasks", type=int, default=10, help="tasks per robot per batch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    specs = _specs(args.batches, args.batch_tasks)
    rows, outputs = [], []
    for name, dask, workers in (
        ("in-process", None, 1),
        ("local pool", None, 2),
        ("dask LocalCluster", "local", 1),
        ("dask LocalCluster", "local", 2),
    ):
        row, results = _measure(name, dask, workers, specs, args.repeats, args.seed)
        rows.append(row)
        outputs.append(results)
    identical = all(o == outputs[0] for o in outputs)
    dask1, dask2 = rows[2]["median_s"], rows[3]["median_s"]
    document = {
        "seed": args.seed,
        "batches": args.batches,
        "batch_tasks_per_robot": args.batch_tasks,
        "repeats": args.repeats,
        "rows": rows,
        "dask_speedup_2_vs_1": round(dask1 / dask2, 3),
        "pool_speedup_2_vs_inline": round(rows[0]["median_s"] / rows[1]["median_s"], 3),
        "identical_results": identical,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(document))
        return
    print(
        f"{args.batches} batches x {args.batch_tasks} tasks/robot (Problem 3), "
        f"median of {args.repeats}:"
    )
    for row in rows:
        print(
            f"  {row['executor']:<18} workers={row['workers']}  median {row['median_s']:7.3f} s"
            f"  {row['batches_per_s']:6.3f} batches/s  (start-up {row['startup_s']:.2f} s)"
        )
    print(f"  Dask 2 workers vs 1: x{document['dask_speedup_2_vs_1']}")
    print(f"  local pool (2) vs in-process: x{document['pool_speedup_2_vs_inline']}")
    print(f"  bit-identical results on every executor: {identical}")
    load = document["load_average_1min"]
    print(f"  load average (1 min) at the end: {load} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
