"""Workloads of Problems 2 and 3 (paper Sections 2.2.1 and 3.2, docs/design.md §3, §5).

Each robot goes back and forth between its two side tables (r1 L1/L2, r2
L2/L3, r3 L3/L1 in the paper's cell); the end of one task is the start of the
next. Task ends are drawn uniformly in a ball (joint space, all five joints)
around the robot's spot configuration on the table, redrawn where the
configuration is not valid (outside the joint limits or the tool below the
table top: the planner could never arrive there).

The ball's radius. The paper (Section 3.2) draws the ends "inside a sphere
in the configuration space ... with 0.1 radian of radius, so that the robot
gripper covers a circular area of 40 cm in diameter". In our model of the
arm the two statements disagree: a 0.1 rad ball moves the tool tip at most
5.7 cm from the spot (an 11 cm disc), and the robots then meet in only 3–9 %
of the tasks whatever the delays (docs/reproduction.md has the measurements).
A 0.35 rad ball gives the paper's 40 cm disc (tip up to 20 cm from the spot)
and robots meeting in 16–29 % of tasks, the range a prototype measured with
0–2 s delays (docs/design.md §3). The default is therefore 0.35 rad;
``--ball-rad 0.1`` runs the literal reading.

A third reading reconciles the two statements: "0.1" as a fraction of each
joint's range rather than radians (``ball_scale="range"``): the ball becomes
an ellipsoid with semi-axis ``0.1 (upper_j − lower_j)`` along joint j, 0.52
rad for the 300° waist, which sweeps the tool tip over about the paper's
40 cm at the spots' 0.45 m reach. docs/reproduction.md reports the tables
under all three readings. Before each task
the robot waits a random delay, uniform in ``[0, delay_max_s]`` and rounded
down to whole ticks; the paper asks for delays short enough that the robots
still meet often (Section 2.2.3), docs/design.md §3 measured 10–20 % of tasks met
with 0–2 s.

After its last task a robot either stays where that task ended (the
paper's tables: ``SimSpec.park`` off) or, as a real cell leaves a robot that
has done its work, goes to its rest posture (:func:`rest_posture`): the arm
upright over its base, out of every table and every peer's spot, so that a
robot that finished early does not stand on a shared table's spot that a
neighbour still has tasks at.

Everything comes from one ``numpy.random.Generator`` passed in; the draws do
not depend on the strategy or the planner, so two planners run on one seed
face exactly the same tasks (common random numbers, docs/design.md §5).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model.robot import RobotParams, convert_angles

Array = NDArray[np.float64]

BALL_RADIUS_RAD = 0.35
"""Radius of the ball of task ends around a spot, rad: the paper's 40 cm gripper area
(Section 3.2; see the module docstring for why not its 0.1 rad)."""

BallScale = Literal["rad", "range"]
"""How a ball radius reads: radians in joint space, or a fraction of each joint's range."""

DELAY_MAX_S = 2.0
"""Default longest random delay before a task (docs/design.md §3: 0–2 s)."""

_MAX_REDRAWS = 10_000

REST_POSTURE_RELATIVE_RAD = (0.0, math.pi / 2, 0.0, 0.0, 0.0)
"""The rest posture in relative angles: waist at the robot's yaw, upper arm, forearm and
tool straight up over the base (the tool tip 0.07 m from the waist axis in the shipped
geometry)."""


def rest_posture(robot: RobotParams) -> Array:
    """Where a robot that has done its tasks parks (5,), rad, in the robot's own convention.

    :data:`REST_POSTURE_RELATIVE_RAD` read in ``robot.angles`` and held within the joint
    limits (with absolute angles the forearm rises only to its upper limit, 60° by
    default: the wrist then stands 0.19 m from the waist axis). Every point of the arm
    stays within ``a1 + a3 + lt`` of the waist axis and above the shoulder, far from a
    peer's spot on a table.
    """
    q = convert_angles(np.array(REST_POSTURE_RELATIVE_RAD), "relative", robot.angles)
    out: Array = np.clip(q, np.asarray(robot.lower_rad), np.asarray(robot.upper_rad))
    return out


@dataclass(frozen=True)
class RobotWorkload:
    """One robot's chain of tasks.

    ``ends`` (tasks + 1, 5), radians: task n goes from ``ends[n]`` to
    ``ends[n + 1]``; ``tables[n]`` names the table of ``ends[n]``.
    ``delay_ticks`` (tasks,): ticks to wait before starting task n.
    """

    robot_id: str
    ends: Array
    tables: tuple[str, ...]
    delay_ticks: NDArray[np.int64]

    @property
    def tasks(self) -> int:
        return int(self.delay_ticks.shape[0])


