"""Which motion problem a robot is solving, the way the EPF stage defines them (paper §2.2.1).

The off-line stage estimates strategies per motion problem (docs/design.md
§5); the live robot must therefore name the problem it is in, with the same
definitions, to look its strategy up (:func:`spp_service.planner.strategy_table.lookup`):

- **Problem 1** (``p1``): no other robot in the robot's way is moving; the
  peers in its way are stopped (the paper's breakdown case: "the third robot
  continues the degraded operation of the system working alone around two
  still obstacles").
- **Problem 2** (``p2``): one moving peer in its way ("two robots cross").
- **Problem 3** (``p3``): two (or more) moving peers in its way.

In a cell of N arms the same definitions hold with the peers a robot
*interacts* with (:func:`interacting_peers`): those that share a table with
it and those whose shuttle crosses its own without a shared table (their
direct spot-to-spot moves come within :data:`CROSS_MARGIN_M`; on
``line-6`` the robots facing each other across the aisle in the middle of
the rows). A robot of ``line-6`` in the middle of a row has three such
peers, so its Problem 3 has sub-cases of two and of three moving peers.

The sub-case (``case``) is the set of peers in the way, sorted and joined
by ``"+"`` (``"r2"``, ``"r2+r3"``), or ``"none"``. In a cell where every two
robots share one table (the paper's triangle) the peer names the shared
spot too: :attr:`MotionProblem.shared` lists, for every peer in the way,
the table it shares with this robot and whether that table is the start or
the goal of this task.

A peer is *in the way* when

- it is moving (in a task) and shares a table with this robot, or its
  shuttle crosses this robot's (:func:`interacting_peers`), or
- it comes within :data:`WAY_MARGIN_M` of this robot's straight path in joint
  space from where it is to its goal (its capsules at the peer's current and
  commanded configurations against ours at :data:`PATH_SAMPLES` points of
  that path).

This module is pure (numbers in, a frozen value out) and imports the robot
model only, so the live service and the off-line stage classify alike. The
off-line stage's Problem-1 runs (:mod:`spp_service.offline.strategy_epf`)
keep exactly the stopped-peer draws this classifier puts in the way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell
from spp_service.model.geometry import segment_distance
from spp_service.model.robot import capsules, max_point_speed_m_per_rad

__all__ = [
    "CROSS_MARGIN_M",
    "PATH_SAMPLES",
    "WAY_MARGIN_M",
    "MotionProblem",
    "PeerPose",
    "SharedSpot",
    "case_of",
    "classify",
    "crossing_peers",
    "in_the_way",
    "interacting_peers",
]

Array = NDArray[np.float64]

WAY_MARGIN_M = 0.25
"""A stopped peer closer than this (m, capsule surfaces) to the robot's straight path is in
its way: about 2.6 h of the paper cell's planner (h = 0.096 m), a detour's width."""

PATH_SAMPLES = 9
"""Points of the straight path (start and goal included) at which the margin is checked."""

CROSS_MARGIN_M = 0.25
"""Two robots without a shared table *cross* when their direct spot-to-spot moves come within
this (m, capsule surfaces) of each other: :data:`WAY_MARGIN_M`, so that a moving peer that
crosses is in the way by the same distance as a stopped one near the path."""

_SHUTTLE_STEP_RAD = 0.02
"""Sampling of a shuttle's straight joint move for :func:`crossing_peers` (rad, joint norm):
a crossing it can miss is closer than 0.02 rad times the arm's point-speed bound (0.96 m/rad),
2 cm, well inside the margin."""

ProblemName = Literal["p1", "p2", "p3"]


@dataclass(frozen=True)
class PeerPose:
    """What a robot knows of a peer: its configuration ``q`` and commanded ``q_cmd``
    (5,) rad, and whether it is in a task (``moving``)."""

    q: tuple[float, ...]
    q_cmd: tuple[float, ...]
    moving: bool


@dataclass(frozen=True)
class SharedSpot:
    """A table this robot shares with a peer in its way, and its role in this task."""

    peer: str
    table: str
    role: Literal["start", "goal", "other"]


@dataclass(frozen=True)
class MotionProblem:
    """The classification of one robot's task at one moment (module docstring).

    ``task`` is ``"L1->L2"``; ``case`` the sub-case key of the strategy table.
    """

    problem: ProblemName
    robot: str
    task: str
    case: str
    moving: tuple[str, ...]
    stopped: tuple[str, ...]
    shared: tuple[SharedSpot, ...]
    crossing: tuple[str, ...] = ()
    """Peers in the way that share no table but whose shuttle crosses this robot's."""


