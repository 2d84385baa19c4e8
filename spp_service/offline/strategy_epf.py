"""The strategy table from EPF runs: one entry per problem, robot, task and sub-case.

``spp epf table --out FILE`` (docs/epf.md "The strategy table from EPF runs").
Every motion problem the live service can meet
(:func:`spp_service.planner.problems.classify`) gets entries chosen by an
EPF run on a workload where the candidate strategies differ:

- **Problem 2**, for every pair of robots that share a table: the robots go
  back and forth between their side tables with staggered random delays
  (the Table II workload, :mod:`spp_service.sim.simulation`); candidates are
  the paper's Table II pairs (global strategies: one per robot). The pair
  with the fewest faults of both robots wins; ties go to the earlier
  candidate. Entries: for each robot of the pair and each of its two tasks,
  case = the other robot, the winner's strategy with the robot's own fault
  estimate on that task; and the robot's ``(task "*", case)`` entry over
  both tasks.
- **Problem 3**, for every robot with two or more interacting peers
  (sharing a table, or crossing: :func:`~spp_service.planner.problems.interacting_peers`)
  and every set of two or more of them: that group moving, the same
  workload; candidates fold / fold-r2 / ... (Table III), fold for all,
  go-up for all. Entries for the robots of the group that are in Problem 3
  there (two or more of their interacting peers move), case = those peers.
  On the paper's triangle: one group, all three robots, entries for each.
- **Problem 1**, for every robot and every non-empty set of its neighbours
  stopped in its way: situations like the Problem-1 sweep's but with the
  live 5-DoF arms — the robot's task drawn as in the workload, each stopped
  peer at a uniform point of its straight spot-to-spot path, kept only when
  the classifier puts exactly those peers in the robot's way (a stopped
  peer that overlaps the robot's start is drawn again). Candidates: the
  paper's five strategies, each run on the same situations (common random
  numbers) with the compiled static loop; a fault is a direction change,
  a hold, or over twice the direct time (the fault rule).

Each problem and robot also gets a ``("*", "*")`` entry (the fallback of
:func:`~spp_service.planner.strategy_table.lookup`): the candidate with the
fewest faults of that robot over all its sub-cases pooled.

The runs are deterministic: job j of a run is seeded
``batch_seed(seed, j, stream)`` whatever the executor.
"""

from __future__ import annotations

import itertools
import math
import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError, PlanningError
from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules
from spp_service.model.robot import capsules
from spp_service.model.scene import Scene
from spp_service.offline.executor import batch_seed
from spp_service.offline.stats import interval
from spp_service.planner.params import derive_step_params
from spp_service.planner.problems import case_of, in_the_way, interacting_peers
from spp_service.planner.static_run import run_static
from spp_service.planner.strategy_table import StrategyEntry, StrategyTable, task_key
from spp_service.planner.subspace import STRATEGIES, Strategy, make_subspace
from spp_service.sim.fault_rule import DEFAULT_RULE
from spp_service.sim.simulation import RobotSpec, SimSpec, run_batch
from spp_service.sim.workload import BALL_RADIUS_RAD, draw_end

Array = NDArray[np.float64]

P1_CANDIDATES = ("fold", "fold-r2", "go-up", "go-up-0.67", "go-up-hand-down")
P2_CANDIDATES = (
    ("fold", "fold-r2"),
    ("go-up", "go-up"),
    ("fold-r2", "go-up-hand-down"),
    ("go-up-0.67", "go-up-hand-down"),
)
"""Table II's pairs (first robot of the pair, second robot); the paper's fold pair first."""
P3_CANDIDATES = (  # the paper triangle's, as p3_candidates(3) gives them
    ("fold", "fold-r2", "fold-r2"),
    ("fold", "fold", "fold"),
    ("go-up", "go-up", "go-up"),
)

_STREAM = {"p1": 21, "p2": 22, "p3": 23}
_MAX_DRAWS = 2000
"""Draws per kept Problem-1 situation before the sub-case is declared out of reach (a robot
in the middle of a row of six with both row neighbours stopped in its way takes a few hundred)."""


@dataclass(frozen=True)
class TableConfig:
    """Sizes of an EPF table run (``spp epf table``).

    ``tasks``: tasks per robot of each Problem-2/3 simulation (half on each
    of the robot's two tasks); ``situations``: Problem-1 situations per
    robot, task and sub-case. Raises ConfigError below 1.
    """

    cell: str = "paper-1.1"
    tasks: int = 60
    situations: int = 40
    seed: int = 1

    def __post_init__(self) -> None:
        for name in ("tasks", "situations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed!r}")

    def command(self, out: str) -> str:
        """The command line that makes this table (the table's ``created_by``)."""
        return shlex.join(
            [
                "spp",
                "epf",
                "table",
                "--cell",
                self.cell,
                "--tasks",
                str(self.tasks),
                "--situations",
                str(self.situations),
                "--seed",
                str(self.seed),
                "--out",
                out,
            ]
        )


