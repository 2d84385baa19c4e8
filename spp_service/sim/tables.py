"""The rows of the paper's Tables II and III, their summaries, and the potential-field sweep.

Table II (Problem 2, Section 3.2): robots r1 and r2 alone, four strategy
pairs. Table III (Problem 3): all three robots with fold / fold-r2 / fold-r2.
Both tables end with the two potential-field baselines on the same tasks:
the paper's centralised field over all robots' joints
(``potential_fields_central``) and the per-robot field (``potential_fields``).
A row is one continuous simulation (:func:`spp_service.sim.simulation.run_batch`)
in which every robot performs ``tasks`` tasks.

Counting. Test i of a row is the i-th task of every moving robot; it
succeeds when all of them succeeded, since the paper calls a motion of the
system unsuccessful "if any of the robots cannot accomplish its task"
(Section 2.2). ``tests`` is therefore the tasks per robot and ``success`` the
number of tests without any fault; the per-robot task counts are reported
too. ``met_fraction`` is the share of robot tasks that needed a go-around
(or a hold, or a direction change) or came within h of a peer (docs/design.md
§10). ``within_h_fraction`` and ``within_2h_fraction``: the share of tests
in which two robots came within h (2h) of each other, whatever the planner
did: how often the workload made the robots really cross. ``min_clearance_m``
is the audit's smallest surface distance between two robots along the
continuous motion (not only what the planner saw).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol, TypeVar, cast

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell
from spp_service.planner.params import derive_step_params
from spp_service.planner.subspace import STRATEGIES, Strategy
from spp_service.sim.fault_rule import CAUSE_DEADLINE, CAUSE_DIRECTION, CAUSE_SLOW, CAUSE_STUCK
from spp_service.sim.field_time import AloneOutcome, alone_outcomes, with_free_space_rule
from spp_service.sim.potential_fields import DEFAULT_CENTRAL_PF, DEFAULT_PF, PotentialFieldParams
from spp_service.sim.simulation import (
    BatchResult,
    PlannerKind,
    RobotSpec,
    SimSpec,
    StartMode,
    run_batch,
)
from spp_service.sim.workload import BALL_RADIUS_RAD, DELAY_MAX_S, BallScale

DEFAULT_START = StartMode.STAGGERED
"""The tables' default workload: staggered starts. Measured (docs/reproduction.md
"Workloads"), they make the robots cross more often than synchronous starts, which
send all robots round the cell together, in step."""


@dataclass(frozen=True)
class Row:
    """One row of a table: a name and the simulation it stands for."""

    name: str
    spec: SimSpec

    @property
    def method(self) -> str:
        return self.spec.planner.value


@dataclass(frozen=True)
class WorkloadParams:
    """The workload knobs of a table.

    Task-end ball radius (rad, or a fraction of each joint's range with
    ``ball_scale="range"``), longest delay (s), how tasks start, and whether a
    robot that has done its tasks goes to its rest posture (``park``,
    :attr:`SimSpec.park`) or stays at its last task end.
    """

    ball_radius_rad: float = BALL_RADIUS_RAD
    delay_max_s: float = DELAY_MAX_S
    ball_scale: BallScale = "rad"
    start: StartMode = DEFAULT_START
    park: bool = False

    def spec(self, cell: Cell, robots: tuple[RobotSpec, ...], tasks: int, **kw: Any) -> SimSpec:
        """A simulation of ``robots`` on this workload, with the cell robot's own Δ and h."""
        return SimSpec(
            cell=cell,
            robots=robots,
            tasks_per_robot=tasks,
            step=derive_step_params(cell.robot),
            ball_radius_rad=self.ball_radius_rad,
            ball_scale=self.ball_scale,
            delay_max_s=self.delay_max_s,
            start=self.start,
            park=self.park,
            **kw,
        )


