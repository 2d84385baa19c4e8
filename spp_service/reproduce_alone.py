"""Why a potential field misses a task alone in the cell: each task's outcome and its cause.

``spp reproduce alone`` (docs/reproduction.md "The field alone: which tasks
it misses, and why"). The field rows' ``alone`` counts
(:func:`spp_service.sim.field_time.alone_outcomes`) chain the tasks as the
workload does: a task the field gives up leaves the arm where it stands at
its deadline (five times the M-line time), and the next task starts there.
This module runs the same tasks the same way (the same
:func:`~spp_service.sim.field_time.free_run`, so the chained counts are
those of the row's ``alone`` object) and, for every task not reached within
the deadline every method has, names its cause:

- ``late``: it arrives, but after five times its M-line time (an expiry);
  ``stuck-on-the-way``: it arrives in time, but its step vanished for the
  fault rule's stuck ticks on the way;
- ``same-hand``: it stops with wrist and tool tip within :data:`HAND_TOLERANCE_M`
  of their places at the goal but the joints elsewhere (another posture
  with the same hand: the well is met, the joint-space goal tolerance is not);
- ``local-minimum``: it stops (or crawls) with the hand away from the goal:
  a minimum of the field; ``over_back`` when the arm leans back past the
  vertical there (shoulder above 90°), ``at_limits`` the joints at a limit;
- ``cascade``: the task started where a given-up task left the arm and,
  from its own start in the workload (the previous task's goal), is
  reached within the deadline.

Every task is also run from its own start in the workload (``independent``),
so a minimum is counted once, not again for every task that starts in it.
Pure, deterministic for (spec, seed). Raises ConfigError for the strategy planner.

``well`` runs the centralised field with another operational-space well
than the row's (:attr:`~spp_service.sim.potential_fields.PotentialFieldParams.well`):
``"wrist-tip"`` pulls wrist W and tool tip T to their places at the goal,
``"elbow-wrist-tip"`` the elbow E as well (the same gain; everything else,
the step rule included, is the row's field, compiled as the row runs it).
Wrist and tool tip fix the hand, not the arm: a second posture, the arm
turned about its waist and leaning back over its shoulder, puts them near
the same places, and it is where the missed tasks of the wrist-and-tool
well stop (``over_back``). The task's goal is a configuration; the elbow's
place fixes the posture of that configuration (module docstring of
:mod:`spp_service.sim.potential_fields`, "The elbow").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model.robot import joint_points
from spp_service.sim import potential_fields as pf_mod
from spp_service.sim.field_time import FREE_CAP_FACTOR, FreeRun, free_run
from spp_service.sim.simulation import PlannerKind, SimSpec, make_workload

__all__ = ["HAND_TOLERANCE_M", "WELLS", "AloneTask", "diagnose_alone", "summary"]

WELLS = tuple(pf_mod.WELL_POINTS)
"""The operational-space wells :func:`diagnose_alone` runs (module docstring)."""

Array = NDArray[np.float64]

HAND_TOLERANCE_M = 0.01
"""Wrist and tool tip this close (m) to their places at the goal: the hand is there."""

_LIMIT_RAD = 1e-6


@dataclass(frozen=True)
class AloneTask:
    """One robot task run by the field alone in the cell (module docstring).

    ``ok``: reached within five times its M-line time, chained as the row
    counts it; ``independent_ok``: the same, started from its own start in
    the workload; ``hand_error_m``: the larger of the wrist's and the tool
    tip's distance to their places at the goal where the field ended;
    ``at_limits``: the joints (0-based) at a limit there.
    """

    robot_id: str
    index: int
    ok: bool
    independent_ok: bool
    chained_start: bool
    arrived: bool
    ticks: int
    line_ticks: int
    cause: str
    hand_error_m: float
    over_back: bool
    at_limits: tuple[int, ...]
    waist_travel_rad: float

    def to_json(self) -> dict[str, object]:
        return {
            "robot": self.robot_id,
            "index": self.index,
            "ok": self.ok,
            "independent_ok": self.independent_ok,
            "chained_start": self.chained_start,
            "arrived": self.arrived,
            "ticks": self.ticks,
            "line_ticks": self.line_ticks,
            "cause": self.cause,
            "hand_error_m": round(self.hand_error_m, 4),
            "over_back": self.over_back,
            "at_limits": list(self.at_limits),
            "waist_travel_rad": round(self.waist_travel_rad, 3),
        }


def _hand_error(spec: SimSpec, robot_id: str, q: Array, goal: Array) -> float:
    place = spec.cell.placement(robot_id)
    pts = joint_points(
        spec.cell.robot, np.asarray(place.base_m), place.yaw_rad, np.stack([q, goal])
    )
    return float(np.linalg.norm(pts[0, 4:6] - pts[1, 4:6], axis=-1).max())


def diagnose_alone(spec: SimSpec, seed: int, well: str | None = None) -> tuple[AloneTask, ...]:
    """Every task of the workload of ``(spec, seed)`` run by ``spec``'s field alone, with its
    cause when missed (module docstring). ``well``: one of :data:`WELLS` for the centralised
    field (default: the row's own, ``spec.pf.well``); the per-robot field has no
    operational well and ignores it. Raises ConfigError for the strategy planner or an
    unknown well."""
    if not spec.planner.is_field:
        raise ConfigError("diagnose_alone applies to the potential-field planners only")
    if well is not None and well not in WELLS:
        raise ConfigError(f"well must be one of {', '.join(WELLS)}, got {well!r}")
    if well is not None and spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL:
        spec = replace(spec, pf=replace(spec.pf, well=well))  # type: ignore[arg-type]
    work_ss, _order = np.random.SeedSequence(int(seed)).spawn(2)
    workload = make_workload(spec, np.random.default_rng(work_ss))
    rule = spec.faults
    delta, h = spec.step.delta_rad, spec.step.h_m
    lower = np.asarray(spec.cell.robot.lower_rad)
    upper = np.asarray(spec.cell.robot.upper_rad)

    def run(robot: str, start: Array, goal: Array, cap: float) -> FreeRun:
        return free_run(
            spec.cell, robot, spec.planner, spec.pf, start, goal, delta, h, cap, rule=rule
        )

    def within(fr: FreeRun) -> bool:
        return fr.arrived and not fr.stuck and not rule.expired(fr.ticks, fr.line_ticks)

    out: list[AloneTask] = []
    for w in workload.robots:
        x = np.asarray(w.ends[0], dtype=np.float64)
        for n in range(w.tasks):
            own = np.asarray(w.ends[n], dtype=np.float64)
            goal = np.asarray(w.ends[n + 1], dtype=np.float64)
            chained = not np.array_equal(x, own)
            free = run(w.robot_id, x, goal, FREE_CAP_FACTOR)
            ok = within(free)
            independent = ok if not chained else within(run(w.robot_id, own, goal, 5.0))
            q_end = np.asarray(free.q_end, dtype=np.float64)
            error = _hand_error(spec, w.robot_id, q_end, goal)
            limits = tuple(
                int(j)
                for j in np.flatnonzero(
                    (q_end <= lower + _LIMIT_RAD) | (q_end >= upper - _LIMIT_RAD)
                )
            )
            if ok:
                cause = "ok"
            elif free.arrived:
                cause = "late" if rule.expired(free.ticks, free.line_ticks) else "stuck-on-the-way"
            elif chained and independent:
                cause = "cascade"
            elif error <= HAND_TOLERANCE_M:
                cause = "same-hand"
            else:
                cause = "local-minimum"
            out.append(
                AloneTask(
                    robot_id=w.robot_id,
                    index=n,
                    ok=ok,
                    independent_ok=independent,
                    chained_start=chained,
                    arrived=free.arrived,
                    ticks=free.ticks,
                    line_ticks=free.line_ticks,
                    cause=cause,
                    hand_error_m=error if not ok else 0.0,
                    over_back=bool(q_end[1] > math.pi / 2) and not ok,
                    at_limits=limits if not ok else (),
                    waist_travel_rad=abs(float(goal[0] - x[0])),
                )
            )
            if free.arrived:
                x = goal
            else:  # given up at the deadline: it stands where the field is then
                x = np.asarray(run(w.robot_id, x, goal, rule.deadline_factor).q_end)
    return tuple(out)


def summary(tasks: tuple[AloneTask, ...]) -> dict[str, object]:
    """Counts: tasks, reached chained (as the row), reached from their own starts, causes."""
    causes: dict[str, int] = {}
    for t in tasks:
        if not t.ok:
            causes[t.cause] = causes.get(t.cause, 0) + 1
    return {
        "robot_tasks": len(tasks),
        "ok": sum(t.ok for t in tasks),
        "independent_ok": sum(t.independent_ok for t in tasks),
        "causes": causes,
        "over_back": sum(t.over_back for t in tasks),
    }