def case_of(peers: tuple[str, ...]) -> str:
    """The sub-case key of a set of peers in the way: sorted ids joined by ``+``, or ``none``."""
    return "+".join(sorted(peers)) if peers else "none"


def _shuttle(cell: Cell, robot_id: str, step_rad: float) -> tuple[Array, Array, Array]:
    """Capsules (k*4, 3) x2 and radii (k*4,) of ``robot_id`` along the straight joint move
    between the spots of its first two tables, every ``step_rad`` or finer."""
    place = cell.placement(robot_id)
    tables = place.tables
    qa = cell.spot(robot_id, tables[0])
    qb = cell.spot(robot_id, tables[1] if len(tables) > 1 else tables[0])
    k = max(2, math.ceil(float(np.linalg.norm(qb - qa)) / step_rad) + 1)
    starts, ends = _path_capsules(cell, robot_id, qa, qb, k)
    return starts, ends, np.tile(np.asarray(cell.robot.radii_m, dtype=np.float64), k)


def _shuttle_gap(cell: Cell, a: str, b: str, step_rad: float) -> float:
    """Smallest capsule-surface distance (m) of the two shuttles sampled every ``step_rad``."""
    sa, sb = _shuttle(cell, a, step_rad), _shuttle(cell, b, step_rad)
    d = segment_distance(sa[0][:, None], sa[1][:, None], sb[0][None], sb[1][None])
    return float((d - sa[2][:, None] - sb[2][None, :]).min())


_CROSSING: dict[tuple[int, float], tuple[Cell, dict[str, tuple[str, ...]]]] = {}
_CROSSING_KEPT = 8


def crossing_peers(cell: Cell, margin_m: float = CROSS_MARGIN_M) -> dict[str, tuple[str, ...]]:
    """For every robot, the peers *without* a shared table whose shuttle crosses its own.

    Two shuttles cross when the robots' straight joint moves between the
    spots of their two tables come within ``margin_m`` (capsule surfaces).
    Pairs whose bases are farther apart than twice the arm's reach plus the
    margin are never checked; the others first at samples 0.1 rad apart (a
    sampled distance below the margin crosses; one above the margin plus
    the distance the arms can move between samples, 0.1 rad times the
    point-speed bound, does not), and only in between every
    :data:`_SHUTTLE_STEP_RAD`. Computed once per cell (cached; nothing for
    the paper's triangle, where every pair shares a table). Symmetric;
    peers in cell order.
    """
    key = (id(cell), float(margin_m))
    hit = _CROSSING.get(key)
    if hit is not None and hit[0] is cell:
        return hit[1]
    result = _crossing(cell, margin_m)
    if len(_CROSSING) >= _CROSSING_KEPT:
        _CROSSING.clear()
    _CROSSING[key] = (cell, result)  # the cell is kept, so its id is not reused meanwhile
    return result


def _crossing(cell: Cell, margin_m: float) -> dict[str, tuple[str, ...]]:
    robot = cell.robot
    reach = robot.reach_m + robot.a1_m + max(robot.radii_m)
    coarse = 0.1
    slack = coarse * max_point_speed_m_per_rad(robot)
    ids = [p.id for p in cell.robots]
    out: dict[str, list[str]] = {r: [] for r in ids}
    for i, a in enumerate(ids):
        pa = cell.placement(a)
        for b in ids[i + 1 :]:
            pb = cell.placement(b)
            if set(pa.tables) & set(pb.tables):
                continue
            gap = math.hypot(pa.base_m[0] - pb.base_m[0], pa.base_m[1] - pb.base_m[1])
            if gap > 2.0 * reach + margin_m:
                continue
            d = _shuttle_gap(cell, a, b, coarse)
            if d >= margin_m + slack:
                continue
            if d >= margin_m:
                d = _shuttle_gap(cell, a, b, _SHUTTLE_STEP_RAD)
            if d < margin_m:
                out[a].append(b)
                out[b].append(a)
    order = {r: k for k, r in enumerate(ids)}
    return {r: tuple(sorted(v, key=order.__getitem__)) for r, v in out.items()}


def interacting_peers(cell: Cell) -> dict[str, tuple[str, ...]]:
    """For every robot, the peers it shares a table with or whose shuttle crosses its own
    (:func:`crossing_peers`), in cell order: the peers of its Problems 1–3 in the EPF stage
    (:mod:`spp_service.offline.strategy_epf`). On the paper's triangle: the two others."""
    crossing = crossing_peers(cell)
    out: dict[str, tuple[str, ...]] = {}
    for me in cell.robots:
        mine = set(me.tables)
        out[me.id] = tuple(
            p.id
            for p in cell.robots
            if p.id != me.id and (mine.intersection(p.tables) or p.id in crossing[me.id])
        )
    return out