def field_rows(
    cell: Cell,
    robot_ids: tuple[str, ...],
    tasks: int,
    work: WorkloadParams,
    pf: PotentialFieldParams = DEFAULT_PF,
    central_pf: PotentialFieldParams = DEFAULT_CENTRAL_PF,
) -> list[Row]:
    """The two potential-field baselines on ``robot_ids``: centralised (the paper's), per robot."""
    robots = tuple(RobotSpec(r) for r in robot_ids)
    central = work.spec(
        cell, robots, tasks, planner=PlannerKind.POTENTIAL_FIELDS_CENTRAL, pf=central_pf
    )
    per_robot = work.spec(cell, robots, tasks, planner=PlannerKind.POTENTIAL_FIELDS, pf=pf)
    return [
        Row(
            name=f"potential fields, centralised, {central_pf.attraction} "
            + (f"{central_pf.well} " if central_pf.attraction == "operational" else "")
            + "well "
            f"(eta={central_pf.eta:g}, rho0={central_pf.rho0_m:g} m, "
            + (
                f"k_op={central_pf.k_op:g})"
                if central_pf.attraction == "operational"
                else f"k_att={central_pf.k_att:g})"
            ),
            spec=central,
        ),
        Row(
            name=f"potential fields, per robot (eta={pf.eta:g}, rho0={pf.rho0_m:g} m, "
            f"k_att={pf.k_att:g})",
            spec=per_robot,
        ),
    ]


def table2_rows(
    cell: Cell,
    tasks: int,
    work: WorkloadParams | None = None,
    fields: bool = True,
    central_pf: PotentialFieldParams = DEFAULT_CENTRAL_PF,
    field_tasks: int | None = None,
) -> list[Row]:
    """The four strategy pairs of Table II (r1 and r2 only, Problem 2), then the two fields.

    ``field_tasks``: tasks per robot of the field rows (default ``tasks``).
    """
    w = work if work is not None else WorkloadParams()
    names = [
        ("go-up", "go-up"),
        ("fold", "fold-r2"),
        ("fold-r2", "go-up-hand-down"),
        ("go-up-0.67", "go-up-hand-down"),
    ]
    pairs = [(STRATEGIES[a], STRATEGIES[b]) for a, b in names]
    rows = []
    for s1, s2 in pairs:
        spec = w.spec(cell, (RobotSpec("r1", s1), RobotSpec("r2", s2)), tasks)
        rows.append(Row(name=f"{_label(s1)} vs {_label(s2)}", spec=spec))
    if fields:
        n = tasks if field_tasks is None else field_tasks
        rows += field_rows(cell, ("r1", "r2"), n, w, central_pf=central_pf)
    return rows


def table3_rows(
    cell: Cell,
    tasks: int,
    pf: PotentialFieldParams = DEFAULT_PF,
    work: WorkloadParams | None = None,
    central_pf: PotentialFieldParams = DEFAULT_CENTRAL_PF,
    field_tasks: int | None = None,
) -> list[Row]:
    """Table III: fold vs fold vs fold (paper strategies), then the centralised and the
    per-robot potential field (index 2: the per-robot one, which ``pf`` tunes).

    ``field_tasks``: tasks per robot of the field rows (default ``tasks``).
    """
    w = work if work is not None else WorkloadParams()
    fold, fold_r2 = STRATEGIES["fold"], STRATEGIES["fold-r2"]
    strategy = w.spec(
        cell, (RobotSpec("r1", fold), RobotSpec("r2", fold_r2), RobotSpec("r3", fold_r2)), tasks
    )
    return [
        Row(name="strategy-based (fold vs fold vs fold)", spec=strategy),
        *field_rows(
            cell,
            ("r1", "r2", "r3"),
            tasks if field_tasks is None else field_tasks,
            w,
            pf=pf,
            central_pf=central_pf,
        ),
    ]


def _label(s: Strategy) -> str:
    return f"{s.name} ({', '.join(f'{x:g}' for x in s.v2)})"


