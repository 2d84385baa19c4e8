"""Tables II/III-style statistics for a cell of N arms, with the strategy table's choices.

``spp reproduce cell --cell line-6 --table FILE`` (docs/reproduction.md "A cell of six
arms"). The rows are simulations of :func:`spp_service.sim.simulation.run_batch`
on the paper's workload (each robot back and forth between its two tables,
task ends in a ball around the spots, staggered random delays):

- **the whole cell** (Table III-style): every robot moves. Each robot then
  has every peer it interacts with moving
  (:func:`~spp_service.planner.problems.interacting_peers`: a shared table or a
  crossing shuttle), the problem the live classifier names for it: Problem 3
  with that set as the sub-case (Problem 2 with one such peer). Its strategy
  is the table's entry for that problem, robot, any task and that sub-case
  (:func:`~spp_service.planner.strategy_table.lookup`). A robot holds one
  strategy for the run, as the live service holds one per leg.
- **fold for every robot**: the same workload with the paper's fold for all, the
  reference the table's choices are measured against.
- **every interacting pair alone** (Table II-style, ``pairs``): the two robots
  of each pair moving, the others absent, each with its Problem-2 entry
  (sub-case: the other robot).

A robot whose problem has no entry in the table is refused with a
ConfigError naming it (the row would be uncertified).

:func:`parked_blocks` names the faulted tasks whose goal a *parked* peer
blocks: a robot that has done all its tasks stays at its last task end (or,
with ``WorkloadParams.park``, the default of ``spp reproduce cell``, goes to
its rest posture, :func:`spp_service.sim.workload.rest_posture`), and a goal
within h of it is one the planner (which never comes within h of a peer)
cannot reach, whatever its strategy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules
from spp_service.model.robot import capsules
from spp_service.model.scene import Scene
from spp_service.planner.problems import case_of, interacting_peers
from spp_service.planner.strategy_table import StrategyEntry, StrategyTable, lookup
from spp_service.planner.subspace import STRATEGIES, Strategy
from spp_service.sim.simulation import BatchResult, RobotSpec, SimSpec, make_workload
from spp_service.sim.tables import Row, WorkloadParams
from spp_service.sim.workload import rest_posture

__all__ = [
    "Blocked",
    "Choice",
    "cell_rows",
    "choice_of",
    "parked_blocks",
    "strategy_of",
    "tests_lost_only_to_parking",
]


@dataclass(frozen=True)
class Choice:
    """The table entry a robot of a row plans with: problem, sub-case, strategy, estimate."""

    robot: str
    problem: str
    case: str
    strategy: Strategy
    entry: StrategyEntry

    def to_json(self) -> dict[str, object]:
        return {
            "robot": self.robot,
            "problem": self.problem,
            "case": self.case,
            "strategy": self.strategy.name,
            "v2": list(self.strategy.v2),
            "local_direction": self.strategy.local_direction,
            "entry": {
                "task": self.entry.task,
                "case": self.entry.case,
                "p_fault": self.entry.p_fault,
                "ci90": list(self.entry.ci90),
                "n": self.entry.n,
            },
        }


def strategy_of(entry: StrategyEntry) -> Strategy:
    """The strategy of a table entry, named as the shipped one with the same v2 and local
    direction (or ``table``)."""
    for name, s in STRATEGIES.items():
        if tuple(s.v2) == tuple(entry.v2) and s.local_direction == entry.local_direction:
            return Strategy(name, s.v2, s.local_direction)
    return Strategy("table", tuple(entry.v2), entry.local_direction)


def choice_of(table: StrategyTable, robot: str, moving_peers: tuple[str, ...]) -> Choice:
    """The table's choice for ``robot`` when ``moving_peers`` (its interacting peers that
    move with it) are in its way: Problem 2 for one, 3 for more, 1 for none.

    Raises ConfigError when the table has no entry for it.
    """
    problem = "p1" if not moving_peers else "p2" if len(moving_peers) == 1 else "p3"
    case = case_of(moving_peers)
    entry = lookup(table, problem, robot, "*", case)
    if entry is None:
        raise ConfigError(
            f"strategy table for cell {table.cell!r}: no entry for {problem} robot {robot} "
            f"case {case} (uncertified)"
        )
    return Choice(robot, problem, case, strategy_of(entry), entry)


def cell_rows(
    cell: Cell,
    table: StrategyTable,
    tasks: int,
    work: WorkloadParams | None = None,
    pairs: bool = True,
) -> tuple[list[Row], list[list[Choice]]]:
    """The rows of module docstring, and per row the choices of its robots (empty for the
    fold reference). Raises ConfigError for a table made for another cell."""
    if table.cell != cell.name:
        raise ConfigError(f"strategy table is for cell {table.cell!r}, not {cell.name!r}")
    w = work if work is not None else WorkloadParams()
    peers = interacting_peers(cell)
    ids = tuple(p.id for p in cell.robots)
    whole = [choice_of(table, r, peers[r]) for r in ids]
    rows = [
        Row(
            name=f"strategy table, all {len(ids)} robots",
            spec=w.spec(cell, tuple(RobotSpec(c.robot, c.strategy) for c in whole), tasks),
        ),
        Row(
            name=f"fold for every robot, all {len(ids)} robots",
            spec=w.spec(cell, tuple(RobotSpec(r, STRATEGIES["fold"]) for r in ids), tasks),
        ),
    ]
    choices: list[list[Choice]] = [whole, []]
    if pairs:
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if b not in peers[a]:
                    continue
                pair = [choice_of(table, a, (b,)), choice_of(table, b, (a,))]
                rows.append(
                    Row(
                        name=f"{a} + {b} alone (Problem 2)",
                        spec=w.spec(
                            cell, tuple(RobotSpec(c.robot, c.strategy) for c in pair), tasks
                        ),
                    )
                )
                choices.append(pair)
    return rows, choices


@dataclass(frozen=True)
class Blocked:
    """A faulted task whose goal lies within h of a peer parked after its last task.

    ``clearance_m``: the robot at its goal against the parked peer (m, <= h).
    """

    robot: str
    index: int
    peer: str
    clearance_m: float

    def to_json(self) -> dict[str, object]:
        return {
            "robot": self.robot,
            "index": self.index,
            "peer": self.peer,
            "clearance_m": round(self.clearance_m, 4),
        }


def parked_blocks(spec: SimSpec, seed: int, result: BatchResult) -> tuple[Blocked, ...]:
    """The faulted tasks of ``run_batch(spec, seed)`` (``result``) whose goal lies within h
    of a peer that had finished all its tasks before this task ended, parked at its last
    task end (its last task reached; a peer whose last task was given up is not counted),
    or at its rest posture when ``spec.park`` (as if its leg there had arrived).

    The goals are the workload's (the same draw as ``run_batch``'s, its first stream).
    """
    work_ss, _order = np.random.SeedSequence(int(seed)).spawn(2)
    workload = make_workload(spec, np.random.default_rng(work_ss))
    ends = {w.robot_id: w.ends for w in workload.robots}
    finished: dict[str, int] = {}
    last_ok: dict[str, bool] = {}
    for t in result.tasks:
        end = t.start_tick + t.ticks
        if end >= finished.get(t.robot_id, -1):
            finished[t.robot_id] = end
            last_ok[t.robot_id] = t.index == spec.tasks_per_robot - 1 and t.success
    radii = np.asarray(spec.cell.robot.radii_m, dtype=np.float64)
    out: list[Blocked] = []
    for t in result.tasks:
        if t.success:
            continue
        goal = np.asarray(ends[t.robot_id][t.index + 1], dtype=np.float64)
        for peer, done in finished.items():
            if peer == t.robot_id or not last_ok[peer] or done > t.start_tick + t.ticks:
                continue
            place = spec.cell.placement(peer)
            last = rest_posture(spec.cell.robot) if spec.park else ends[peer][-1]
            q = np.asarray(last, dtype=np.float64)[None]
            s, e = capsules(spec.cell.robot, np.asarray(place.base_m), place.yaw_rad, q)
            scene = Scene.in_cell(spec.cell, t.robot_id, Capsules(s[0], e[0], radii), boxes=())
            clearance = float(scene.clearance(goal[None])[0])
            if clearance <= spec.step.h_m:
                out.append(Blocked(t.robot_id, t.index, peer, clearance))
                break
    return tuple(out)


def tests_lost_only_to_parking(result: BatchResult, blocked: tuple[Blocked, ...]) -> int:
    """Faulted tests (the i-th task of every robot) all of whose faulted tasks are in
    ``blocked``."""
    faulted: dict[int, set[str]] = {}
    for t in result.tasks:
        if not t.success:
            faulted.setdefault(t.index, set()).add(t.robot_id)
    hit: dict[int, set[str]] = {}
    for b in blocked:
        hit.setdefault(b.index, set()).add(b.robot)
    return sum(1 for i, robots in faulted.items() if robots <= hit.get(i, set()))
