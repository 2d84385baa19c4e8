"""One leg runner: the planning step of a task and its bookkeeping, for every caller.

A *leg* (a task, in the paper's words) is one move from where the robot
stands to a goal configuration. The simulator (:mod:`spp_service.sim.simulation`,
and through it the EPF stage that certifies the strategies) and the live
controller (:mod:`spp_service.service.motion`) run every leg through the
same :class:`LegRunner`, so what the EPF certifies is what the arm runs:

- :meth:`LegRunner.start`: the direct time ``ceil(|q_f − q_i| / Δ)`` ticks
  (:meth:`~spp_service.sim.fault_rule.FaultRule.direct_ticks`);
- :meth:`LegRunner.anchor`: the R-subspace at ``q`` with a strategy's
  ``v2`` and default local direction (paper Section 2.3; the live robot
  anchors again when its motion problem changes mid-leg);
- :meth:`LegRunner.expired`: the one expiry rule, asked *before* a planning
  step: a leg that has used ``deadline_factor × direct`` planning ticks
  without arriving is given up (ticks held without planning, as the live
  robot holds for a stale peer, are not counted);
- :meth:`LegRunner.step`: :func:`~spp_service.planner.step.plan_step`, then
  :meth:`LegRunner.record`, the fault rule's bookkeeping: a changed local
  direction, a go-around, the planning ticks used, the faults first seen this
  step (``direction-changed``, ``slow``), each once. A caller that runs the
  same compiled step inside a larger compiled call (the simulator's tick,
  :mod:`spp_service.sim.compiled_tick`) hands its result to ``record``; the
  simulator's compiled tick loop (:mod:`spp_service.sim.compiled_loop`) runs
  this bookkeeping in its compiled form between a task's events and is held to
  ``record`` by tests/sim/test_simulation_speed.py (the same records and
  trajectory as the loop that calls ``record``);
- :meth:`LegRunner.causes`: the faults of a finished leg.

Pure: no I/O, no clock; the caller owns the scene and the tick count.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from spp_service.model.scene import Scene
from spp_service.planner.step import Behaviour, StepParams, StepResult, plan_step
from spp_service.planner.subspace import Strategy, Subspace, make_subspace
from spp_service.sim.fault_rule import CAUSE_DIRECTION, CAUSE_SLOW, DEFAULT_RULE, FaultRule

Array = NDArray[np.float64]


@dataclass
class Leg:
    """One move to ``goal`` (5 joints, rad) begun at tick ``start_tick``.

    ``direct`` is the direct time (ticks); ``planned`` the planning ticks used
    so far; ``faults`` the faults reported so far; ``direction_changed`` and
    ``went_around`` what the planner did during the leg. ``task``,
    ``problem`` and ``anchors`` are the live robot's labels.
    """

    goal: Array
    start_tick: int
    direct: int
    task: str = ""
    problem: str | None = None
    strategy: Strategy | None = None
    subspace: Subspace | None = None
    local_direction: int = 1
    planned: int = 0
    anchors: int = 0
    direction_changed: bool = False
    went_around: bool = False
    faults: set[str] = field(default_factory=set)


@dataclass(frozen=True)
class LegStep:
    """What one planning step of a leg gave: the planner's result, the faults first
    seen in it."""

    result: StepResult
    new_faults: tuple[str, ...]


@dataclass(frozen=True)
class LegRunner:
    """Runs legs with step parameters ``params`` under the fault rule ``rule``."""

    params: StepParams
    rule: FaultRule = DEFAULT_RULE

    def start(self, q: Array, goal: Array, tick: int, task: str = "") -> Leg:
        """A leg from ``q`` to ``goal`` at tick ``tick`` (not anchored yet)."""
        goal = np.asarray(goal, dtype=np.float64)
        direct = self.rule.direct_ticks(q, goal, self.params.delta_rad)
        return Leg(goal=goal, start_tick=tick, direct=direct, task=task)

    def anchor(self, leg: Leg, q: Array, strategy: Strategy, problem: str | None = None) -> None:
        """Anchor the R-subspace at ``q`` with ``strategy`` (its default local direction).

        Raises PlanningError when the strategy gives no subspace for this move.
        """
        leg.strategy = strategy
        leg.problem = problem
        leg.local_direction = strategy.local_direction
        leg.subspace = make_subspace(q, leg.goal, np.asarray(strategy.v2, dtype=np.float64))
        leg.anchors += 1

    def expired(self, leg: Leg) -> bool:
        """Whether the leg is given up now, before its next planning step."""
        return self.rule.expired(leg.planned, leg.direct)

    def step(self, leg: Leg, q: Array, scene: Scene) -> LegStep:
        """One planning step from ``q`` in ``scene``; the leg must be anchored."""
        if leg.subspace is None:
            raise RuntimeError("LegRunner.step on a leg that is not anchored")
        result = plan_step(q, leg.subspace, leg.local_direction, scene, self.params)
        return self.record(leg, result)

    def record(self, leg: Leg, result: StepResult) -> LegStep:
        """The bookkeeping of one planning step of the anchored ``leg`` that gave ``result``
        (what :meth:`step` does after planning)."""
        self.count(leg)
        if result.behaviour is not Behaviour.GOAL:
            leg.went_around = True
        if (
            result.behaviour is Behaviour.DIRECTION_CHANGED
            or result.local_direction != leg.local_direction
        ):
            leg.direction_changed = True
        leg.local_direction = result.local_direction
        new: list[str] = []
        if leg.direction_changed and CAUSE_DIRECTION not in leg.faults:
            new.append(CAUSE_DIRECTION)
        if self.rule.slow(leg.planned, leg.direct) and CAUSE_SLOW not in leg.faults:
            new.append(CAUSE_SLOW)
        leg.faults.update(new)
        return LegStep(result, tuple(new))

    @staticmethod
    def count(leg: Leg) -> None:
        """One planning tick used (a planner other than the strategy's counts its own)."""
        leg.planned += 1

    def causes(self, leg: Leg, ticks: int, arrived: bool, stuck: bool = False) -> tuple[str, ...]:
        """The faults of a leg that ended after ``ticks`` ticks (arrived or given up)."""
        return self.rule.finished_causes(
            ticks, leg.direct, arrived, direction_changed=leg.direction_changed, stuck=stuck
        )