@dataclass(frozen=True)
class RowSummary:
    """What a table prints for one row (see the module docstring for the counting).

    ``direct_time``: what the row's tasks were measured against; ``alone``: a
    field row's tasks with each robot alone in the cell; ``success_without_slow``:
    tests in which every robot task arrived before the give-up deadline with no
    other fault than "slow" (the same deadline for every method).
    """

    name: str
    method: str
    tests: int
    success: int
    robots: tuple[dict[str, Any], ...]
    robot_tasks: int
    robot_task_success: int
    faults: dict[str, int]
    overlaps: int
    uncertified: int
    met_fraction: float
    within_h_fraction: float
    within_2h_fraction: float
    min_clearance_m: float | None
    min_lower_bound_m: float | None
    mean_time_over_direct: float
    ticks: int
    wall_s: float
    direct_time: DirectTime = "m-line"
    alone: AloneSummary | None = None
    success_without_slow: int = 0

    def to_json(self) -> dict[str, Any]:
        """The row object of docs/design.md §10 (plus the extra keys)."""
        doc = self._json()
        doc["direct_time"] = self.direct_time
        doc["success_without_slow"] = self.success_without_slow
        if self.alone is not None:
            doc["alone"] = self.alone.to_json()
        return doc

    def _json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "method": self.method,
            "tests": self.tests,
            "success": self.success,
            "overlaps": self.overlaps,
            "met_fraction": self.met_fraction,
            "within_h_fraction": self.within_h_fraction,
            "within_2h_fraction": self.within_2h_fraction,
            "min_clearance_m": self.min_clearance_m,
            "uncertified": self.uncertified,
            "audit_min_lower_bound_m": self.min_lower_bound_m,
            "faults": dict(self.faults),
            "robot_tasks": self.robot_tasks,
            "robot_task_success": self.robot_task_success,
            "robots": [dict(r) for r in self.robots],
            "mean_time_over_direct": self.mean_time_over_direct,
            "ticks": self.ticks,
            "simulated_s": round(self.ticks * 0.2, 1),
            "wall_s": self.wall_s,
        }


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def summarize(row: Row, result: BatchResult, wall_s: float) -> RowSummary:
    """Counts of one row from its batch result (see the module docstring)."""
    spec = row.spec
    tests = spec.tasks_per_robot
    ok_by_index = [True] * tests
    ok_no_slow = [True] * tests
    near_h = [False] * tests
    near_2h = [False] * tests
    robots = []
    for r in spec.robots:
        mine = result.tasks_of(r.robot_id)
        for t in mine:
            if not t.success:
                ok_by_index[t.index] = False
            if set(t.causes) - {CAUSE_SLOW}:
                ok_no_slow[t.index] = False
            near_h[t.index] = near_h[t.index] or t.within_h
            near_2h[t.index] = near_2h[t.index] or t.within_2h
        entry: dict[str, Any] = {
            "id": r.robot_id,
            "tasks": len(mine),
            "success": sum(t.success for t in mine),
        }
        if r.strategy is not None:
            entry.update(
                strategy=r.strategy.name,
                v2=list(r.strategy.v2),
                local_direction=r.strategy.local_direction,
            )
        robots.append(entry)
    tasks = result.tasks
    faults = {
        c: sum(c in t.causes for t in tasks)
        for c in (CAUSE_DIRECTION, CAUSE_SLOW, CAUSE_DEADLINE, CAUSE_STUCK)
    }
    audit = result.audit
    robot_pair_min = None
    lower = None
    if audit is not None:
        robot_pair_min = _finite_or_none(audit.min_robot_distance_m)
        lower = _finite_or_none(audit.min_lower_bound_m)
    return RowSummary(
        name=row.name,
        method=row.method,
        tests=tests,
        success=sum(ok_by_index),
        robots=tuple(robots),
        robot_tasks=len(tasks),
        robot_task_success=sum(t.success for t in tasks),
        faults=faults,
        overlaps=audit.overlaps if audit is not None else 0,
        uncertified=audit.uncertified if audit is not None else 0,
        met_fraction=sum(t.met for t in tasks) / len(tasks),
        within_h_fraction=sum(near_h) / tests,
        within_2h_fraction=sum(near_2h) / tests,
        min_clearance_m=robot_pair_min,
        min_lower_bound_m=lower,
        mean_time_over_direct=sum(t.time_ratio for t in tasks) / len(tasks),
        ticks=result.ticks,
        wall_s=wall_s,
        success_without_slow=sum(ok_no_slow),
    )


def _timed_run(item: tuple[SimSpec, int]) -> tuple[BatchResult, float]:
    spec, seed = item
    t0 = time.perf_counter()
    result = run_batch(spec, seed)
    return result, time.perf_counter() - t0


def _timed_alone(item: tuple[SimSpec, int]) -> tuple[tuple[AloneOutcome, ...], float]:
    spec, seed = item
    t0 = time.perf_counter()
    result = alone_outcomes(spec, seed)
    return result, time.perf_counter() - t0