@dataclass(frozen=True)
class Workload:
    """The tasks of every robot of one simulation run."""

    robots: tuple[RobotWorkload, ...]


def sample_ball(rng: np.random.Generator, center: Array, radius: float, n: int) -> Array:
    """``n`` points drawn uniformly in the Euclidean ball of ``radius`` around ``center`` (d,)."""
    d = center.shape[0]
    direction = rng.standard_normal((n, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    r = radius * rng.random(n) ** (1.0 / d)
    out: Array = center[None, :] + direction * r[:, None]
    return out


def draw_end(
    rng: np.random.Generator,
    spot: Array,
    valid: Callable[[Array], NDArray[np.bool_]],
    radius_rad: float,
    where: str,
    scale: Array | None = None,
) -> Array:
    """One valid task end uniformly in the ball around ``spot`` (rejection sampling).

    ``scale`` (d,) stretches the ball along each joint into an ellipsoid
    (semi-axes ``radius_rad * scale``); default: a ball.

    Raises ConfigError (naming ``where``) when no valid end turns up in
    10 000 draws, i.e. the spot itself sits at the edge of the valid set.
    """
    batch = 16
    for _ in range(_MAX_REDRAWS // batch):
        cand = sample_ball(rng, np.zeros_like(spot), radius_rad, batch)
        cand = spot[None, :] + (cand if scale is None else cand * scale[None, :])
        ok = valid(cand)
        if ok.any():
            first: Array = cand[int(np.argmax(ok))]
            return first
    raise ConfigError(
        f"{where}: no valid task end within {radius_rad} rad of the spot configuration "
        f"{np.round(spot, 4).tolist()} (tool below the table or joint limits)"
    )


def make_robot_workload(
    rng: np.random.Generator,
    robot_id: str,
    tables: Sequence[str],
    spots: Sequence[Array],
    valid: Callable[[Array], NDArray[np.bool_]],
    tasks: int,
    tick_s: float,
    radius_rad: float = BALL_RADIUS_RAD,
    delay_max_s: float = DELAY_MAX_S,
    ball_scale: BallScale = "rad",
    joint_range_rad: Array | None = None,
    start_valid: Callable[[Array], NDArray[np.bool_]] | None = None,
) -> RobotWorkload:
    """Back-and-forth tasks between ``tables[0]`` and ``tables[1]`` for one robot.

    ``spots[i]`` is the robot's spot configuration (5,) on ``tables[i]``;
    ``valid`` maps configurations (k, 5) to booleans; ``start_valid``, when
    given, replaces it for the first end (where the robot stands when the
    run begins: e.g. also clear of the peers' starts). The first task starts
    on ``tables[0]``. With ``ball_scale="range"`` the radius is a fraction of
    each joint's range ``joint_range_rad`` (5,), rad (module docstring).
    Raises ConfigError for a bad count, radius, delay or scale.
    """
    if tasks < 1:
        raise ConfigError(f"tasks must be >= 1, got {tasks}")
    if len(tables) != 2 or len(spots) != 2:
        raise ConfigError(f"robot {robot_id}: needs exactly two side tables, got {list(tables)}")
    if not radius_rad >= 0:
        raise ConfigError(f"radius_rad must be >= 0, got {radius_rad}")
    if not delay_max_s >= 0:
        raise ConfigError(f"delay_max_s must be >= 0, got {delay_max_s}")
    if not tick_s > 0:
        raise ConfigError(f"tick_s must be > 0, got {tick_s}")
    d = spots[0].shape[0]
    if ball_scale == "rad":
        scale = np.ones(d)
    elif ball_scale == "range":
        if joint_range_rad is None or np.shape(joint_range_rad) != (d,):
            raise ConfigError("ball_scale='range' needs joint_range_rad, one range per joint")
        scale = np.asarray(joint_range_rad, dtype=np.float64)
    else:
        raise ConfigError(f"ball_scale must be 'rad' or 'range', got {ball_scale!r}")
    ends = np.empty((tasks + 1, spots[0].shape[0]))
    names = []
    for n in range(tasks + 1):
        side = n % 2
        spot = np.asarray(spots[side], dtype=np.float64)
        where = f"robot {robot_id} table {tables[side]}"
        if n == 0 and start_valid is not None:
            ends[n] = draw_end(rng, spot, start_valid, radius_rad, where + " (start)", scale)
        else:
            ends[n] = draw_end(rng, spot, valid, radius_rad, where, scale)
        names.append(tables[side])
    delays = np.floor(rng.random(tasks) * delay_max_s / tick_s + 1e-9).astype(np.int64)
    return RobotWorkload(robot_id=robot_id, ends=ends, tables=tuple(names), delay_ticks=delays)
