"""Strategy planner against OMPL's RRT-Connect on the same Problem-1 situations (numbers only).

For each of ``--situations`` situations (``draw_situations(problem, n,
seed)``, the paper-0.8 cell) both planners get the very same scene, built
once beforehand and not timed, and plan robot A from qi to qf:

- the strategy planner: alpha ``--alpha`` (default: the sweep's best, 2.827),
  the reactive step repeated until arrival or a fault, compiled
  (:func:`spp_service.planner.static_run.run_static`), and the same loop
  tick by tick in Python (:func:`spp_service.planner.step.plan_step`) for
  reference;
- RRT-Connect (:func:`spp_service.offline.ompl_baseline.rrt_connect`) with the
  same validity test (valid and clearance > h) through the compiled scene.

Each situation is planned ``--repeats`` times by each planner, in turns
(compiled, Python, RRT-Connect, compiled, ...), so no run follows one of its
own kind and each starts with the caches the other planners left. A
situation's time is the mean of its repeats: RRT-Connect draws its own
random numbers, and one draw of a situation can take ten times another, so
repeating averages that out; the strategy planner is deterministic.

Prints the median and mean planning time per situation of each (wall,
``time.perf_counter``, and CPU, ``time.thread_time``) and the ratios
RRT-Connect / strategy, measured in this one run; also how many runs each
solved, of ``runs``.

Usage::

    .venv/bin/python benchmarks/bench_rrt.py [--situations 100] [--repeats 3] [--seed 1]
        [--alpha 2.827]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from spp_service.model.scene import Scene
from spp_service.offline.ompl_baseline import rrt_connect
from spp_service.offline.problem1 import draw_situations, make_problem1, situation_scene
from spp_service.planner.static_run import run_static
from spp_service.planner.step import Behaviour, plan_step
from spp_service.planner.subspace import Subspace, alpha_subspace


def _timed(fn: Callable[[], bool]) -> tuple[float, float, bool]:
    c0, t0 = time.thread_time(), time.perf_counter()
    ok = fn()
    return time.perf_counter() - t0, time.thread_time() - c0, ok


def _mean_of(runs: list[tuple[float, float, bool]]) -> tuple[float, float, int]:
    """A situation's mean wall and CPU time over its repeats, and how many were solved."""
    return (
        statistics.fmean(r[0] for r in runs),
        statistics.fmean(r[1] for r in runs),
        sum(r[2] for r in runs),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--situations", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--alpha", type=float, default=2.827)
    args = parser.parse_args()
    problem = make_problem1("paper-0.8")
    params = problem.params
    rows: dict[str, list[tuple[float, float, int]]] = {"compiled": [], "python": [], "rrt": []}
    for situation in draw_situations(problem, args.situations, seed=args.seed):
        scene = situation_scene(problem, situation)
        qi, qf = np.asarray(situation.qi), np.asarray(situation.qf)
        sub = alpha_subspace(qi, qf, args.alpha)
        budget = int(
            problem.budget_factor * math.ceil(float(np.linalg.norm(qf - qi)) / params.delta_rad)
        )

        def compiled_run(
            qi: np.ndarray = qi, sub: Subspace = sub, scene: Scene = scene, budget: int = budget
        ) -> bool:
            return run_static(qi, sub, scene, params, budget).success

        def python_run(
            qi: np.ndarray = qi, sub: Subspace = sub, scene: Scene = scene, budget: int = budget
        ) -> bool:
            q, direction = qi, 1
            for _ in range(budget):
                res = plan_step(q, sub, direction, scene, params)
                if res.behaviour in (Behaviour.HOLD, Behaviour.DIRECTION_CHANGED):
                    return False
                if res.arrived:
                    return True
                q, direction = res.q_next, res.local_direction
            return False

        def rrt_run(qi: np.ndarray = qi, qf: np.ndarray = qf, scene: Scene = scene) -> bool:
            return rrt_connect(scene, qi, qf, params.h_m).found

        if not rows["compiled"]:
            compiled_run()  # load the compiled loop once, untimed
        runs: dict[str, list[tuple[float, float, bool]]] = {name: [] for name in rows}
        for _ in range(args.repeats):
            runs["compiled"].append(_timed(compiled_run))
            runs["python"].append(_timed(python_run))
            runs["rrt"].append(_timed(rrt_run))
        for name, timed in runs.items():
            rows[name].append(_mean_of(timed))
    out: dict[str, Any] = {
        "situations": args.situations,
        "repeats": args.repeats,
        "alpha": args.alpha,
        "seed": args.seed,
    }
    for name, values in rows.items():
        out[name] = {
            "wall_ms_median": round(1e3 * statistics.median(v[0] for v in values), 3),
            "wall_ms_mean": round(1e3 * statistics.fmean(v[0] for v in values), 3),
            "cpu_ms_mean": round(1e3 * statistics.fmean(v[1] for v in values), 3),
            "solved": sum(v[2] for v in values),
            "runs": args.situations * args.repeats,
        }
    for name in ("compiled", "python"):
        out[f"rrt_over_{name}_mean_cpu"] = round(
            out["rrt"]["cpu_ms_mean"] / out[name]["cpu_ms_mean"], 1
        )
        out[f"rrt_over_{name}_median_wall"] = round(
            out["rrt"]["wall_ms_median"] / out[name]["wall_ms_median"], 1
        )
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