def _timed_item(
    item: tuple[str, SimSpec, int],
) -> tuple[BatchResult, float] | tuple[tuple[AloneOutcome, ...], float]:
    """A row's run (``"row"``; ``"row-free-space"``: a field row judged by its own
    free-space time, :func:`with_free_space_rule`, made where it runs) or a field row's
    alone runs (``"alone"``), timed."""
    kind, spec, seed = item
    if kind == "alone":
        return _timed_alone((spec, seed))
    if kind == "row-free-space":
        spec = with_free_space_rule(spec, seed)
    return _timed_run((spec, seed))


DirectTime = Literal["free-space", "m-line"]
"""What a field row's tasks are measured against: the field's own free-space time (the
default, :mod:`spp_service.sim.field_time`) or the M-line time, as the strategy planner's."""

DIRECT_TIMES: tuple[DirectTime, ...] = ("free-space", "m-line")


@dataclass(frozen=True)
class AloneSummary:
    """A field row's tasks with each robot alone in the cell (:func:`alone_outcomes`).

    ``success``: tests whose every robot task had no fault under the row's
    own rule (its free-space time), the count to compare with the row with
    peers; ``within_line_deadline``: tests whose every robot task arrived
    within the common deadline (five times the M-line time), and
    ``robot_tasks_within_line_deadline`` the robot tasks that did.
    """

    tests: int
    success: int
    robot_tasks: int
    robot_task_success: int
    median_time_over_line: float
    wall_s: float
    within_line_deadline: int = 0
    robot_tasks_within_line_deadline: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "tests": self.tests,
            "success": self.success,
            "robot_tasks": self.robot_tasks,
            "robot_task_success": self.robot_task_success,
            "within_line_deadline": self.within_line_deadline,
            "robot_tasks_within_line_deadline": self.robot_tasks_within_line_deadline,
            "median_time_over_line": self.median_time_over_line,
            "wall_s": self.wall_s,
        }


def summarize_alone(
    tests: int, outcomes: Sequence[AloneOutcome], wall_s: float = 0.0
) -> AloneSummary:
    """Counts of a field row run alone (see :class:`AloneSummary`)."""
    ok = [True] * tests
    in_line = [True] * tests
    for o in outcomes:
        if not o.success:
            ok[o.index] = False
        if not o.within_line_deadline:
            in_line[o.index] = False
    ratios = sorted(o.time_over_line for o in outcomes if o.arrived)
    return AloneSummary(
        tests=tests,
        success=sum(ok),
        robot_tasks=len(outcomes),
        robot_task_success=sum(o.success for o in outcomes),
        median_time_over_line=ratios[len(ratios) // 2] if ratios else math.inf,
        wall_s=wall_s,
        within_line_deadline=sum(in_line),
        robot_tasks_within_line_deadline=sum(o.within_line_deadline for o in outcomes),
    )


T = TypeVar("T")
R = TypeVar("R")


class BatchMapper(Protocol):
    """Where the rows' simulations run: ``map(fn, items)`` is ``[fn(i) for i in items]``.

    Results come back in input order. The off-line stage's executors
    (``spp_service.offline.executor``: a process pool, Dask) are mappers;
    the command line opens one and passes it in, so that this layer does not
    depend on the off-line stage. ``fn`` must then be picklable.
    """

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]: ...


class InlineMapper:
    """The mapper that runs everything in this process, one item after the other."""

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
        return [fn(item) for item in items]


def run_specs(
    specs: Sequence[SimSpec], seed: int, mapper: BatchMapper | None = None
) -> list[tuple[BatchResult, float]]:
    """Run every spec with one seed, through ``mapper`` (default: in this process).

    Each result comes with its own wall time in seconds.
    """
    runner = mapper if mapper is not None else InlineMapper()
    return runner.map(_timed_run, [(spec, seed) for spec in specs])