@dataclass(frozen=True)
class Job:
    """One EPF run: a simulation of moving robots, or a robot's Problem-1 situations."""

    problem: str
    cell: Cell
    robots: tuple[str, ...]  # moving robots (p2, p3), or (robot, *stopped peers) (p1)
    strategies: tuple[str, ...]  # one per moving robot (p2, p3); the candidates (p1)
    tasks: int
    seed: int


@dataclass(frozen=True)
class Counts:
    """Faults r of n trials, per robot and task key."""

    faults: dict[tuple[str, str], int] = field(default_factory=dict)
    trials: dict[tuple[str, str], int] = field(default_factory=dict)

    def add(self, robot: str, task: str, fault: bool) -> None:
        key = (robot, task)
        self.trials[key] = self.trials.get(key, 0) + 1
        self.faults[key] = self.faults.get(key, 0) + int(fault)


def run_job(job: Job) -> list[Counts]:
    """Run one job: one :class:`Counts` (p2, p3), or one per candidate (p1)."""
    if job.problem == "p1":
        return _problem1(job)
    spec = SimSpec(
        cell=job.cell,
        robots=tuple(
            RobotSpec(r, STRATEGIES[s]) for r, s in zip(job.robots, job.strategies, strict=True)
        ),
        tasks_per_robot=job.tasks,
        step=derive_step_params(job.cell.robot),
        audit=False,
    )
    counts = Counts()
    for t in run_batch(spec, job.seed).tasks:
        counts.add(t.robot_id, task_key(t.start_table, t.end_table), not t.success)
    return [counts]


def _stopped_pose(cell: Cell, peer: str, rng: np.random.Generator) -> Array:
    """A uniform point of the peer's straight spot-to-spot path, in a random direction."""
    tables = cell.placement(peer).tables[:2]
    a, b = (cell.spot(peer, t) for t in tables)
    if rng.random() < 0.5:
        a, b = b, a
    s = rng.random()
    out: Array = a + s * (b - a)
    return out


def _problem1(job: Job) -> list[Counts]:
    cell = job.cell
    robot, stopped = job.robots[0], job.robots[1:]
    step = derive_step_params(cell.robot)
    rule = DEFAULT_RULE
    rng = np.random.default_rng(job.seed)
    empty = Scene.in_cell(cell, robot)
    tables = cell.placement(robot).tables[:2]
    spots = [cell.spot(robot, t) for t in tables]
    radii = np.asarray(cell.robot.radii_m, dtype=np.float64)
    out = [Counts() for _ in job.strategies]
    for n in range(2 * job.tasks):
        side = n % 2
        task = task_key(tables[side], tables[1 - side])
        for _ in range(_MAX_DRAWS):
            qi = draw_end(rng, spots[side], empty.valid, BALL_RADIUS_RAD, robot)
            qf = draw_end(rng, spots[1 - side], empty.valid, BALL_RADIUS_RAD, robot)
            poses = {p: _stopped_pose(cell, p, rng) for p in stopped}
            if not all(in_the_way(cell, robot, qi, qf, p, poses[p][None]) for p in stopped):
                continue
            starts, ends = [], []
            for p in stopped:
                pl = cell.placement(p)
                s, e = capsules(cell.robot, np.asarray(pl.base_m), pl.yaw_rad, poses[p])
                starts.append(s)
                ends.append(e)
            obstacles = Capsules(
                np.concatenate(starts), np.concatenate(ends), np.tile(radii, len(stopped))
            )
            scene = Scene.in_cell(cell, robot, obstacles)
            if float(scene.clearance(qi[None])[0]) > 0.0:
                break
        else:
            raise ConfigError(
                f"Problem 1: robot {robot} with {case_of(stopped)} stopped in its way: "
                f"no situation in {_MAX_DRAWS} draws"
            )
        direct = rule.direct_ticks(qi, qf, step.delta_rad)
        budget = math.floor(rule.slow_factor * direct)
        for counts, name in zip(out, job.strategies, strict=True):
            strategy = STRATEGIES[name]
            try:
                sub = make_subspace(qi, qf, np.asarray(strategy.v2, dtype=np.float64))
            except PlanningError:
                counts.add(robot, task, True)
                continue
            run = run_static(qi, sub, scene, step, budget, local_direction=strategy.local_direction)
            counts.add(robot, task, not run.success)
    return out


