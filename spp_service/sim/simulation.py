"""Discrete-time simulation of Problems 2 and 3 (paper Sections 2.2.3 and 3.2).

docs/design.md §4 and §5.

The clock is simulated: one step of the loop is one 0.2 s tick, run as fast
as the CPU allows. Every robot follows its workload (:mod:`.workload`): wait
a random delay, then plan tick by tick to the task end, then the next task.

Who decides first matters (docs/design.md §4). Each tick the robots decide in a
random order; a robot sees every peer at its current configuration ``q`` and,
when that peer has already decided this tick, also at its commanded next
configuration ``q_cmd``; a peer that has not decided yet is seen at ``q``
only (its previous command, which it has just reached). That is what a
robot sees in the live cell, where every robot ticks at its own phase and
publishes ``q`` and ``q_cmd``. Between ticks every robot moves linearly in
joint space from ``q`` to ``q_cmd``; the trajectory (one row per tick) is
exactly a trace of docs/design.md §10 and is audited continuously by
:mod:`.audit`.

Faults of a task (Sections 2.2 and 3.2; docs/design.md §4) are decided by the one
rule the live service runs too, :mod:`spp_service.sim.fault_rule`:
``"direction-changed"``, ``"slow"`` (over twice the direct time),
``"deadline"`` (abandoned after five times the direct time; the next task
starts where the robot stands) and, for the potential-field planners,
``"stuck"`` (the step vanished for a while before arrival).

Planners (:class:`PlannerKind`): the strategy planner (eq. 12), the
per-robot potential field (each robot its own field, the same ordered update
as the strategy planner), and the paper's centralised potential field over
all robots' joints at once (:func:`spp_service.sim.potential_fields.central_step`):
one synchronous step in which every robot sees every other at its current
configuration only.

Start of the tasks (:class:`StartMode`): ``staggered`` (each robot waits its
own random delay before each task) or ``synchronous`` (test i starts for
every robot at the same tick, after all have finished test i-1 and one
common random delay): the robots then leave their tables together and cross.

After its last task a robot stays where that task ended, or with
``SimSpec.park`` goes to its rest posture (:func:`.workload.rest_posture`,
the arm upright over its base), planned as one more leg with its own planner
(not a task: no record; given up at the same deadline, when it stays where it
stands); it is done when the leg ends. The run ends when every robot is done.

An overlap is never a fault: it is a safety defect, counted apart by the audit.

The batch function :func:`run_batch` is pure: a frozen :class:`SimSpec` and
an integer seed in, a frozen :class:`BatchResult` out, bit-identical for the
same inputs on any machine with the same numpy, and picklable both ways so
that a process pool or a Dask cluster can run it (the EPF optimiser does).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.cell import Cell
from spp_service.model.geometry import (
    Box,
    Capsules,
    box_set,
    segment_box_distance,
    segment_distance,
)
from spp_service.model.robot import capsules, max_point_speed_m_per_rad
from spp_service.model.scene import DEFAULT_BACKEND, Scene
from spp_service.planner.params import TICK_S, default_step_params
from spp_service.planner.step import _COMPILED_BEHAVIOUR as COMPILED_BEHAVIOUR
from spp_service.planner.step import StepParams, StepResult
from spp_service.planner.subspace import Strategy
from spp_service.sim import (
    compiled_field,
    compiled_fields,
    compiled_loop,
    compiled_tick,
    potential_fields,
)
from spp_service.sim.audit import AuditReport, audit_trace
from spp_service.sim.fault_rule import (
    CAUSE_DEADLINE,
    CAUSE_DIRECTION,
    CAUSE_SLOW,
    CAUSE_STUCK,
    DEFAULT_RULE,
    FaultRule,
)
from spp_service.sim.leg import Leg, LegRunner
from spp_service.sim.potential_fields import (
    DEFAULT_PF,
    PotentialFieldParams,
    central_step,
    field_step,
)
from spp_service.sim.trace import Trace, TraceHeader, header_of_cell
from spp_service.sim.workload import (
    BALL_RADIUS_RAD,
    DELAY_MAX_S,
    BallScale,
    RobotWorkload,
    Workload,
    make_robot_workload,
    rest_posture,
)

Array = NDArray[np.float64]

__all__ = [
    "CAUSE_DEADLINE",
    "CAUSE_DIRECTION",
    "CAUSE_SLOW",
    "CAUSE_STUCK",
    "BatchResult",
    "PlannerKind",
    "RobotSpec",
    "SimSpec",
    "StartMode",
    "TaskRecord",
    "make_workload",
    "run_batch",
    "seed_workload",
    "trace_header",
]


class PlannerKind(StrEnum):
    """Which on-line planner the robots run."""

    STRATEGY = "strategy"
    POTENTIAL_FIELDS = "potential_fields"
    POTENTIAL_FIELDS_CENTRAL = "potential_fields_central"

    @property
    def is_field(self) -> bool:
        """Whether this is one of the potential-field baselines."""
        return self is not PlannerKind.STRATEGY


class StartMode(StrEnum):
    """When the robots start their tasks (module docstring)."""

    STAGGERED = "staggered"
    SYNCHRONOUS = "synchronous"


@dataclass(frozen=True)
class RobotSpec:
    """A moving robot of the run: its id in the cell and, for the strategy planner, its strategy."""

    robot_id: str
    strategy: Strategy | None = None


@dataclass(frozen=True)
class SimSpec:
    """Everything a simulation run depends on, apart from the seed.

    Attributes:
        cell: the work cell (robot geometry, placements, tables, spots).
        robots: the moving robots; each goes back and forth between the two
            side tables of its placement. Robots of the cell not listed are
            absent (Problem 2 runs r1 and r2 alone).
        planner: strategy planner (eq. 12) or one of the potential-field baselines.
        tasks_per_robot: tasks each robot performs, >= 1.
        step: Δ (rad) and h (m) of the on-line step (every planner keeps |Δq| <= Δ).
        pf: gains of the potential field (used when ``planner`` is a field).
        delay_max_s: longest random wait before a task, s, >= 0.
        ball_radius_rad: radius of the ball of task ends around a spot (rad,
            or a fraction of each joint's range, see ``ball_scale``).
        ball_scale: how ``ball_radius_rad`` reads (:mod:`.workload`).
        start: staggered or synchronous task starts (module docstring).
        tick_s: planning period, s.
        faults: the fault rule (shared with the live service).
        keep_trajectory: keep the (ticks, robots, 5) trajectory in the result.
        audit: run the continuous safety audit on the trajectory (overlaps and
            clearances; the tools' contacts with the tables are not counted).
        prune: leave far peers and boxes out of each tick's scene. The pruning
            is exact (it never changes a decision, see :class:`_Placed` and
            :func:`run_batch`); ``False`` exists to test that claim.
        park: a robot that has done its tasks goes to its rest posture
            (module docstring); ``False``: it stays at its last task end.
    """

    cell: Cell
    robots: tuple[RobotSpec, ...]
    planner: PlannerKind = PlannerKind.STRATEGY
    tasks_per_robot: int = 300
    step: StepParams = field(default_factory=default_step_params)
    pf: PotentialFieldParams = DEFAULT_PF
    delay_max_s: float = DELAY_MAX_S
    ball_radius_rad: float = BALL_RADIUS_RAD
    ball_scale: BallScale = "rad"
    start: StartMode = StartMode.STAGGERED
    tick_s: float = TICK_S
    faults: FaultRule = DEFAULT_RULE
    keep_trajectory: bool = False
    audit: bool = True
    prune: bool = True
    park: bool = False

    def __post_init__(self) -> None:
        ids = [r.robot_id for r in self.robots]
        if not ids:
            raise ConfigError("SimSpec.robots must not be empty")
        if len(set(ids)) != len(ids):
            raise ConfigError(f"SimSpec.robots: robot ids must be unique, got {ids}")
        known = {p.id for p in self.cell.robots}
        for rid in ids:
            if rid not in known:
                raise ConfigError(
                    f"SimSpec.robots: robot {rid!r} is not in cell {self.cell.name!r} "
                    f"({sorted(known)})"
                )
        if self.planner is PlannerKind.STRATEGY:
            missing = [r.robot_id for r in self.robots if r.strategy is None]
            if missing:
                raise ConfigError(
                    f"SimSpec.robots: strategy planner needs a strategy for {missing}"
                )
        if self.tasks_per_robot < 1:
            raise ConfigError(f"SimSpec.tasks_per_robot must be >= 1, got {self.tasks_per_robot}")
        if not self.tick_s > 0:
            raise ConfigError(f"SimSpec.tick_s must be > 0, got {self.tick_s}")


@dataclass(frozen=True)
class TaskRecord:
    """The outcome of one task of one robot.

    ``ticks``: from the first planning tick to arrival (or abandonment);
    ``direct_ticks``: the obstacle-free M-line time; ``time_ratio`` their
    quotient. ``went_around``: some tick took a go-around, a direction change
    or a hold (potential field: a hold, or a tick where the straight step
    to the goal came within h of a peer, as for the strategy planner);
    ``met``: went around, or came within h of a peer. ``min_clearance_m``:
    the smallest surface distance to any peer over the task's ticks
    (commanded configurations; inf without peers). ``within_h`` and
    ``within_2h``: that distance was at most h (2h), whatever the planner did.
    """

    robot_id: str
    index: int
    start_table: str
    end_table: str
    start_tick: int
    ticks: int
    direct_ticks: int
    success: bool
    causes: tuple[str, ...]
    went_around: bool
    met: bool
    min_clearance_m: float
    within_h: bool = False
    within_2h: bool = False

    @property
    def time_ratio(self) -> float:
        return self.ticks / self.direct_ticks


@dataclass(frozen=True)
class BatchResult:
    """The outcome of :func:`run_batch`: every task, the audit, optionally the trajectory."""

    seed: int
    robot_ids: tuple[str, ...]
    ticks: int
    tasks: tuple[TaskRecord, ...]
    audit: AuditReport | None
    trajectory: Array | None = field(default=None, compare=False, repr=False)

    def tasks_of(self, robot_id: str) -> tuple[TaskRecord, ...]:
        return tuple(t for t in self.tasks if t.robot_id == robot_id)


def trace_header(cell: Cell, robot_ids: tuple[str, ...], tick_s: float = TICK_S) -> TraceHeader:
    """The trace header (docs/design.md §10) for the listed robots of a cell."""
    return header_of_cell(cell, robot_ids, tick_s)


@dataclass(frozen=True)
class _Placed:
    """One robot's fixed part of every scene: geometry, base, yaw and the boxes that matter.

    ``valid_boxes`` can change ``Scene.valid`` (a table top above the working
    surface within the tool's reach) and are always in the scene;
    ``arm_boxes`` can change only ``Scene.clearance`` (through the upper arm
    and forearm) and are left out of a tick's scene when the arm is higher
    above them than ``h`` plus one step's motion (:meth:`scene`). Boxes
    beyond ``a1 + a2 + a3`` plus radius plus h of the base top never matter
    and are dropped. Every pruning is exact: it never changes a decision.
    """

    cell: Cell
    robot_id: str
    base_m: Array
    yaw_rad: float
    valid_boxes: tuple[Box, ...]
    arm_boxes: tuple[Box, ...]
    arm_box_tops_m: tuple[float, ...]
    table_top_z_m: float
    margin_m: float
    all_boxes: tuple[Box, ...] = ()
    # the scene of each choice of arm boxes, without obstacles: a tick puts its peers in
    _scenes: dict[tuple[bool, ...], Scene] = field(default_factory=dict, compare=False)

    @staticmethod
    def of(cell: Cell, robot_id: str, h_m: float, delta_rad: float, prune: bool = True) -> _Placed:
        pl = cell.placement(robot_id)
        p = cell.robot
        base = np.asarray(pl.base_m, dtype=np.float64)
        top_z = cell.table_top_z_m(robot_id)
        arm_radius = max(p.radii_m[1], p.radii_m[2])
        arm_reach = p.a1_m + p.a2_m + p.a3_m + arm_radius + h_m
        b_top = base + np.array([0.0, 0.0, p.d1_m])
        valid_boxes, arm_boxes = [], []
        for box in cell.boxes():
            level = np.array([base[0], base[1], float(box.center[2])])
            if not prune or (
                float(box.center[2] + box.size[2] / 2) > top_z
                and float(segment_box_distance(level, level, box)) <= p.reach_m + 1e-9
            ):
                valid_boxes.append(box)
            elif float(segment_box_distance(b_top, b_top, box)) <= arm_reach + 1e-9:
                arm_boxes.append(box)
        return _Placed(
            cell=cell,
            robot_id=robot_id,
            base_m=base,
            yaw_rad=float(pl.yaw_rad),
            valid_boxes=tuple(valid_boxes),
            arm_boxes=tuple(arm_boxes),
            arm_box_tops_m=tuple(float(b.center[2] + b.size[2] / 2) for b in arm_boxes),
            table_top_z_m=top_z,
            # a candidate moves any point by at most L·Δ; below h plus that a box may matter
            margin_m=h_m + max_point_speed_m_per_rad(p) * delta_rad + arm_radius,
            all_boxes=tuple(cell.boxes()),
        )

    def scene(self, obstacles: Capsules, caps: tuple[Array, Array] | None = None) -> Scene:
        """The scene with ``obstacles``; ``caps`` (the robot's capsules now) prunes far boxes."""
        return self.empty_scene(caps).with_obstacles(obstacles)

    def empty_scene(self, caps: tuple[Array, Array] | None = None) -> Scene:
        """The scene without obstacles, its far boxes pruned by ``caps`` (:meth:`scene`)."""
        near = (True,) * len(self.arm_boxes)
        if caps is not None and self.arm_boxes:
            # lowest point of the upper arm and forearm axes (capsules 1 and 2)
            starts, ends = caps
            low = float(min(starts[1, 2], starts[2, 2], ends[1, 2], ends[2, 2]))
            near = tuple(low - top <= self.margin_m for top in self.arm_box_tops_m)
        return self.empty_for(near)

    def empty_for(self, near: tuple[bool, ...]) -> Scene:
        """The scene without obstacles with the arm boxes ``near`` marks."""
        empty = self._scenes.get(near)
        if empty is None:
            boxes = self.valid_boxes + tuple(
                b for b, m in zip(self.arm_boxes, near, strict=True) if m
            )
            empty = Scene.in_cell(self.cell, self.robot_id, boxes=boxes)
            self._scenes[near] = empty
        return empty

    def capsules(self, q: Array) -> tuple[Array, Array]:
        """The robot's four capsule axes at q (5,): starts (4, 3), ends (4, 3) (compiled
        kinematics unless the scenes run on the numpy reference)."""
        if self._packed is None:
            return capsules(self.cell.robot, self.base_m, self.yaw_rad, q)
        starts, ends, _radii = compiled.robot_capsules(
            self._base_row, self._yaw_row, q.reshape(1, 1, -1), self._packed
        )
        return starts, ends

    @functools.cached_property
    def _packed(self) -> Array | None:
        """The robot for the compiled kinematics; None: the numpy reference's."""
        scene = Scene.in_cell(self.cell, self.robot_id)
        return scene.kernel_inputs()[0] if scene.compiled else None

    @functools.cached_property
    def _base_row(self) -> Array:
        return self.base_m.reshape(1, 3)

    @functools.cached_property
    def _yaw_row(self) -> Array:
        return np.array([self.yaw_rad])


_PLACED: dict[tuple[str, str, float, float, bool], _Placed] = {}
_PLACED_MAX = 64


def _placed(cell: Cell, robot_id: str, h_m: float, delta_rad: float, prune: bool = True) -> _Placed:
    """:meth:`_Placed.of`, kept for the next run in this process on a cell of the same content
    (an optimiser's batches and rows run the same cells again and again; a pool's worker gets
    each batch's cell as a new object). A _Placed is read only, its caches are the scenes'."""
    key = (cell.model_dump_json(), robot_id, float(h_m), float(delta_rad), bool(prune))
    found = _PLACED.get(key)
    if found is None:
        if len(_PLACED) >= _PLACED_MAX:
            _PLACED.clear()
        found = _PLACED[key] = _Placed.of(cell, robot_id, h_m, delta_rad, prune=prune)
    return found


_WORKLOADS: dict[tuple[object, ...], Workload] = {}
_WORKLOADS_MAX = 256


def _workload(spec: SimSpec, seed: int, work_ss: np.random.SeedSequence) -> Workload:
    """:func:`make_workload` from the seed's first stream, kept for the next run in this
    process of the same workload: the tasks and delays depend only on the cell, the moving
    robots, the task count and the workload's knobs, not on the planner or the strategies
    (an optimiser runs the same batches for every point it tries). Its arrays are read
    only."""
    key = (
        spec.cell.model_dump_json(),
        tuple(r.robot_id for r in spec.robots),
        spec.tasks_per_robot,
        spec.tick_s,
        spec.ball_radius_rad,
        spec.ball_scale,
        spec.delay_max_s,
        spec.step.h_m,
        spec.step.delta_rad,
        seed,
    )
    found = _WORKLOADS.get(key)
    if found is None:
        found = make_workload(spec, np.random.default_rng(work_ss))
        for w in found.robots:
            w.ends.setflags(write=False)
            w.delay_ticks.setflags(write=False)
        if len(_WORKLOADS) >= _WORKLOADS_MAX:
            _WORKLOADS.clear()
        _WORKLOADS[key] = found
    return found


def seed_workload(spec: SimSpec, seed: int) -> Workload:
    """The workload :func:`run_batch` ``(spec, seed)`` runs: :func:`make_workload` from the
    first of the two streams spawned from ``SeedSequence(seed)``, drawn once per process for
    a cell, robots, task count and workload knobs and shared (its arrays are read only:
    copy before changing one). Raises ConfigError as :func:`make_workload`."""
    work_ss, _order = np.random.SeedSequence(int(seed)).spawn(2)
    return _workload(spec, int(seed), work_ss)


def make_workload(spec: SimSpec, rng: np.random.Generator) -> Workload:
    """The tasks of every robot of ``spec`` from ``rng`` (robots drawn in ``spec.robots`` order).

    A robot's first end, where it stands when the run begins, is drawn at least h from
    the first ends of the robots drawn before it (two arms that start closer than the
    planner's margin, or inside each other, are no cell's starting state: robots sharing
    a table may otherwise draw such starts)."""
    cell = spec.cell
    radii = np.asarray(cell.robot.radii_m, dtype=np.float64)
    robots: list[RobotWorkload] = []
    started: list[tuple[Array, Array]] = []  # the capsules of the robots drawn so far, at start
    for r in spec.robots:
        pl = cell.placement(r.robot_id)
        tables = tuple(pl.tables[:2])
        spots = [cell.spot(r.robot_id, t) for t in tables]
        placed = _placed(cell, r.robot_id, spec.step.h_m, spec.step.delta_rad)
        scene = placed.scene(Capsules.empty())
        work = make_robot_workload(
            rng,
            r.robot_id,
            tables,
            spots,
            scene.valid,
            spec.tasks_per_robot,
            spec.tick_s,
            radius_rad=spec.ball_radius_rad,
            delay_max_s=spec.delay_max_s,
            ball_scale=spec.ball_scale,
            joint_range_rad=np.asarray(cell.robot.upper_rad) - np.asarray(cell.robot.lower_rad),
            start_valid=_clear_start(placed, scene.valid, started, radii, spec.step.h_m),
        )
        started.append(placed.capsules(work.ends[0]))
        robots.append(work)
    return Workload(robots=tuple(robots))


def _clear_start(
    placed: _Placed,
    valid: Callable[[Array], NDArray[np.bool_]],
    others: list[tuple[Array, Array]],
    radii: Array,
    h_m: float,
) -> Callable[[Array], NDArray[np.bool_]]:
    """``valid``, and at least ``h_m`` from every robot of ``others`` (capsules at their
    starts) for the robot ``placed`` at each configuration (k, 5)."""
    if not others:
        return valid

    def start_valid(q: Array) -> NDArray[np.bool_]:
        ok = valid(q).copy()
        for k in np.flatnonzero(ok):
            gaps = _pairwise_clearance([placed.capsules(q[k]), *others], radii)
            ok[k] = bool(gaps[0].min() >= h_m)
        return ok

    return start_valid


@dataclass
class _Robot:
    """Mutable state of one robot inside :func:`run_batch` (never leaves it)."""

    spec: RobotSpec
    work: RobotWorkload
    q: Array
    task: int = 0
    waiting: int = 0
    moving: bool = False
    done: bool = False
    leg: Leg | None = None  # the task under way (the shared leg runner's bookkeeping)
    min_clearance: float = math.inf
    arrived: bool = False  # reached the goal this tick; recorded once the tick's gaps are known
    at_barrier: bool = False  # synchronous start: finished, waiting for the others
    still_ticks: int = 0  # potential fields: consecutive ticks with a vanishing step
    stuck: bool = False
    parking: bool = False  # every task done, the leg to the rest posture next or under way
    rest: Array | None = None  # the rest posture (SimSpec.park)

    @property
    def goal(self) -> Array:
        """The goal of the task under way (or next), or the rest posture when parking."""
        if self.parking:
            assert self.rest is not None
            return self.rest
        goal: Array = self.work.ends[self.task + 1]
        return goal


def run_batch(spec: SimSpec, seed: int) -> BatchResult:
    """Run one continuous simulation: every robot does ``spec.tasks_per_robot`` tasks.

    Pure and deterministic: the workload and the per-tick decision order come
    from two streams spawned from ``numpy.random.SeedSequence(seed)``, so the
    same (spec, seed) always gives the same result, and two specs that differ
    only in planner or strategy face the same tasks and delays.

    Raises:
        ConfigError: for an invalid spec or a cell whose spots admit no valid task end.
        PlanningError: from the planner, e.g. a strategy degenerate for a task.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    work_ss, order_ss = np.random.SeedSequence(int(seed)).spawn(2)
    workload = _workload(spec, int(seed), work_ss)
    order_rng = np.random.default_rng(order_ss)
    cell = spec.cell
    ids = tuple(r.robot_id for r in spec.robots)
    radii = np.asarray(cell.robot.radii_m, dtype=np.float64)
    rest = rest_posture(cell.robot) if spec.park else None
    robots = [
        _Robot(spec=r, work=w, q=w.ends[0].copy(), waiting=int(w.delay_ticks[0]), rest=rest)
        for r, w in zip(spec.robots, workload.robots, strict=True)
    ]
    if spec.start is StartMode.SYNCHRONOUS:
        _release(robots)
    records: list[TaskRecord] = []
    trajectory: list[Array] = [np.stack([r.q for r in robots])]
    n = len(robots)
    placed = [_placed(cell, rid, spec.step.h_m, spec.step.delta_rad, spec.prune) for rid in ids]
    # A peer farther than this from a robot at the start of a tick cannot change its
    # decision: candidates move at most L·Δ, the peer's command at most L·Δ too, and the
    # planner compares with h (the potential field with its influence distance ρ0).
    influence = spec.step.h_m
    if spec.planner.is_field:
        influence = max(influence, spec.pf.rho0_m)
    reach = influence + 2.0 * max_point_speed_m_per_rad(cell.robot) * spec.step.delta_rad
    if not spec.prune:
        reach = math.inf
    caps_now = [placed[i].capsules(robots[i].q) for i in range(n)]
    gaps = _pairwise_clearance(caps_now, radii)
    if _fused(spec, placed, robots):
        run = _run_fused
        if (
            COMPILED_LOOP
            and spec.start is StartMode.STAGGERED
            and len({len(p.arm_boxes) for p in placed}) == 1
        ):
            run = _run_compiled
        k = run(spec, robots, placed, order_rng, reach, radii, caps_now, records, trajectory)
    else:
        k = _run_reference(
            spec, robots, placed, order_rng, reach, radii, caps_now, gaps, records, trajectory
        )
    traj = np.stack(trajectory)
    audit = None
    if spec.audit:  # overlaps and clearances; a row reports no tool contact (picking)
        trace = Trace(header=trace_header(cell, ids, spec.tick_s), q=traj)
        audit = audit_trace(trace, check_tool_contacts=False)
    return BatchResult(
        seed=int(seed),
        robot_ids=ids,
        ticks=k,
        tasks=tuple(records),
        audit=audit,
        trajectory=traj if spec.keep_trajectory else None,
    )


def _fused(spec: SimSpec, placed: list[_Placed], robots: list[_Robot]) -> bool:
    """Whether the tick runs through :mod:`.compiled_tick` (the strategy planner on
    compiled scenes, 5 joints); otherwise the reference tick of :func:`_run_reference`."""
    return (
        spec.planner is PlannerKind.STRATEGY
        and all(p.empty_scene().compiled for p in placed)
        and all(r.q.shape == (5,) for r in robots)
    )


def _run_reference(
    spec: SimSpec,
    robots: list[_Robot],
    placed: list[_Placed],
    order_rng: np.random.Generator,
    reach: float,
    radii: Array,
    caps_now: list[tuple[Array, Array]],
    gaps: Array,
    records: list[TaskRecord],
    trajectory: list[Array],
) -> int:
    """The tick loop in Python, every planner: returns the ticks run. The potential fields'
    ticks run compiled where they can (:func:`_run_fields_compiled`), the same bit for bit."""
    if _fields_compile(spec, placed, robots):
        return _run_fields_compiled(
            spec, robots, placed, order_rng, reach, radii, caps_now, records, trajectory
        )
    n = len(robots)
    synchronous = spec.start is StartMode.SYNCHRONOUS
    # The centralised field is one synchronous step: nobody sees another's command.
    central = spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL
    no_commands: list[tuple[Array, Array] | None] = [None] * n
    # the peers' radii as the obstacles of a tick stack them: each peer now and next
    tiled_radii = [np.tile(radii, k) for k in range(2 * n - 1)]
    k = 0
    while not all(r.done for r in robots):
        q_now = [r.q for r in robots]
        caps_next: list[tuple[Array, Array] | None] = [None] * n
        q_next: list[Array] = [q.copy() for q in q_now]
        if synchronous and all(r.done or r.at_barrier for r in robots):
            _release(robots)
        for i in order_rng.permutation(n):
            rob = robots[i]
            near = [j for j in range(n) if j != i and gaps[i, j] <= reach]
            seen = no_commands if central else caps_next
            decided = _decide(
                spec, rob, k, placed[i], i, near, caps_now, seen, tiled_radii, records
            )
            q_next[i] = decided
            moved = decided is not q_now[i] and bool((decided != q_now[i]).any())
            caps_next[i] = placed[i].capsules(decided) if moved else None
        for i, rob in enumerate(robots):
            rob.q = q_next[i]
        caps_now = [c if c is not None else caps_now[i] for i, c in enumerate(caps_next)]
        gaps = _pairwise_clearance(caps_now, radii)
        for i, rob in enumerate(robots):
            if rob.moving or rob.arrived:  # the diagonal is inf: the peers' minimum
                rob.min_clearance = min(rob.min_clearance, float(gaps[i].min()))
            if rob.arrived:
                _finish_task(spec, rob, k + 1, arrived=True, records=records)
        trajectory.append(np.array(q_next))
        k += 1
    return k


def _run_fused(
    spec: SimSpec,
    robots: list[_Robot],
    placed: list[_Placed],
    order_rng: np.random.Generator,
    reach: float,
    radii: Array,
    caps_now: list[tuple[Array, Array]],
    records: list[TaskRecord],
    trajectory: list[Array],
) -> int:
    """The strategy planner's tick loop with each decision one compiled call
    (:func:`.compiled_tick.decide`): the same order, obstacles, pruning and leg
    rule as :func:`_run_reference`, kept in arrays. Returns the ticks run."""
    n = len(robots)
    synchronous = spec.start is StartMode.SYNCHRONOUS
    # the capsule axes at q and at q_cmd (starts, ends); which robots moved, which are near
    caps = np.empty((4, n, *caps_now[0][0].shape))
    caps[0] = np.stack([c[0] for c in caps_now])  # as _pairwise_clearance stacks them
    caps[1] = np.stack([c[1] for c in caps_now])
    now_s, now_e, next_s, next_e = caps
    flags = np.zeros((2, n), dtype=np.bool_)
    has_next, near = flags
    gaps = _pairwise_clearance(caps_now, radii)
    fused = [_Fused(caps, flags, radii, i) for i in range(n)]
    peers_min = gaps.min(axis=1).tolist()  # the diagonal is inf: the peers' minimum
    k = 0
    while not all(r.done for r in robots):
        q_now = [r.q for r in robots]
        q_next: list[Array] = [q.copy() for q in q_now]
        if synchronous and all(r.done or r.at_barrier for r in robots):
            _release(robots)
        for i in order_rng.permutation(n).tolist():
            np.less_equal(gaps[i], reach, out=near)
            near[i] = False
            q_next[i] = _decide(spec, robots[i], k, placed[i], i, [], [], [], [], records, fused[i])
        moved = has_next.nonzero()[0].tolist()
        for i, rob in enumerate(robots):
            rob.q = q_next[i]
        if moved:
            for i in moved:
                now_s[i] = next_s[i]
                now_e[i] = next_e[i]
                fused[i].scene = None
            has_next[:] = False
            gaps = compiled.pairwise_clearance(now_s, now_e, radii)
            peers_min = gaps.min(axis=1).tolist()
        for i, rob in enumerate(robots):
            if rob.moving or rob.arrived:
                rob.min_clearance = min(rob.min_clearance, peers_min[i])
            if rob.arrived:
                _finish_task(spec, rob, k + 1, arrived=True, records=records)
        trajectory.append(np.array(q_next))
        k += 1
    return k


_ORDERS_AHEAD = 4096  # decision orders drawn at a time for the compiled tick loop
COMPILED_LOOP = True
"""Whether the strategy planner's ticks without a task's event run as one compiled call
(:mod:`.compiled_loop`); ``False``: every tick through :func:`_run_fused`'s Python loop."""


def _run_compiled(
    spec: SimSpec,
    robots: list[_Robot],
    placed: list[_Placed],
    order_rng: np.random.Generator,
    reach: float,
    radii: Array,
    caps_now: list[tuple[Array, Array]],
    records: list[TaskRecord],
    trajectory: list[Array],
) -> int:
    """:func:`_run_fused` with every tick in :func:`.compiled_loop.run_ticks`; the starts
    and expiries of tasks before a tick (:func:`_begin`) and the arrivals' records after
    it in Python with the very code of :func:`_run_fused`. Returns the ticks run (the
    trajectory is appended)."""
    n = len(robots)
    caps = np.empty((4, n, *caps_now[0][0].shape))
    caps[0] = np.stack([c[0] for c in caps_now])
    caps[1] = np.stack([c[1] for c in caps_now])
    flags = np.zeros((2, n), dtype=np.bool_)
    gaps = np.array(_pairwise_clearance(caps_now, radii))
    peers_min = gaps.min(axis=1)
    fused = [_Fused(caps, flags, radii, i) for i in range(n)]
    tables = _scene_tables(placed)
    robot_packed, sites, boxes, counts, tops, margins = tables
    q = np.stack([r.q for r in robots]).astype(np.float64)
    ints = np.zeros((4, n), dtype=np.int64)  # waiting, planned, direct, local direction
    waiting, planned, direct, local_dir = ints
    bools = np.zeros((8, n), dtype=np.bool_)
    moving, done, barrier, arrived, went_around, dir_changed, fault_dir, fault_slow = bools
    sub = np.zeros((n, 22))
    min_clear = np.full(n, math.inf)

    # The arrays hold every robot's state while the compiled loop runs; a robot's object is
    # brought up to date (to_objects) before Python reads it and written back after.
    everyone = list(range(n))

    def to_arrays(which: list[int]) -> None:
        for i in which:
            rob = robots[i]
            q[i] = rob.q
            waiting[i] = rob.waiting
            moving[i], done[i], barrier[i] = rob.moving, rob.done, rob.at_barrier
            arrived[i] = rob.arrived
            min_clear[i] = rob.min_clearance
            leg = rob.leg
            if leg is None:
                planned[i], direct[i], local_dir[i] = 0, 1, 1
                went_around[i] = dir_changed[i] = fault_dir[i] = fault_slow[i] = False
                continue
            planned[i], direct[i], local_dir[i] = leg.planned, leg.direct, leg.local_direction
            went_around[i], dir_changed[i] = leg.went_around, leg.direction_changed
            fault_dir[i] = CAUSE_DIRECTION in leg.faults
            fault_slow[i] = CAUSE_SLOW in leg.faults
            if leg.subspace is not None:
                sub[i] = leg.subspace.packed

    def to_objects(which: list[int]) -> None:
        for i in which:
            rob = robots[i]
            rob.q = q[i].copy()
            rob.waiting = int(waiting[i])
            rob.arrived = bool(arrived[i])
            rob.min_clearance = float(min_clear[i])
            fused[i].scene = None
            leg = rob.leg
            if leg is None:
                continue
            leg.planned, leg.local_direction = int(planned[i]), int(local_dir[i])
            leg.went_around, leg.direction_changed = bool(went_around[i]), bool(dir_changed[i])
            if fault_dir[i]:
                leg.faults.add(CAUSE_DIRECTION)
            if fault_slow[i]:
                leg.faults.add(CAUSE_SLOW)

    def draw() -> NDArray[np.int64]:
        # the same orders as permutation(n) called once a tick (and the generator then
        # where those calls would leave it)
        out: NDArray[np.int64] = order_rng.permuted(
            np.tile(np.arange(n, dtype=np.int64), (_ORDERS_AHEAD, 1)), axis=1
        )
        return out

    perms, p = draw(), 0
    traj = np.empty((max(64, 16 * n), n, q.shape[1]))
    traj[0] = trajectory[0]
    k = 0
    to_arrays(everyone)
    rule = spec.faults
    deadline = float(rule.deadline_factor)
    while True:
        code, k, p = compiled_loop.run_ticks(
            k, p, perms, traj, q, waiting, moving, done, barrier, arrived, planned, direct,
            went_around, dir_changed, local_dir, fault_dir, fault_slow, sub, min_clear,
            peers_min, gaps, caps, flags, radii, robot_packed, sites, boxes, counts, tops,
            margins, reach, spec.step.delta_rad, spec.step.h_m, float(rule.slow_factor),
            deadline,
        )  # fmt: skip
        if code == compiled_loop.DONE:
            break
        if code == compiled_loop.NO_ORDER:
            perms, p = draw(), 0
            continue
        if code == compiled_loop.FULL:
            traj = _grown(traj, k)
            continue
        if code == compiled_loop.ARRIVED:
            _record_arrivals(spec, robots, arrived, k, records, to_objects, to_arrays)
            continue
        # A tick with a task's start or expiry: what _decide does before its step, in the
        # tick's order (a robot's start and expiry read only its own state, which the
        # robots deciding before it this tick leave alone), then the tick runs compiled: a
        # leg just started is never given up (its deadline is at least one tick away).
        # Only the robots that start or give up a task: _begin leaves the others alone.
        due = ~(done | barrier) & np.where(moving, planned >= deadline * direct, waiting <= 0)
        acting = [i for i in perms[p].tolist() if due[i]]
        to_objects(acting)
        for i in acting:
            _begin(spec, robots[i], k, records)
        to_arrays(acting)
    trajectory[1:] = list(traj[1 : k + 1])
    return k


COMPILED_FIELD_LOOP = True
"""Whether the potential fields' ticks without a task's event run as one compiled call
(:func:`.compiled_fields.run_field_ticks`, where :func:`_fields_compile` allows);
``False``: every tick through :func:`_run_reference`'s Python loop."""


def _fields_compile(spec: SimSpec, placed: list[_Placed], robots: list[_Robot]) -> bool:
    """Whether :func:`_run_fields_compiled` runs the ticks: a field planner with staggered
    starts, every scene compiled with as many arm boxes, 5 joints, the field's step
    compiled (:func:`.potential_fields.step_compiles`) and the fault rule's own expiry."""
    return (
        COMPILED_FIELD_LOOP
        and spec.planner.is_field
        and spec.start is StartMode.STAGGERED
        and type(spec.faults).expired is FaultRule.expired
        and len({len(p.arm_boxes) for p in placed}) == 1
        and all(p.empty_scene().compiled for p in placed)
        and all(
            potential_fields.step_compiles(p.empty_scene(), r.q)
            for p, r in zip(placed, robots, strict=True)
        )
    )


def _run_fields_compiled(
    spec: SimSpec,
    robots: list[_Robot],
    placed: list[_Placed],
    order_rng: np.random.Generator,
    reach: float,
    radii: Array,
    caps_now: list[tuple[Array, Array]],
    records: list[TaskRecord],
    trajectory: list[Array],
) -> int:
    """:func:`_run_reference`'s loop for a field with every tick in
    :func:`.compiled_fields.run_field_ticks`; the starts and expiries of tasks before a
    tick (:func:`_begin`) and the arrivals' records after it in Python, as
    :func:`_run_compiled` does. Returns the ticks run (the trajectory is appended)."""
    n = len(robots)
    central = spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL
    caps = np.empty((4, n, *caps_now[0][0].shape))
    caps[0] = np.stack([c[0] for c in caps_now])
    caps[1] = np.stack([c[1] for c in caps_now])
    gaps = np.array(_pairwise_clearance(caps_now, radii))
    peers_min = gaps.min(axis=1)
    robot_packed, sites, boxes, counts, tops, margins = _scene_tables(placed)
    floors = np.zeros((*boxes.shape[:3], 7))
    m = tops.shape[1]
    for i, pl in enumerate(placed):
        for c in range(1 << m):
            scene = pl.empty_for(tuple(bool(c >> j & 1) for j in range(m)))
            floors[i, c, : counts[i, c]] = compiled_field.floor_boxes(scene.boxes)
    tables = box_set(placed[0].all_boxes if central else ()).packed
    scene0 = placed[0].empty_scene()
    kind = compiled_fields.CENTRAL if central else compiled_fields.PER_ROBOT
    field_inputs = potential_fields.compiled_inputs(scene0, spec.pf)
    q = np.stack([r.q for r in robots]).astype(np.float64)
    goals = np.zeros_like(q)
    ints = np.zeros((4, n), dtype=np.int64)  # waiting, planned, direct, still ticks
    waiting, planned, direct, still = ints
    bools = np.zeros((7, n), dtype=np.bool_)
    moving, done, barrier, arrived, went_around, stuck, has_next = bools
    min_clear = np.full(n, math.inf)
    everyone = list(range(n))

    def to_arrays(which: list[int]) -> None:
        for i in which:
            rob = robots[i]
            q[i] = rob.q
            waiting[i], still[i] = rob.waiting, rob.still_ticks
            moving[i], done[i], barrier[i] = rob.moving, rob.done, rob.at_barrier
            arrived[i], stuck[i] = rob.arrived, rob.stuck
            min_clear[i] = rob.min_clearance
            leg = rob.leg
            if rob.done:
                goals[i] = rob.q
            else:
                goals[i] = rob.goal
            if leg is None:
                planned[i], direct[i], went_around[i] = 0, 1, False
                continue
            planned[i], direct[i], went_around[i] = leg.planned, leg.direct, leg.went_around

    def to_objects(which: list[int]) -> None:
        for i in which:
            rob = robots[i]
            rob.q = q[i].copy()
            rob.waiting, rob.still_ticks = int(waiting[i]), int(still[i])
            rob.arrived, rob.stuck = bool(arrived[i]), bool(stuck[i])
            rob.min_clearance = float(min_clear[i])
            leg = rob.leg
            if leg is not None:
                leg.planned, leg.went_around = int(planned[i]), bool(went_around[i])

    def draw() -> NDArray[np.int64]:
        out: NDArray[np.int64] = order_rng.permuted(
            np.tile(np.arange(n, dtype=np.int64), (_ORDERS_AHEAD, 1)), axis=1
        )
        return out

    perms, p = draw(), 0
    traj = np.empty((max(64, 16 * n), n, q.shape[1]))
    traj[0] = trajectory[0]
    k = 0
    to_arrays(everyone)
    rule = spec.faults
    deadline = float(rule.deadline_factor)
    begun = False  # tick k's starts and expiries done: it runs even if all are done now
    while True:
        at = k
        code, k, p = compiled_fields.run_field_ticks(
            k, p, begun, perms, traj, q, goals, waiting, planned, direct, still, moving, done,
            barrier, arrived, went_around, stuck, has_next, min_clear, peers_min, gaps, caps,
            radii, robot_packed, sites, boxes, floors, counts, tops, margins, tables,
            *field_inputs, kind, reach, spec.step.delta_rad, spec.step.h_m, deadline,
            float(rule.stuck_step_rad), int(rule.stuck_ticks),
        )  # fmt: skip
        begun = begun and k == at
        if code == compiled_loop.DONE:
            break
        if code == compiled_loop.NO_ORDER:
            perms, p = draw(), 0
            continue
        if code == compiled_loop.FULL:
            traj = _grown(traj, k)
            continue
        if code == compiled_loop.ARRIVED:
            _record_arrivals(spec, robots, arrived, k, records, to_objects, to_arrays)
            continue
        # a tick with a task's start or expiry: _begin in the tick's order (_run_compiled),
        # then the tick runs compiled even if every robot is done after it (as in the
        # reference, where the tick of a last task's expiry still counts)
        begun = True
        due = ~(done | barrier) & np.where(moving, planned >= deadline * direct, waiting <= 0)
        acting = [i for i in perms[p].tolist() if due[i]]
        to_objects(acting)
        for i in acting:
            _begin(spec, robots[i], k, records)
        to_arrays(acting)
    trajectory[1:] = list(traj[1 : k + 1])
    return k


def _scene_tables(
    placed: list[_Placed],
) -> tuple[Array, Array, Array, NDArray[np.int64], Array, Array]:
    """Every robot's pruned scenes for :func:`.compiled_loop.run_ticks`: the packed robot,
    the sites (n, 8), the boxes of every choice of arm boxes (n, 2^m, rows, 9) with
    their counts (n, 2^m), the arm boxes' tops (n, m) and the pruning margins (n,)."""
    n = len(placed)
    m = max(len(p.arm_boxes) for p in placed)
    if any(len(p.arm_boxes) != m for p in placed):
        raise ValueError("compiled loop: every robot needs as many arm boxes")
    scenes = [
        [p.empty_for(tuple(bool(c >> j & 1) for j in range(m))) for c in range(1 << m)]
        for p in placed
    ]
    inputs = [[sc.kernel_inputs() for sc in row] for row in scenes]
    robot_packed = inputs[0][0][0]
    rows = max(1, max(ki[5].shape[0] for row in inputs for ki in row))
    boxes = np.zeros((n, 1 << m, rows, 9))
    counts = np.zeros((n, 1 << m), dtype=np.int64)
    sites = np.stack([inputs[i][0][1] for i in range(n)])
    for i, row in enumerate(inputs):
        for c, ki in enumerate(row):
            if not np.array_equal(ki[0], robot_packed) or not np.array_equal(ki[1], sites[i]):
                raise ValueError("compiled loop: the scenes differ in robot or site")
            counts[i, c] = ki[5].shape[0]
            boxes[i, c, : ki[5].shape[0]] = ki[5]
    tops = np.array([p.arm_box_tops_m for p in placed], dtype=np.float64).reshape(n, m)
    margins = np.array([p.margin_m for p in placed], dtype=np.float64)
    return robot_packed, sites, boxes, counts, tops, margins


@dataclass
class _Fused:
    """What robot ``i``'s fused decision reads and writes: the tick's capsule arrays and
    flags (:func:`.compiled_tick.decide`). ``scene`` caches the robot's pruned scene's
    kernel inputs while its capsules stay (reset when it moves)."""

    caps: Array
    flags: NDArray[np.bool_]
    radii: Array
    i: int
    scene: tuple[Array, ...] | None = None


def _pairwise_clearance(caps: list[tuple[Array, Array]], radii: Array) -> Array:
    """Surface distance (n, n) between every two robots' capsules (inf on the diagonal), m."""
    n = len(caps)
    starts = np.concatenate([c[0] for c in caps]).reshape(n, -1, 3)  # (n, 4, 3)
    ends = np.concatenate([c[1] for c in caps]).reshape(n, -1, 3)
    if DEFAULT_BACKEND == "numba":
        result: Array = compiled.pairwise_clearance(starts, ends, radii)
        return result
    d = segment_distance(
        starts[:, None, :, None, :],
        ends[:, None, :, None, :],
        starts[None, :, None, :, :],
        ends[None, :, None, :, :],
    )  # (n, n, 4, 4)
    surface = d - radii[:, None] - radii[None, :]
    out: Array = surface.reshape(n, n, -1).min(axis=-1)
    out[np.diag_indices(n)] = np.inf
    return out


def _obstacles(
    near: list[int],
    caps_now: list[tuple[Array, Array]],
    caps_next: list[tuple[Array, Array] | None],
    tiled_radii: Sequence[Array],
) -> Capsules:
    """The peers ``near`` at q and, where already decided and moving, at q_cmd.

    ``tiled_radii[k]``: the robot's capsule radii repeated k times. The capsules
    come from the kinematics, finite, and are taken as they are.
    """
    starts, ends = [], []
    for j in near:
        starts.append(caps_now[j][0])
        ends.append(caps_now[j][1])
        nxt = caps_next[j]
        if nxt is not None:
            starts.append(nxt[0])
            ends.append(nxt[1])
    if not starts:
        return Capsules.empty()
    return Capsules.of_kernel(
        np.concatenate(starts), np.concatenate(ends), tiled_radii[len(starts)]
    )


def _release(robots: list[_Robot]) -> None:
    """Synchronous start: every robot that is not done waits one common delay, then starts.

    All of them have finished the same number of tasks; the delay is the
    first robot's draw for that task (so the workload stays the staggered
    one's, common random numbers).
    """
    leader = robots[0]
    delay = int(leader.work.delay_ticks[min(leader.task, leader.work.tasks - 1)])
    for rob in robots:
        if not rob.done:
            rob.at_barrier = False
            rob.waiting = delay


def _runner(spec: SimSpec) -> LegRunner:
    return LegRunner(spec.step, spec.faults)


def _start_task(spec: SimSpec, rob: _Robot, k: int) -> None:
    goal = rob.goal
    rob.moving = True
    runner = _runner(spec)
    rob.leg = runner.start(rob.q, goal, k)
    rob.min_clearance = math.inf
    rob.still_ticks = 0
    rob.stuck = False
    if spec.planner is PlannerKind.STRATEGY:
        assert rob.spec.strategy is not None
        runner.anchor(rob.leg, rob.q, rob.spec.strategy)


def _finish_task(
    spec: SimSpec, rob: _Robot, end_tick: int, arrived: bool, records: list[TaskRecord]
) -> None:
    leg = rob.leg
    assert leg is not None
    if rob.parking:  # the leg to the rest posture: no task, no record
        rob.moving = rob.arrived = rob.parking = False
        rob.leg = None
        rob.done = True
        return
    ticks = end_tick - leg.start_tick
    causes = _runner(spec).causes(leg, ticks, arrived, stuck=rob.stuck)
    h = spec.step.h_m
    met = leg.went_around or rob.min_clearance <= h
    w = rob.work
    records.append(
        TaskRecord(
            robot_id=rob.spec.robot_id,
            index=rob.task,
            start_table=w.tables[rob.task],
            end_table=w.tables[rob.task + 1],
            start_tick=leg.start_tick,
            ticks=ticks,
            direct_ticks=leg.direct,
            success=not causes,
            causes=tuple(causes),
            went_around=leg.went_around,
            met=met,
            min_clearance_m=rob.min_clearance,
            within_h=rob.min_clearance <= h,
            within_2h=rob.min_clearance <= 2.0 * h,
        )
    )
    rob.moving = False
    rob.arrived = False
    rob.leg = None
    rob.task += 1
    if rob.task >= w.tasks:
        if spec.park:
            rob.parking = True
            rob.waiting = 0
        else:
            rob.done = True
    elif spec.start is StartMode.SYNCHRONOUS:
        rob.at_barrier = True
        rob.waiting = 0
    else:
        rob.waiting = int(w.delay_ticks[rob.task])


def _begin(spec: SimSpec, rob: _Robot, k: int, records: list[TaskRecord]) -> None:
    """What :func:`_decide` does at tick k before the robot's step: its next task's start
    after the delay, the expiry of the task under way (recorded) and the next one's start.
    A robot left waiting keeps its count: the tick decrements it."""
    if rob.done or rob.at_barrier:
        return
    if not rob.moving:
        if rob.waiting > 0:
            return
        _start_task(spec, rob, k)
    assert rob.leg is not None
    if _runner(spec).expired(rob.leg):
        _finish_task(spec, rob, k, arrived=False, records=records)
        if rob.done or rob.at_barrier or rob.waiting > 0:
            return
        _start_task(spec, rob, k)


def _decide(
    spec: SimSpec,
    rob: _Robot,
    k: int,
    place: _Placed,
    i: int,
    near: list[int],
    caps_now: list[tuple[Array, Array]],
    caps_next: list[tuple[Array, Array] | None],
    tiled_radii: Sequence[Array],
    records: list[TaskRecord],
    fused: _Fused | None = None,
) -> Array:
    """The robot's command for tick k+1 with the peers ``near`` as obstacles.

    Mutates the robot's state; a task abandoned at its deadline is recorded
    here, an arrival is flagged (``rob.arrived``) and recorded by the caller.
    With ``fused`` (the strategy planner) the peers and the step come from its
    arrays through one compiled call instead (:func:`_decide_fused`).
    """
    if rob.done or rob.at_barrier:
        return rob.q
    if not rob.moving:
        if rob.waiting > 0:
            rob.waiting -= 1
            return rob.q
        _start_task(spec, rob, k)
    # A task abandoned at its deadline (the one expiry rule): the next one starts here.
    runner = _runner(spec)
    assert rob.leg is not None
    if runner.expired(rob.leg):
        _finish_task(spec, rob, k, arrived=False, records=records)
        if rob.done or rob.at_barrier:
            return rob.q
        if rob.waiting > 0:
            rob.waiting -= 1
            return rob.q
        _start_task(spec, rob, k)
    leg = rob.leg
    assert leg is not None
    if fused is not None:
        return _decide_fused(spec, rob, leg, runner, place, fused)
    scene = place.scene(_obstacles(near, caps_now, caps_next, tiled_radii), caps_now[i])
    goal = rob.goal
    if spec.planner is PlannerKind.STRATEGY:
        res = runner.step(leg, rob.q, scene).result
        rob.arrived = res.arrived
        return np.asarray(res.q_next, dtype=np.float64)
    runner.count(leg)
    if spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL:
        fs = central_step(
            scene, rob.q, goal, spec.pf, spec.step.delta_rad, spec.step.h_m, place.all_boxes
        )
    else:
        fs = field_step(scene, rob.q, goal, spec.pf, spec.step.delta_rad, spec.step.h_m)
    if fs.held or fs.blocked:
        leg.went_around = True
    rob.arrived = fs.arrived
    # A field whose step vanishes before the goal is stuck in a local minimum.
    moved = fs.q_next - rob.q
    if not fs.arrived and math.sqrt(float(moved @ moved)) < spec.faults.stuck_step_rad:
        rob.still_ticks += 1
        rob.stuck = rob.stuck or rob.still_ticks >= spec.faults.stuck_ticks
    else:
        rob.still_ticks = 0
    return fs.q_next


def _decide_fused(
    spec: SimSpec, rob: _Robot, leg: Leg, runner: LegRunner, place: _Placed, f: _Fused
) -> Array:
    """The strategy step of :func:`_decide` as one compiled call; the leg's bookkeeping by
    the leg runner (:meth:`LegRunner.record`)."""
    if leg.subspace is None:
        raise RuntimeError("a strategy leg must be anchored before it plans")
    i = f.i
    if f.scene is None:
        f.scene = place.empty_scene((f.caps[0, i], f.caps[1, i])).kernel_inputs()
    robot, site, _s, _e, _r, boxes = f.scene
    code, clearance, direction, arrived, q_next = compiled_tick.decide(
        rob.q,
        leg.subspace.packed,
        leg.local_direction,
        spec.step.delta_rad,
        spec.step.h_m,
        robot,
        site,
        boxes,
        f.caps,
        f.flags,
        f.radii,
        i,
    )
    runner.record(leg, StepResult(q_next, COMPILED_BEHAVIOUR[code], clearance, direction, arrived))
    rob.arrived = arrived
    return q_next


def _grown(traj: Array, k: int) -> Array:
    """The compiled loops' trajectory buffer, twice as long, rows 0..k kept."""
    bigger = np.empty((2 * traj.shape[0], *traj.shape[1:]))
    bigger[: k + 1] = traj[: k + 1]
    return bigger


def _record_arrivals(
    spec: SimSpec,
    robots: list[_Robot],
    arrived: NDArray[np.bool_],
    k: int,
    records: list[TaskRecord],
    to_objects: Callable[[list[int]], None],
    to_arrays: Callable[[list[int]], None],
) -> None:
    """After a compiled tick in which robots arrived: their tasks recorded through the
    Python objects (``to_objects`` / ``to_arrays`` move the robots' state across)."""
    landed = np.flatnonzero(arrived).tolist()
    to_objects(landed)
    for i in landed:
        _finish_task(spec, robots[i], k, arrived=True, records=records)
    to_arrays(landed)


def warm_up() -> None:
    """Compile (or load from numba's cache) the simulator's own kernels: the strategy tick
    loop (:mod:`.compiled_loop`, :mod:`.compiled_tick`), the fields' motion test
    (:mod:`.compiled_field`), step and tick loop (:mod:`.compiled_fields`,
    :func:`.potential_fields.warm_up`) and the audit's, by one-task runs of the strategy planner
    (staggered and synchronous starts) and of both potential fields on the paper's
    three-robot cell (about a second on a warm cache; a cold one compiles for a minute
    or two of CPU)."""
    from spp_service.model.cell import load_cell
    from spp_service.planner.params import derive_step_params
    from spp_service.planner.subspace import STRATEGIES

    cell = load_cell("paper-1.1")
    strategies = (STRATEGIES["fold"], STRATEGIES["fold-r2"], STRATEGIES["fold-r2"])
    base = SimSpec(
        cell=cell,
        robots=tuple(RobotSpec(f"r{i + 1}", s) for i, s in enumerate(strategies)),
        tasks_per_robot=1,
        step=derive_step_params(cell.robot),
    )
    run_batch(base, 1)  # staggered starts: the compiled loop
    run_batch(replace(base, start=StartMode.SYNCHRONOUS), 1)  # each decision from Python
    for planner in (PlannerKind.POTENTIAL_FIELDS, PlannerKind.POTENTIAL_FIELDS_CENTRAL):
        fields = tuple(RobotSpec(r.robot_id) for r in base.robots)
        run_batch(SimSpec(cell=cell, robots=fields, planner=planner, tasks_per_robot=1), 1)
    potential_fields.warm_up()  # the fields' step as the free-space runs call it