def run_rows(
    rows: Sequence[Row],
    seed: int,
    mapper: BatchMapper | None = None,
    keep_trajectory: bool = False,
    direct_time: DirectTime = "free-space",
    alone: bool = False,
) -> list[tuple[RowSummary, BatchResult]]:
    """Run the rows (one simulation each, common random numbers: the same seed for all).

    ``direct_time``: what the field rows are measured against (:data:`DirectTime`);
    the strategy rows always against the M-line. ``alone``: also run every field
    row's tasks with each robot alone in the cell (:attr:`RowSummary.alone`).
    """
    if direct_time not in DIRECT_TIMES:
        raise ConfigError(f"direct_time must be one of {list(DIRECT_TIMES)}, got {direct_time!r}")
    specs = [replace(r.spec, keep_trajectory=keep_trajectory) for r in rows]
    kind = "row-free-space" if direct_time == "free-space" else "row"
    alone_at = [i for i, r in enumerate(rows) if alone and r.spec.planner.is_field]
    runner = mapper if mapper is not None else InlineMapper()
    # one map of every run, the rows first and the alone runs after them: a pool takes
    # the next one as soon as a worker is free (no wait for the rows' slowest one); the
    # free-space rules are made there too (they run the field alone: simulator work)
    items: list[tuple[str, SimSpec, int]] = [(kind, spec, seed) for spec in specs]
    items += [("alone", rows[i].spec, seed) for i in alone_at]
    done = runner.map(_timed_item, items)
    runs = [cast(tuple[BatchResult, float], r) for r in done[: len(specs)]]
    alone_runs = [cast(tuple[tuple[AloneOutcome, ...], float], r) for r in done[len(specs) :]]
    alone_of = dict(zip(alone_at, alone_runs, strict=True))
    out = []
    for i, (row, (result, wall)) in enumerate(zip(rows, runs, strict=True)):
        summary = summarize(row, result, wall)
        summary = replace(
            summary, direct_time=direct_time if row.spec.planner.is_field else "m-line"
        )
        if i in alone_of:
            outcomes, alone_wall = alone_of[i]
            summary = replace(
                summary,
                alone=summarize_alone(row.spec.tasks_per_robot, outcomes, alone_wall),
            )
        out.append((summary, result))
    return out


def _sweep_rank(p: SweepPoint) -> tuple[int, int, float, float]:
    s = p.summary
    clearance = s.min_clearance_m if s.min_clearance_m is not None else math.inf
    return (s.robot_task_success, -s.overlaps, clearance, -s.mean_time_over_direct)


PF_SWEEP_GRID: dict[str, tuple[float, ...]] = {
    "eta": (1e-4, 1e-3, 1e-2, 1e-1),
    "rho0_m": (0.1, 0.2, 0.3),
    "k_att": (0.3, 1.0, 3.0),
}
"""The gains the sweep tries (every combination)."""


@dataclass(frozen=True)
class SweepPoint:
    """One setting of the potential-field sweep and how it did."""

    params: PotentialFieldParams
    summary: RowSummary

    def to_json(self) -> dict[str, Any]:
        s = self.summary
        return {
            "eta": self.params.eta,
            "rho0_m": self.params.rho0_m,
            "k_att": self.params.k_att,
            "tests": s.tests,
            "success": s.success,
            "robot_task_success": s.robot_task_success,
            "robot_tasks": s.robot_tasks,
            "overlaps": s.overlaps,
            "faults": dict(s.faults),
            "min_clearance_m": s.min_clearance_m,
            "mean_time_over_direct": s.mean_time_over_direct,
        }


def pf_sweep(
    cell: Cell,
    tasks: int,
    seed: int,
    mapper: BatchMapper | None = None,
    grid: Mapping[str, Iterable[float]] | None = None,
    work: WorkloadParams | None = None,
) -> tuple[SweepPoint, list[SweepPoint]]:
    """Sweep the potential field's gains on the Table III workload; return (best, all points).

    Every setting runs the same tasks (same seed). Best: most successful
    robot tasks (the paper's criterion), then fewest overlaps, then the
    largest smallest clearance between robots (the safer of equals), then
    the shortest mean time. Overlaps and clearance only break ties; the
    table reports them next to the success count.
    """
    g = grid if grid is not None else PF_SWEEP_GRID
    settings = [
        PotentialFieldParams(eta=eta, rho0_m=rho0, k_att=k)
        for eta, rho0, k in itertools.product(g["eta"], g["rho0_m"], g["k_att"])
    ]
    rows = [table3_rows(cell, tasks, pf, work)[2] for pf in settings]
    results = run_rows(rows, seed, mapper)
    points = [SweepPoint(params=p, summary=s) for p, (s, _r) in zip(settings, results, strict=True)]
    best = max(points, key=_sweep_rank)
    return best, points