def neighbours(cell: Cell, robot: str) -> tuple[str, ...]:
    """The robots ``robot`` interacts with, in cell order: those sharing a table with it and
    those whose shuttle crosses its own (:func:`~spp_service.planner.problems.interacting_peers`).
    """
    return interacting_peers(cell)[robot]


def p3_groups(cell: Cell) -> list[tuple[str, ...]]:
    """The moving groups of the Problem-3 runs, in a fixed order.

    For every robot with two or more interacting peers, and every set of two
    or more of them: that robot and those peers, in cell order; a group met
    twice is run once. The paper's triangle has one group, all three robots.
    """
    order = {p.id: k for k, p in enumerate(cell.robots)}
    groups: list[tuple[str, ...]] = []
    for p in cell.robots:
        peers = neighbours(cell, p.id)
        for k in range(2, len(peers) + 1):
            for subset in itertools.combinations(peers, k):
                group = tuple(sorted((p.id, *subset), key=order.__getitem__))
                if group not in groups:
                    groups.append(group)
    return groups


def p3_candidates(size: int) -> tuple[tuple[str, ...], ...]:
    """Table III's candidates for ``size`` moving robots: fold for the first and fold(0.51)
    for the others (the paper's), fold for all, go-up for all."""
    return (
        ("fold", *("fold-r2",) * (size - 1)),
        ("fold",) * size,
        ("go-up",) * size,
    )