def _path_capsules(
    cell: Cell, robot_id: str, q: Array, goal: Array, samples: int
) -> tuple[Array, Array]:
    place = cell.placement(robot_id)
    t = np.linspace(0.0, 1.0, samples)[:, None]
    path = q[None, :] + t * (goal - q)[None, :]
    starts, ends = capsules(cell.robot, np.asarray(place.base_m), place.yaw_rad, path)
    return starts.reshape(-1, 3), ends.reshape(-1, 3)


def in_the_way(
    cell: Cell,
    robot_id: str,
    q: ArrayLike,
    goal: ArrayLike,
    peer_id: str,
    peer_q: ArrayLike,
    margin_m: float = WAY_MARGIN_M,
    samples: int = PATH_SAMPLES,
) -> bool:
    """Whether peer ``peer_id`` at configurations ``peer_q`` (k, 5) comes within ``margin_m``
    of robot ``robot_id``'s straight joint-space path from ``q`` to ``goal`` (5,) rad."""
    a = np.asarray(q, dtype=np.float64)
    b = np.asarray(goal, dtype=np.float64)
    ours_s, ours_e = _path_capsules(cell, robot_id, a, b, samples)
    radii = np.asarray(cell.robot.radii_m, dtype=np.float64)
    our_r = np.tile(radii, samples)
    place = cell.placement(peer_id)
    pq = np.atleast_2d(np.asarray(peer_q, dtype=np.float64))
    ps, pe = capsules(cell.robot, np.asarray(place.base_m), place.yaw_rad, pq)
    ps, pe = ps.reshape(-1, 3), pe.reshape(-1, 3)
    peer_r = np.tile(radii, pq.shape[0])
    d = segment_distance(ours_s[:, None], ours_e[:, None], ps[None], pe[None])
    surface = d - our_r[:, None] - peer_r[None, :]
    return bool(surface.min() < margin_m)


def classify(
    cell: Cell,
    robot_id: str,
    start_table: str,
    end_table: str,
    q: ArrayLike,
    goal: ArrayLike,
    peers: Mapping[str, PeerPose],
    margin_m: float = WAY_MARGIN_M,
) -> MotionProblem:
    """The motion problem of robot ``robot_id`` going from ``start_table`` to ``end_table``.

    ``q`` is where it is, ``goal`` its task end (5,) rad; ``peers`` the other
    robots it knows of (a peer it has no state of is not in its way). Pure.
    ``start_table`` may be ``"*"`` before the robot has been at any table.

    Raises:
        ConfigError: a robot or table not in ``cell``.
    """
    me = cell.placement(robot_id)
    known_tables = {t.name for t in cell.tables}
    for name in (start_table, end_table):
        if name != "*" and name not in known_tables:
            raise ConfigError(f"classify: table {name!r} is not in cell {cell.name!r}")
    moving: list[str] = []
    stopped: list[str] = []
    shared: list[SharedSpot] = []
    crossing = crossing_peers(cell)[robot_id]
    crossed: list[str] = []
    for peer_id in sorted(peers):
        if peer_id == robot_id:
            continue
        pose = peers[peer_id]
        other = cell.placement(peer_id)
        common = [t for t in me.tables if t in other.tables]
        poses = np.array([pose.q, pose.q_cmd], dtype=np.float64)
        near = in_the_way(cell, robot_id, q, goal, peer_id, poses, margin_m)
        crosses = peer_id in crossing
        if not (near or (pose.moving and (common or crosses))):
            continue
        (moving if pose.moving else stopped).append(peer_id)
        if crosses:
            crossed.append(peer_id)
        for t in common:
            role: Literal["start", "goal", "other"] = (
                "start" if t == start_table else "goal" if t == end_table else "other"
            )
            shared.append(SharedSpot(peer=peer_id, table=t, role=role))
    problem: ProblemName = "p1" if not moving else "p2" if len(moving) == 1 else "p3"
    in_way = tuple(moving) if moving else tuple(stopped)
    return MotionProblem(
        problem=problem,
        robot=robot_id,
        task=f"{start_table}->{end_table}",
        case=case_of(in_way),
        moving=tuple(moving),
        stopped=tuple(stopped),
        shared=tuple(shared),
        crossing=tuple(crossed),
    )
