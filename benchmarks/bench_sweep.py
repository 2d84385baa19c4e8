"""Benchmark: the Problem-1 sweep at the paper's size (30 strategies x 157 situations).

Includes the no-solution band (the grid search on 157 situations) and the
best strategy re-run on the band's situations; OMPL is off unless
``--ompl N``. Prints one JSON line: wall time, the target (≤ 60 s, aim
≤ 30 s on the 2-core machine), the pieces' CPU time and the main results.

    .venv/bin/python benchmarks/bench_sweep.py [--workers N] [--dask ADDR|local]
        [--strategies 30] [--situations 157] [--seed 1] [--crn] [--ompl 0]
    .venv/bin/python benchmarks/bench_sweep.py --dask-scaling [--strategies 10]

``--dask-scaling`` runs the same sweep on a Dask ``LocalCluster`` of 1 and
then 2 workers and prints both throughputs (situations per second, strategy
runs and band together) and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

from spp_service.cli.common import configure_logging
from spp_service.offline.complete import GridSpec
from spp_service.offline.executor import available_cores, open_executor
from spp_service.offline.problem1 import make_problem1
from spp_service.offline.sweep import SweepConfig, run_sweep

TARGET_S = 60.0
AIM_S = 30.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--dask", default=None)
    parser.add_argument("--strategies", type=int, default=30)
    parser.add_argument("--situations", type=int, default=157)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--crn", action="store_true")
    parser.add_argument("--ompl", type=int, default=0)
    parser.add_argument("--grid", type=float, default=None, help="grid resolution, rad")
    parser.add_argument("--dask-scaling", action="store_true", help="1 vs 2 Dask workers")
    args = parser.parse_args()
    configure_logging()  # logs on stderr: stdout carries the one JSON line
    if args.dask_scaling:
        scaling(args)
        return

    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    problem = make_problem1("paper-0.8")
    config = SweepConfig(
        strategies=args.strategies,
        situations=args.situations,
        seed=args.seed,
        crn=args.crn,
        grid=GridSpec() if args.grid is None else GridSpec(args.grid),
        ompl=args.ompl,
    )
    with open_executor(dask=args.dask, workers=args.workers) as executor:
        report = run_sweep(problem, config, executor)
    wall = time.perf_counter() - t0
    # CPU of this process and of the (finished) pool workers: what the run costs
    # on an idle machine; wall time depends on who else shares the cores.
    cpu = sum(
        u.ru_utime + u.ru_stime
        for u in (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
    )
    points = report["points"]
    band = report["no_solution"]
    evaluations = sum(p["n"] for p in points)
    strategy_cpu = sum(p["n"] * p["compute_s_mean"] for p in points)
    grid_cpu = band["n"] * band["compute_s_mean"]
    best = min(points, key=lambda p: (p["p"], p["alpha"]))
    result = {
        "bench": "sweep-problem1",
        "size": f"{args.strategies}x{args.situations}",
        "cores": available_cores(),
        "workers": report["workers"],
        "executor": args.dask or "process-pool",
        "wall_s": round(wall, 2),
        "sweep_wall_s": round(report["wall_s"], 2),
        "target_s": TARGET_S,
        "aim_s": AIM_S,
        "within_target": wall <= TARGET_S,
        "within_aim": wall <= AIM_S,
        "cpu_s": round(cpu, 1),
        "idle_machine_wall_estimate_s": round(cpu / max(1, report["workers"]), 1),
        "load_average_before": round(load_before, 2),
        "load_average_after": round(os.getloadavg()[0], 2),
        "strategy_evaluations": evaluations,
        "strategy_cpu_s": round(strategy_cpu, 2),
        "strategy_ms_per_situation": round(1e3 * strategy_cpu / evaluations, 2),
        "grid_cpu_s": round(grid_cpu, 2),
        "grid_ms_per_situation": round(1e3 * band["compute_s_mean"], 1),
        "grid_shape": band["grid_shape"],
        "best_alpha": round(best["alpha"], 3),
        "best_p": round(best["p"], 4),
        "no_solution_p": round(band["p"], 4),
    }
    if "ompl" in report:
        result["ompl"] = {
            k: report["ompl"][k]
            for k in ("found", "n", "planning_s_mean", "ratio_ompl_over_strategy")
        }
    print(json.dumps(result))


def scaling(args: argparse.Namespace) -> None:
    """Throughput of the same sweep on 1 and on 2 Dask workers (LocalCluster)."""
    problem = make_problem1("paper-0.8")
    config = SweepConfig(
        strategies=args.strategies, situations=args.situations, seed=args.seed, crn=args.crn
    )
    rows = {}
    for workers in (1, 2):
        with open_executor(dask="local", workers=workers) as executor:
            t0 = time.perf_counter()
            report = run_sweep(problem, config, executor)
            wall = time.perf_counter() - t0
        items = config.strategies * config.situations + 2 * config.situations
        rows[workers] = {"wall_s": round(wall, 2), "situations_per_s": round(items / wall, 1)}
        rows[workers]["faults"] = [p["faults"] for p in report["points"]]
    same = rows[1].pop("faults") == rows[2].pop("faults")
    ratio = rows[2]["situations_per_s"] / rows[1]["situations_per_s"]
    print(
        json.dumps(
            {
                "bench": "sweep-problem1-dask-scaling",
                "size": f"{config.strategies}x{config.situations}",
                "load_average": round(os.getloadavg()[0], 2),
                "workers_1": rows[1],
                "workers_2": rows[2],
                "throughput_ratio_2_over_1": round(ratio, 2),
                "same_results": same,
            }
        )
    )


if __name__ == "__main__":
    main()
