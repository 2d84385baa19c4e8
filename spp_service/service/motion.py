"""One robot's on-line planning across ticks: legs, strategies, re-anchoring.

docs/design.md §4 and §9.

This is the live counterpart of the simulation's per-robot decision and
calls the very same pure core (:func:`spp_service.planner.step.plan_step`
on a :class:`spp_service.model.scene.Scene`). It keeps no I/O: the tick loop
feeds it the robot's configuration and the peers' view and gets the next
waypoint back.

A *leg* is one move to a spot (pick spot, place spot). At the start of a
leg the motion problem is classified the way the off-line stage defines it
(:func:`spp_service.planner.problems.classify`: which peers are in the
robot's way, moving or stopped, Problem 1, 2 or 3 and the sub-case), and the
R-subspace is anchored at the current configuration ``q`` with the strategy
the table gives for (problem, robot, task, case) and that strategy's default
local direction (paper Section 2.3). The strategy then holds for the whole
leg: the EPF certifies a strategy per task, and no EPF run changes it
mid-task, so the robot does not either.

Faults of a leg (paper Sections 2.2, 3.2; docs/design.md §4), reported once each,
decided by the simulator's own rule (:class:`spp_service.sim.fault_rule.FaultRule`,
the rule the EPF certifies): ``direction-changed`` (the planner had to change
its local direction) and ``slow`` (the leg took more than twice the direct
time ``ceil(|qf − qi| / Δ)`` ticks). A leg still unfinished after
``deadline_factor`` times its direct time is given up: the tick loop fails
the job.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules
from spp_service.model.scene import Scene, robot_obstacles
from spp_service.planner.neighbours import neighbours
from spp_service.planner.problems import PeerPose, classify, interacting_peers
from spp_service.planner.step import Behaviour, StepParams
from spp_service.planner.subspace import Strategy
from spp_service.service.certificate import LiveCertificate
from spp_service.service.peers import PeerView
from spp_service.service.strategies import StrategyChooser
from spp_service.sim.fault_rule import CAUSE_DIRECTION, CAUSE_SLOW, DEFAULT_RULE, FaultRule
from spp_service.sim.leg import Leg, LegRunner
from spp_service.wire.messages import Problem

Array = NDArray[np.float64]

_PLACES_KEPT = 64  # distinct obstacle-robot tuples kept stacked (a cell has a few)

#: Picks the strategy for (problem, robot, task); task is "L1->L2" (from->to table).
StrategyLookup = Callable[[Problem, str, str], Strategy]

FAULT_DIRECTION = CAUSE_DIRECTION
FAULT_SLOW = CAUSE_SLOW


def direct_ticks(q_from: Array, q_to: Array, delta_rad: float) -> int:
    """Ticks of the obstacle-free straight move (the M-line), at least 1 (the shared rule)."""
    return FaultRule.direct_ticks(q_from, q_to, delta_rad)


@dataclass(frozen=True)
class StepOutcome:
    """What one tick of a leg decided.

    ``q_next`` is the next waypoint (rad); ``clearance_m`` the smallest
    distance to any obstacle at ``q_next`` (inf when none); ``new_faults``
    the faults first seen this tick; ``expired`` the leg passed its deadline;
    ``certificate_breach`` the message when this leg's end made the live fault
    rate of its strategy exceed the certified one (:mod:`.certificate`).
    """

    q_next: Array
    clearance_m: float
    behaviour: Behaviour
    arrived: bool
    new_faults: tuple[str, ...]
    reanchored: bool
    expired: bool
    certificate_breach: str | None = None


class MotionPlanner:
    """Plans one robot's legs tick by tick in a cell; pure (no I/O, no clock)."""

    def __init__(
        self,
        cell: Cell,
        robot: str,
        params: StepParams,
        lookup: StrategyLookup,
        *,
        rule: FaultRule = DEFAULT_RULE,
    ) -> None:
        self.cell = cell
        self.robot = robot
        self.params = params
        self.lookup = lookup
        self.rule = rule
        self.runner = LegRunner(params, rule)
        self.certificate = LiveCertificate.for_lookup(lookup)
        # the scene's constants, built once: a tick only puts in the peers
        self._scene = Scene.in_cell(cell, robot)
        # only the peers that can reach this robot's workspace count (the neighbour
        # filter, computed once from the layout): a tick costs with the neighbours, not N
        self.neighbours: tuple[str, ...] = neighbours(cell, params.h_m).get(robot, ())
        near = set(self.neighbours)
        self._peer_geometry: dict[str, tuple[Array, float]] = {}
        self._places: dict[tuple[str, ...], tuple[NDArray[np.intp], Array, Array]] = {}
        for other in cell.robots:
            if other.id in near:
                self._peer_geometry[other.id] = (
                    np.asarray(other.base_m, dtype=np.float64),
                    float(other.yaw_rad),
                )
        self.leg: Leg | None = None
        self.leg_case = "*"  #: the current leg's sub-case (its certificate's row)
        interacting_peers(cell)  # computed (and cached) now, not in a leg's first tick
        # load (or, with no cache yet, compile) the planner's compiled kernels now, not
        # inside the first tick
        compiled.warm_up()

    # --- scene ------------------------------------------------------------------------

    def obstacles(self, view: PeerView) -> Capsules:
        """Capsules of the peers at every configuration in ``view`` (q and q_cmd each).

        Only the robot's neighbours count (:attr:`neighbours`,
        :func:`spp_service.planner.neighbours.neighbours` with the planner's h): a
        peer whose reach envelope stays more than h away can never decide a step.
        Peers that are not in the cell are skipped (the tick loop logs them).
        """
        rows, bases, yaws = self._obstacle_places(view.obstacle_robots)
        if not rows.size:
            return Capsules.empty()
        q = np.asarray(view.obstacles, dtype=np.float64)
        if rows.size != q.shape[0]:
            q = q[rows]
        # one kinematics call for all of them (compiled; the tick's only obstacle work)
        return robot_obstacles(self.cell.robot, bases, yaws, q[:, None, :])

    def _obstacle_places(self, robots: tuple[str, ...]) -> tuple[NDArray[np.intp], Array, Array]:
        """Which rows of a view with obstacle ``robots`` are the cell's, and their bases (P, 3)
        and yaws (P,): the same few tuples come every tick, so each is stacked once."""
        places = self._places.get(robots)
        if places is None:
            rows = [i for i, r in enumerate(robots) if r in self._peer_geometry]
            placed = [self._peer_geometry[robots[i]] for i in rows]
            places = (
                np.array(rows, dtype=np.intp),
                np.array([base for base, _ in placed], dtype=np.float64).reshape(-1, 3),
                np.array([yaw for _, yaw in placed], dtype=np.float64),
            )
            if len(self._places) >= _PLACES_KEPT:  # e.g. a stream of unknown peer ids
                self._places.clear()
            self._places[robots] = places
        return places

    def scene(self, view: PeerView) -> Scene:
        """What this robot must keep clear of this tick."""
        return self._scene.with_obstacles(self.obstacles(view))

    def clearance(self, q: Array, view: PeerView) -> float:
        """Smallest distance (m) from the robot at ``q`` to the peers; inf if none."""
        return float(self.scene(view).clearance(np.asarray(q, dtype=np.float64)[None, :])[0])

    # --- legs -------------------------------------------------------------------------

    def start_leg(self, goal: Array, task: str, tick: int, q: Array) -> Leg:
        """Begin a move from ``q`` to ``goal``; the subspace is anchored at the first step."""
        self.leg = self.runner.start(np.asarray(q, dtype=np.float64), goal, tick, task)
        self.leg_case = "*"
        return self.leg

    def cancel_leg(self) -> None:
        self.leg = None

    def step(self, q: Array, view: PeerView, tick: int) -> StepOutcome:
        """One tick of the current leg from configuration ``q`` (rad), through the shared
        leg runner (:class:`~spp_service.sim.leg.LegRunner`, the simulator's own).

        A leg that used its planning ticks up to the deadline is given up here, before
        a step (``expired``, no waypoint). Raises PlanningError (from the core) when the
        strategy gives no subspace for this move. Requires a leg.
        """
        leg = self.leg
        if leg is None:
            raise RuntimeError("MotionPlanner.step without a leg")
        q = np.asarray(q, dtype=np.float64)
        if self.runner.expired(leg):
            breach = self._record(leg, faulted=True)
            return StepOutcome(
                q, self.clearance(q, view), Behaviour.HOLD, False, (), False, True, breach
            )
        reanchored = False
        if leg.subspace is None:
            if float(np.linalg.norm(leg.goal - q)) < 1e-9:
                # already there: no subspace needed (and none could be made)
                return StepOutcome(
                    q, self.clearance(q, view), Behaviour.GOAL, True, (), False, False
                )
            problem, case = self.classify(leg, q, view)
            self.leg_case = case
            self.runner.anchor(leg, q, self._strategy(problem, leg.task, case), problem)
            reanchored = True
        step = self.runner.step(leg, q, self.scene(view))
        result = step.result
        breach = self._record(leg, faulted=bool(leg.faults)) if result.arrived else None
        return StepOutcome(
            q_next=np.asarray(result.q_next, dtype=np.float64),
            clearance_m=float(result.clearance_m),
            behaviour=result.behaviour,
            arrived=bool(result.arrived),
            new_faults=step.new_faults,
            reanchored=reanchored,
            expired=False,
            certificate_breach=breach,
        )

    def classify(self, leg: Leg, q: Array, view: PeerView) -> tuple[Problem, str]:
        """The leg's motion problem and sub-case, as the off-line stage defines them,
        among the robot's neighbours.

        A task whose tables the cell does not name (a hand-made leg) falls back to
        the count of moving peers, with any sub-case.
        """
        start, _, end = leg.task.partition("->")
        peers: dict[str, PeerPose] = {}
        for rid in dict.fromkeys(view.obstacle_robots):
            if rid not in self._peer_geometry:  # not a neighbour: never in the way
                continue
            rows = view.obstacles[[r == rid for r in view.obstacle_robots]]
            peers[rid] = PeerPose(rows[0], rows[-1], moving=rid in view.moving)
        try:
            mp = classify(self.cell, self.robot, start or "*", end, q, leg.goal, peers)
        except ConfigError:
            return view.problem(), "*"
        return Problem(mp.problem), mp.case

    def _strategy(self, problem: Problem, task: str, case: str) -> Strategy:
        # A strategy table's chooser knows sub-cases; a plain lookup function
        # (tests, benchmarks) is asked for (problem, robot, task) only.
        if isinstance(self.lookup, StrategyChooser):
            return self.lookup(problem, self.robot, task, case)
        return self.lookup(problem, self.robot, task)

    def _record(self, leg: Leg, faulted: bool) -> str | None:
        """A leg ended: count it on its strategy's live certificate."""
        if leg.strategy is None or leg.problem is None:
            return None
        problem = Problem(leg.problem)
        return self.certificate.record(
            problem, self.robot, leg.task, leg.strategy, faulted, case=self.leg_case
        )
