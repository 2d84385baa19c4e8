"""Throughput of the off-line stage's batch work on each executor.

The work is what ``spp epf optimize --problem 3`` fans out: continuous
simulations of the paper's cell (r1, r2, r3 with the paper's strategies),
one batch = one simulation of ``--batch-tasks`` tasks per robot, seeds from
``batch_seeds(seed, i)``. The same batches run in-process, on the local
process pool (2 workers) and on a Dask ``LocalCluster`` with 1 and 2
single-threaded worker processes (loopback, dashboard off). Every executor
is started and warmed up first (its start-up printed apart — the local pool
starts its processes lazily, inside the untimed warm-up); then the maps are
timed in turns, one of each executor per repeat, so that every repeat compares
them within the same minute of a shared machine. For each executor the script
prints the median wall time of ``--repeats`` maps,
the throughput in batches per second, and the Dask 2-worker / 1-worker
ratio. It also checks that every executor returned bit-identical results.

``--size`` first measures what a batch costs on this machine and sizes the
batches: :func:`spp_service.offline.executor.batch_units` with a batch's own
cost (its fixed part — workload, scenes, subspaces, result — and its
serialisation; the round trip is paid per chunk), then the batches rounded
down to whole chunks, a multiple of ``CHUNKS_PER_WORKER`` x 2 workers, so
both workers get the same work. It measures the compute per simulated task
and a batch's fixed part (batches of 1 and 4 tasks per robot, in-process),
the Dask round trip of an empty task (a map of ``CHUNKS_PER_WORKER`` items
on one worker, one task each, submitted together: submit, schedule, run,
gather, per task) and the pickled size and time of one batch's arguments and
result (serialisation). The executors cut a map
into chunks (about ``CHUNKS_PER_WORKER`` per worker, one Dask task each), so
the round trip is paid per chunk, not per batch. From those it prints a model
of the wall time of B batches on N single-threaded workers, C = min(B, 4 N)
chunks of B / C batches,

    T(N) = C t_task + ceil(C / N) (B / C) (t_batch + t_ser)

(the scheduler hands out the chunks one after the other, the workers compute
in parallel), its speed-up over one process, B t_batch / T(N), and the worker
count where it stops scaling: where the scheduling term C t_task = 4 N t_task
grows as large as the compute term B t_batch / N, N* = sqrt(B t_batch / (4
t_task)).

Usage::

    .venv/bin/python benchmarks/bench_dask.py [--batches 8] [--batch-tasks 10] [--repeats 3]
                                              [--json] [--size --tasks 80]

Numbers depend on the machine and on what else runs on it (this one has 2
cores shared with other work); nothing here is asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pickle
import statistics
import time
from typing import Any

from spp_service.model.cell import load_cell
from spp_service.offline.executor import (
    CHUNKS_PER_WORKER,
    MAX_SCHEDULING_SHARE,
    SeededBatch,
    batch_seed,
    batch_units,
    map_seeded,
    open_executor,
)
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


EXECUTORS: tuple[tuple[str, str | None, int], ...] = (
    ("in-process", None, 1),
    ("local pool", None, 2),
    ("dask LocalCluster", "local", 1),
    ("dask LocalCluster", "local", 2),
)


def _measure_all(
    specs: list[SimSpec], repeats: int, seed: int
) -> tuple[list[dict[str, Any]], list[list[BatchOutcome]]]:
    """Every executor of :data:`EXECUTORS` started and warmed up first, then the maps timed
    in turns (in-process, pool, Dask 1, Dask 2, in-process, ...): each repeat compares
    the executors within the same minute of a shared machine."""
    with contextlib.ExitStack() as stack:
        opened = []
        for _name, dask, workers in EXECUTORS:
            began = time.perf_counter()
            executor = open_executor(dask=dask, workers=workers)
            stack.enter_context(executor)
            startup_s = time.perf_counter() - began
            # every worker started and its imports and kernels loaded before timing (a
            # pool sized for one item would be started again, larger, inside a timed map)
            map_seeded(executor, evaluate_batch, specs[:1] * workers, seed)
            opened.append((executor, startup_s))
        walls: list[list[float]] = [[] for _ in EXECUTORS]
        loads: list[list[float]] = [[] for _ in EXECUTORS]
        results: list[list[BatchOutcome]] = [[] for _ in EXECUTORS]
        for _ in range(repeats):
            for i, (executor, _startup) in enumerate(opened):
                loads[i].append(round(os.getloadavg()[0], 2))
                t0 = time.perf_counter()
                results[i] = map_seeded(executor, evaluate_batch, specs, seed)
                walls[i].append(time.perf_counter() - t0)
    rows = []
    for (name, _dask, workers), (_executor, startup_s), w, ld in zip(
        EXECUTORS, opened, walls, loads, strict=True
    ):
        median = statistics.median(w)
        rows.append(
            {
                "executor": name,
                "workers": workers,
                "startup_s": round(startup_s, 3),
                "median_s": round(median, 3),
                "walls_s": [round(x, 3) for x in w],
                "batches_per_s": round(len(specs) / median, 3),
                "load_1min": ld[0],
                "load_1min_end": ld[-1],
            }
        )
    return rows, results


def _noop(x: int) -> int:
    return x


def _sizing(tasks: int, workers: int) -> dict[str, Any]:
    """Measure unit cost, scheduling and serialisation; size the batches; the model."""
    probe = _specs(1, 4)[0]
    evaluate_batch(probe, 0)  # imports and compiled code loaded
    one = _specs(1, 1)[0]
    t0 = time.perf_counter()
    evaluate_batch(one, 1)
    t_one = time.perf_counter() - t0
    t0 = time.perf_counter()
    outcome = evaluate_batch(probe, 1)
    t_four = time.perf_counter() - t0
    # a batch costs a fixed part (its workload, scenes, subspaces, result) plus its tasks
    unit_s = max((t_four - t_one) / 3, 1e-6)
    fixed_s = max(t_one - unit_s, 0.0)
    batch = SeededBatch(evaluate_batch, probe, batch_seed(1, 0))
    t0 = time.perf_counter()
    payload = pickle.dumps(batch) + pickle.dumps(outcome)
    pickle.loads(pickle.dumps(batch))
    ser_s = time.perf_counter() - t0
    with open_executor(dask="local", workers=1) as executor:
        executor.map(_noop, list(range(4)))
        rounds = []
        for _ in range(10):  # a map of CHUNKS_PER_WORKER items on one worker: one task each
            t0 = time.perf_counter()
            executor.map(_noop, list(range(CHUNKS_PER_WORKER)))
            rounds.append((time.perf_counter() - t0) / CHUNKS_PER_WORKER)
    sched_s = statistics.median(rounds)
    # The executors send a chunk of batches per task (CHUNKS_PER_WORKER a worker): the
    # round trip is paid per chunk, a batch's own cost is its serialisation. So: the
    # smallest batch whose serialisation stays under the share, then as many batches
    # as make whole chunks (a multiple of CHUNKS_PER_WORKER x workers, so every worker
    # gets the same work), and the share of the chunks' round trips in a worker's work.
    per_batch = batch_units(tasks, unit_s, fixed_s + ser_s, workers)
    chunks = CHUNKS_PER_WORKER * workers
    batches = max(chunks, (max(1, tasks // per_batch) // chunks) * chunks)
    per_batch = max(1, tasks // batches)
    worker_work = batches * per_batch * unit_s / workers
    return {
        "batch_fixed_s": round(fixed_s, 5),
        "batches": batches,
        "chunk_round_trips_share": round(CHUNKS_PER_WORKER * sched_s / worker_work, 4),
        "unit_s": round(unit_s, 5),
        "sched_s_per_task": round(sched_s, 5),
        "ser_s_per_task": round(ser_s, 5),
        "ser_bytes_per_task": len(payload),
        "batch_tasks": per_batch,
        # a batch's own overhead (fixed part and serialisation) over its tasks' compute
        "batch_overhead_share": round((fixed_s + ser_s) / (per_batch * unit_s), 4),
        "target_share": MAX_SCHEDULING_SHARE,
    }


def _model(sizing: dict[str, Any], batches: int, workers: int) -> dict[str, Any]:
    """T(N) = C t_task + ceil(C / N) (B / C) (t_batch + t_ser), C = min(B, 4 N) chunks."""
    t_batch = sizing["batch_fixed_s"] + sizing["batch_tasks"] * sizing["unit_s"]
    task, ser = sizing["sched_s_per_task"], sizing["ser_s_per_task"]
    chunks = min(batches, CHUNKS_PER_WORKER * workers)
    per_chunk = batches / chunks
    total = batches * t_batch
    scheduling = chunks * task
    compute = math.ceil(chunks / workers) * per_chunk * (t_batch + ser)
    wall = scheduling + compute
    limit = "task count (fewer batches than workers)" if batches < workers else "compute"
    if scheduling > compute:
        limit = "scheduler (one chunk after the other)"
    elif ser > 0.05 * t_batch:
        limit = "serialisation"
    return {
        "workers": workers,
        "chunks": chunks,
        "wall_s": round(wall, 3),
        "speedup": round(total / wall, 2),
        "limit": limit,
    }


def _scaling_limit(sizing: dict[str, Any], batches: int) -> dict[str, Any]:
    """Where more workers stop paying: the chunks' scheduling as long as the compute share."""
    t_batch = sizing["batch_fixed_s"] + sizing["batch_tasks"] * sizing["unit_s"]
    total = batches * t_batch
    task = max(sizing["sched_s_per_task"], 1e-9)
    n_star = math.sqrt(total / (CHUNKS_PER_WORKER * task))
    return {
        "work_s": round(total, 3),
        "round_trip_s_per_chunk": round(task, 5),
        "workers_where_scaling_stops": round(n_star, 1),
        "best_speedup_model": round(total / (2 * math.sqrt(CHUNKS_PER_WORKER * task * total)), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--batch-tasks", type=int, default=10, help="tasks per robot per batch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--size", action="store_true", help="size the batches (5 %% rule)")
    parser.add_argument("--tasks", type=int, default=80, help="with --size: tasks per robot")
    args = parser.parse_args()
    sizing = None
    if args.size:
        sizing = _sizing(args.tasks, 2)
        args.batch_tasks = sizing["batch_tasks"]
        args.batches = sizing["batches"]
    specs = _specs(args.batches, args.batch_tasks)
    rows, outputs = _measure_all(specs, args.repeats, args.seed)
    identical = all(o == outputs[0] for o in outputs)
    inline = rows[0]["median_s"]
    dask1, dask2 = rows[2]["median_s"], rows[3]["median_s"]
    document = {
        "seed": args.seed,
        "batches": args.batches,
        "batch_tasks_per_robot": args.batch_tasks,
        "repeats": args.repeats,
        "rows": rows,
        "dask_speedup_2_vs_1": round(dask1 / dask2, 3),
        "dask2_speedup_vs_inline": round(inline / dask2, 3),
        "dask1_speedup_vs_inline": round(inline / dask1, 3),
        "pool_speedup_2_vs_inline": round(inline / rows[1]["median_s"], 3),
        "chunks_per_worker": CHUNKS_PER_WORKER,
        "identical_results": identical,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if sizing is not None:
        document["sizing"] = sizing
        document["model"] = [_model(sizing, args.batches, n) for n in (1, 2, 16, 64)]
        document["scaling_limit"] = _scaling_limit(sizing, args.batches)
        # at 16 and 64 workers the same work cut finer keeps every worker busy
        document["model_more_batches"] = [
            _model(sizing, max(n * 4, args.batches), n) for n in (16, 64)
        ]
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
            f"  load {row['load_1min']}-{row['load_1min_end']}"
        )
    print(f"  Dask 2 workers vs in-process: x{document['dask2_speedup_vs_inline']}")
    print(f"  Dask 1 worker vs in-process: x{document['dask1_speedup_vs_inline']}")
    print(f"  Dask 2 workers vs 1: x{document['dask_speedup_2_vs_1']}")
    print(f"  local pool (2) vs in-process: x{document['pool_speedup_2_vs_inline']}")
    print(f"  bit-identical results on every executor: {identical}")
    if sizing is not None:
        print(f"  sizing: {sizing}")
        for row in document["model"] + document["model_more_batches"]:
            print(f"  model: {row}")
        print(f"  scaling limit: {document['scaling_limit']}")
    load = document["load_average_1min"]
    print(f"  load average (1 min) at the end: {load} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