def p3_members(cell: Cell, group: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """The robots of a Problem-3 group that are in Problem 3 in it (two or more of their
    interacting peers move with them), each with those peers (its sub-case)."""
    out: dict[str, tuple[str, ...]] = {}
    for rid in group:
        peers = tuple(x for x in group if x != rid and x in neighbours(cell, rid))
        if len(peers) >= 2:
            out[rid] = peers
    return out


def plan_jobs(cell: Cell, config: TableConfig) -> list[Job]:
    """Every run of the table, in a fixed order (its index is its seed's)."""
    ids = tuple(p.id for p in cell.robots)
    jobs: list[Job] = []

    def seed(problem: str, index: int) -> int:
        return batch_seed(config.seed, index, _STREAM[problem])

    for i, robot in enumerate(ids):
        peers = neighbours(cell, robot)
        subsets = [c for k in range(1, len(peers) + 1) for c in itertools.combinations(peers, k)]
        for j, subset in enumerate(subsets):
            jobs.append(
                Job(
                    "p1",
                    cell,
                    (robot, *subset),
                    P1_CANDIDATES,
                    config.situations,
                    seed("p1", 10 * i + j),
                )
            )
    pairs = [(a, b) for a, b in itertools.combinations(ids, 2) if b in neighbours(cell, a)]
    for i, pair in enumerate(pairs):
        for cand in P2_CANDIDATES:
            # common random numbers: every candidate of a pair faces the same tasks
            jobs.append(Job("p2", cell, pair, cand, config.tasks, seed("p2", i)))
    for g, group in enumerate(p3_groups(cell)):
        for cand3 in p3_candidates(len(group)):
            jobs.append(Job("p3", cell, group, cand3, config.tasks, seed("p3", g)))
    return jobs


def _entry(
    problem: str,
    robot: str,
    task: str,
    case: str,
    strategy: str,
    r: int,
    n: int,
    seed: int,
    method: str = "sweep",
) -> StrategyEntry:
    s: Strategy = STRATEGIES[strategy]
    low, high = interval(r, n, method="wilson")
    return StrategyEntry(
        problem=problem,  # type: ignore[arg-type]
        robot=robot,
        task=task,
        case=case,
        v2=(s.v2[0], s.v2[1], s.v2[2], s.v2[3], s.v2[4]),
        local_direction=s.local_direction,  # type: ignore[arg-type]
        p_fault=r / n,
        ci90=(min(low, r / n), max(high, r / n)),
        ci_method="wilson",
        n=n,
        method=method,  # type: ignore[arg-type]
        seed=seed,
    )


def _sum(counts: Counts, robot: str | None = None, task: str | None = None) -> tuple[int, int]:
    r = n = 0
    for key, trials in counts.trials.items():
        if (robot is None or key[0] == robot) and (task is None or key[1] == task):
            n += trials
            r += counts.faults[key]
    return r, n


@dataclass(frozen=True)
class TableRun:
    """An EPF table run: the table, and what every candidate scored (the search's path)."""

    table: StrategyTable
    runs: list[dict[str, Any]]


def build_table(
    config: TableConfig,
    cell: Cell,
    mapper: Callable[[Callable[[Job], list[Counts]], Sequence[Job]], list[list[Counts]]],
    out: str,
) -> TableRun:
    """Run every job (through ``mapper``, e.g. an executor's ``map``) and choose the entries."""
    jobs = plan_jobs(cell, config)
    results = mapper(run_job, jobs)
    entries: list[StrategyEntry] = []
    runs: list[dict[str, Any]] = []
    pooled: dict[tuple[str, str], dict[str, list[int]]] = {}  # (problem, robot) -> cand -> r, n

    def pool(problem: str, robot: str, cand: str, r: int, n: int) -> None:
        slot = pooled.setdefault((problem, robot), {}).setdefault(cand, [0, 0])
        slot[0] += r
        slot[1] += n

    # Problem 1: one job per (robot, stopped set), all candidates inside.
    for job, res in zip(jobs, results, strict=True):
        if job.problem != "p1":
            continue
        robot, case = job.robots[0], case_of(job.robots[1:])
        scores = [_sum(c) for c in res]
        best = min(range(len(res)), key=lambda k: (scores[k][0], k))
        runs.append(
            {
                "problem": "p1",
                "robot": robot,
                "case": case,
                "candidates": [
                    {"strategies": [name], "faults": r, "n": n}
                    for name, (r, n) in zip(job.strategies, scores, strict=True)
                ],
                "chosen": [job.strategies[best]],
                "seed": job.seed,
            }
        )
        for k, name in enumerate(job.strategies):
            pool("p1", robot, name, *scores[k])
        for task in sorted({t for (_r, t) in res[best].trials}):
            r, n = _sum(res[best], robot, task)
            entries.append(_entry("p1", robot, task, case, job.strategies[best], r, n, job.seed))
        r, n = scores[best]
        entries.append(_entry("p1", robot, "*", case, job.strategies[best], r, n, job.seed))
    # Problems 2 and 3: one job per candidate; group by the moving robots.
    groups: dict[tuple[str, tuple[str, ...]], list[tuple[Job, Counts]]] = {}
    for job, res in zip(jobs, results, strict=True):
        if job.problem != "p1":
            groups.setdefault((job.problem, job.robots), []).append((job, res[0]))
    for (problem, robots), members in groups.items():
        totals = [_sum(c) for _j, c in members]
        best = min(range(len(members)), key=lambda k: (totals[k][0], k))
        win_job, win = members[best]
        runs.append(
            {
                "problem": problem,
                "robots": list(robots),
                "candidates": [
                    {
                        "strategies": list(j.strategies),
                        "faults": r,
                        "n": n,
                        "per_robot": {rid: list(_sum(c, rid)) for rid in robots},
                    }
                    for (j, c), (r, n) in zip(members, totals, strict=True)
                ],
                "chosen": list(win_job.strategies),
                "seed": win_job.seed,
            }
        )
        in_problem = p3_members(cell, robots) if problem == "p3" else None
        for j, c in members:
            for rid, name in zip(robots, j.strategies, strict=True):
                if in_problem is None or rid in in_problem:
                    pool(problem, rid, name, *_sum(c, rid))
        in_p3 = p3_members(cell, robots) if problem == "p3" else None
        for rid, name in zip(robots, win_job.strategies, strict=True):
            if in_p3 is not None:
                if rid not in in_p3:
                    continue  # in this group the robot meets fewer than two of its peers
                case = case_of(in_p3[rid])
            else:
                case = case_of(tuple(x for x in robots if x != rid))
            if any(
                (e.problem, e.robot, e.task, e.case) == (problem, rid, "*", case) for e in entries
            ):
                continue  # the same sub-case from an earlier group
            for task in sorted({t for (x, t) in win.trials if x == rid}):
                r, n = _sum(win, rid, task)
                entries.append(_entry(problem, rid, task, case, name, r, n, win_job.seed))
            r, n = _sum(win, rid)
            entries.append(_entry(problem, rid, "*", case, name, r, n, win_job.seed))
    for (problem, robot), cands in sorted(pooled.items()):
        order = list(cands)
        name = min(order, key=lambda c: (cands[c][0] / cands[c][1], order.index(c)))
        r, n = cands[name]
        entries.append(_entry(problem, robot, "*", "*", name, r, n, config.seed))
    entries.sort(key=lambda e: (e.problem, e.robot, e.case != "*", e.case, e.task))
    table = StrategyTable(cell=cell.name, created_by=config.command(out), entries=tuple(entries))
    return TableRun(table=table, runs=runs)
