"""A potential field judged against its own free-space time (docs/reproduction.md).

The fault rule (:mod:`spp_service.sim.fault_rule`) measures a task against
its *direct time*: slow after twice it, given up after five times it. For
the strategy planner the direct time is the obstacle-free M-line's, because
that is the path it takes when nothing is in its way. A potential field
with an operational-space well does not follow the M-line even in an empty
cell: it pulls the hand straight through space, and its joint-space path is
longer (median about 2.5 times the M-line's in the paper's cell). Measured
against the M-line, such a field is "slow" before it has met anybody.

:class:`FreeSpaceRule` gives the field the same rule with its own direct
time: the ticks the same field needs for the same task (same robot, start,
goal, tables) with no other robot in the cell. Every method is thus judged
against its own obstacle-free time, with the same factors (2 and 5); a
field's fault with peers is a fault of the interaction. Where the field does
not arrive alone within :data:`FREE_CAP_FACTOR` times the M-line time, its
free time is the M-line's (it is judged as before; such a task is counted
as a fault of the field alone by :func:`alone_outcomes`).

The rule keys tasks by their goal configuration, which is drawn once per
task by the workload (:func:`spp_service.sim.simulation.make_workload`);
:func:`free_space_rule` builds that key map for a spec and seed. A goal the
map does not hold (it never happens for the workload of that seed; a test
checks it) falls back to the M-line time and is counted in
:attr:`FreeSpaceRule.misses`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell
from spp_service.model.scene import Scene
from spp_service.sim import potential_fields
from spp_service.sim.fault_rule import DEFAULT_RULE, FaultRule
from spp_service.sim.potential_fields import (
    PotentialFieldParams,
    central_step,
    field_step,
    free_ticks,
)
from spp_service.sim.simulation import PlannerKind, SimSpec, seed_workload

Array = NDArray[np.float64]

FREE_CAP_FACTOR = 20.0
"""The free-space run stops after this many times the M-line time (no arrival: see module)."""


@dataclass(frozen=True)
class FreeRun:
    """The field alone on one task: arrived, ticks used, M-line ticks, where it ended (5,)
    rad, and whether it was stuck on the way (the fault rule's vanishing step)."""

    arrived: bool
    ticks: int
    line_ticks: int
    q_end: tuple[float, ...] = ()
    stuck: bool = False


def free_run(
    cell: Cell,
    robot_id: str,
    planner: PlannerKind,
    pf: PotentialFieldParams,
    q_from: Array,
    q_to: Array,
    delta_rad: float,
    h_m: float,
    cap_factor: float = FREE_CAP_FACTOR,
    rule: FaultRule = DEFAULT_RULE,
) -> FreeRun:
    """Run the field of ``planner`` for robot ``robot_id`` alone in ``cell`` from q_from to q_to.

    The cell's tables are there, no other robot is. Stops at arrival or
    after ``cap_factor`` times the M-line time; ``stuck`` as ``rule`` counts
    it. Each run is made once per process (a pure function of its arguments).
    Raises ConfigError for the strategy planner (it has no field).
    """
    if not planner.is_field:
        raise ConfigError("free_run: the strategy planner's free-space time is the M-line's")
    a = np.asarray(q_from, dtype=np.float64)
    b = np.asarray(q_to, dtype=np.float64)
    cell_json = cell.model_dump_json()
    key = (
        _CELLS.setdefault(cell_json, len(_CELLS)),  # a number per cell content
        robot_id,
        planner,
        pf,
        a.shape,
        a.tobytes(),
        b.shape,
        b.tobytes(),
        float(delta_rad),
        float(h_m),
        float(cap_factor),
        float(rule.stuck_step_rad),
        int(rule.stuck_ticks),
        # which step runs (the same ticks either way; the switches compare the two)
        potential_fields.COMPILED_FIELD_STEP,
        potential_fields.COMPILED_MOTION_TEST,
    )
    found = _FREE_RUNS.get(key)
    if found is None:
        found = _free_run(cell, robot_id, planner, pf, a, b, delta_rad, h_m, cap_factor, rule)
        if len(_FREE_RUNS) >= _FREE_RUNS_MAX:
            _FREE_RUNS.clear()
        _FREE_RUNS[key] = found
    if len(_CELLS) > _CELLS_MAX:  # cells numbered anew: no run is kept under an old one
        _CELLS.clear()
        _FREE_RUNS.clear()
    return found


_FREE_RUNS: dict[tuple[object, ...], FreeRun] = {}
_CELLS: dict[str, int] = {}
_CELLS_MAX = 64
_FREE_RUNS_MAX = 10_000
"""Free-space runs kept for the next call in this process with the same arguments (a field
row's free-space rule and its tasks alone run the same tasks; a :class:`FreeRun` is
immutable), keyed by every argument and the switches of the compiled step."""


def _free_run(
    cell: Cell,
    robot_id: str,
    planner: PlannerKind,
    pf: PotentialFieldParams,
    q_from: Array,
    q_to: Array,
    delta_rad: float,
    h_m: float,
    cap_factor: float,
    rule: FaultRule,
) -> FreeRun:
    """:func:`free_run` computed."""
    line = FaultRule.direct_ticks(q_from, q_to, delta_rad)
    scene = Scene.in_cell(cell, robot_id)
    boxes = tuple(cell.boxes())
    x = np.asarray(q_from, dtype=np.float64).copy()
    goal = np.asarray(q_to, dtype=np.float64)
    cap = max(1, math.ceil(cap_factor * line))
    central = planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL
    ran = free_ticks(
        scene,
        central,
        x,
        goal,
        pf,
        delta_rad,
        h_m,
        cap,
        rule.stuck_step_rad,
        rule.stuck_ticks,
        boxes,
    )
    if ran is not None:  # the whole run as one compiled call, the same ticks
        arrived, ticks, q_end, ran_stuck = ran
        return FreeRun(arrived, ticks, line, tuple(float(v) for v in q_end), ran_stuck)
    still, stuck = 0, False
    for k in range(cap):
        if central:
            fs = central_step(scene, x, goal, pf, delta_rad, h_m, boxes)
        else:
            fs = field_step(scene, x, goal, pf, delta_rad, h_m)
        moved = fs.q_next - x
        x = fs.q_next
        if fs.arrived:
            return FreeRun(True, k + 1, line, tuple(float(v) for v in x), stuck)
        if math.sqrt(float(moved @ moved)) < rule.stuck_step_rad:
            still += 1
            stuck = stuck or still >= rule.stuck_ticks
        else:
            still = 0
    return FreeRun(False, cap, line, tuple(float(v) for v in x), stuck)


@dataclass(frozen=True)
class FreeSpaceRule(FaultRule):
    """:class:`FaultRule` whose direct time is the field's own free-space time (module docstring).

    Attributes (besides the factors of :class:`FaultRule`):
        cell: the cell the field runs in.
        planner: which field.
        pf: its gains.
        h_m: the step's h (only for the field's ``blocked`` flag; no effect on its path).
        goals: goal configuration bytes -> robot id, for the tasks of one workload.
    """

    cell: Cell | None = None
    planner: PlannerKind = PlannerKind.POTENTIAL_FIELDS_CENTRAL
    pf: PotentialFieldParams | None = None
    h_m: float = 0.0
    goals: dict[bytes, str] = field(default_factory=dict, compare=False, hash=False, repr=False)
    _cache: dict[bytes, FreeRun] = field(
        default_factory=dict, compare=False, hash=False, repr=False
    )
    _misses: list[int] = field(default_factory=lambda: [0], compare=False, hash=False, repr=False)

    @property
    def misses(self) -> int:
        """Tasks whose goal was not in :attr:`goals` (judged by the M-line time)."""
        return self._misses[0]

    def direct_ticks(self, q_from: ArrayLike, q_to: ArrayLike, delta_rad: float) -> int:  # type: ignore[override]
        """The field's free-space ticks for this task (M-line ticks: unknown, not arrived)."""
        a = np.asarray(q_from, dtype=np.float64)
        b = np.asarray(q_to, dtype=np.float64)
        robot_id = self.goals.get(b.tobytes())
        if robot_id is None or self.cell is None or self.pf is None:
            self._misses[0] += 1
            return FaultRule.direct_ticks(a, b, delta_rad)
        key = a.tobytes() + b.tobytes() + robot_id.encode()
        run = self._cache.get(key)
        if run is None:
            run = free_run(self.cell, robot_id, self.planner, self.pf, a, b, delta_rad, self.h_m)
            self._cache[key] = run
        return run.ticks if run.arrived else run.line_ticks

    def free_runs(self) -> tuple[FreeRun, ...]:
        """The free-space runs made so far (one per distinct task)."""
        return tuple(self._cache.values())


def workload_goals(spec: SimSpec, seed: int) -> dict[bytes, str]:
    """Goal bytes -> robot id for every task of the workload ``run_batch(spec, seed)`` draws.

    The workload is :func:`spp_service.sim.simulation.seed_workload`'s, the one
    ``run_batch`` runs (drawn once per process).
    """
    workload = seed_workload(spec, seed)
    goals: dict[bytes, str] = {}
    for w in workload.robots:
        for end in w.ends[1:]:
            goals[np.asarray(end, dtype=np.float64).tobytes()] = w.robot_id
    return goals


def free_space_rule(spec: SimSpec, seed: int, base: FaultRule = DEFAULT_RULE) -> FreeSpaceRule:
    """The :class:`FreeSpaceRule` of a field row for one seed (its factors from ``base``).

    Raises ConfigError for a strategy-planner spec.
    """
    if not spec.planner.is_field:
        raise ConfigError("free_space_rule applies to the potential-field planners only")
    return FreeSpaceRule(
        slow_factor=base.slow_factor,
        deadline_factor=base.deadline_factor,
        stuck_ticks=base.stuck_ticks,
        stuck_step_rad=base.stuck_step_rad,
        cell=spec.cell,
        planner=spec.planner,
        pf=spec.pf,
        h_m=spec.step.h_m,
        goals=workload_goals(spec, seed),
    )


def with_free_space_rule(spec: SimSpec, seed: int) -> SimSpec:
    """``spec`` judged by its own free-space time (fields), or unchanged (strategy planner)."""
    if not spec.planner.is_field:
        return spec
    return replace(spec, faults=free_space_rule(spec, seed, spec.faults))


@dataclass(frozen=True)
class AloneOutcome:
    """One robot task of the workload run by the field with the robot alone in the cell.

    ``success``: no fault under the rule of the row with peers (its own
    free-space time: the task arrived, not stuck); ``within_line_deadline``:
    it arrived within the deadline every method has, five times its M-line
    time, not stuck.
    """

    robot_id: str
    index: int
    arrived: bool
    ticks: int
    line_ticks: int
    success: bool
    within_line_deadline: bool

    @property
    def time_over_line(self) -> float:
        return self.ticks / self.line_ticks


def alone_outcomes(spec: SimSpec, seed: int) -> tuple[AloneOutcome, ...]:
    """Every task of the workload of ``(spec, seed)``, each robot alone in the cell.

    The tasks chain as in the run with peers: a task that arrives ends on its
    goal; one the free-space rule gives up (it does not arrive alone within
    :data:`FREE_CAP_FACTOR` times its M-line time, so its deadline is five
    times the M-line time) leaves the robot where the field stands after that
    deadline, and the next task starts there. The field and its gains are
    ``spec``'s; no peer. Raises ConfigError for a strategy spec.
    """
    if not spec.planner.is_field:
        raise ConfigError("alone_outcomes applies to the potential-field planners only")
    workload = seed_workload(spec, seed)  # shared, read only
    rule = spec.faults
    delta = spec.step.delta_rad
    out = []
    for w in workload.robots:
        x = np.array(w.ends[0], dtype=np.float64)  # copies: the workload's are read only
        for n in range(w.tasks):
            goal = np.array(w.ends[n + 1], dtype=np.float64)

            def run(
                cap: float, start: Array = x, to: Array = goal, robot: str = w.robot_id
            ) -> FreeRun:
                return free_run(
                    spec.cell,
                    robot,
                    spec.planner,
                    spec.pf,
                    start,
                    to,
                    delta,
                    spec.step.h_m,
                    cap_factor=cap,
                    rule=rule,
                )

            free = run(FREE_CAP_FACTOR)
            ok = free.arrived and not free.stuck
            out.append(
                AloneOutcome(
                    robot_id=w.robot_id,
                    index=n,
                    arrived=free.arrived,
                    ticks=free.ticks,
                    line_ticks=free.line_ticks,
                    success=ok,
                    within_line_deadline=ok and not rule.expired(free.ticks, free.line_ticks),
                )
            )
            if free.arrived:
                x = goal
            else:  # given up at the deadline of the M-line time: it stands where it is then
                x = np.asarray(run(rule.deadline_factor).q_end, dtype=np.float64)
    return tuple(out)
