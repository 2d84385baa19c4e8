"""The potential-field baselines of the paper's Table III (Khatib 1986; docs/design.md §6).

Two fields. :func:`central_step` is the paper's: all robots are one
manipulator (15 joints for three arms) in one field (below, "The centralised
field"). :func:`field_step` is a per-robot variant, kept as a second row.

Per robot and tick, the joint-space step is the negative gradient of

    U(q) = ½ k_att |q − q_f|²  +  Σ_points Σ_obstacles ½ η (1/ρ − 1/ρ0)²   (ρ < ρ0)

the attractive well in joint space plus Khatib's FIRAS repulsion, evaluated at
seven points on the links (shoulder S, elbow E, wrist W, tool tip T and the
middle of each link), where ρ is the surface distance from the point's sphere
(radius of its link capsule) to an obstacle capsule's surface. The repulsive
force on a point, ``F = η (1/ρ − 1/ρ0) / ρ² · n`` (n the unit normal away from
the obstacle), is mapped to joints with the transposed Jacobian of that
point, obtained by forward differences of the forward kinematics.

The step is then held to the same limits as the strategy planner: at most Δ
(rad, Euclidean norm) per 0.2 s tick, joint limits enforced by clipping, and
tool tip and wrist kept above the working surface along the whole motion of
the tick, not only at its end (sampled with a margin that covers the motion
between samples). A step that would take them into a table slides along the
surface (its part into the surface projected out), then is halved; only if
no such step is clear does the robot hold for the tick, and the next tick
tries again from a new gradient. The tool may thus come down to the table it
picks from or places on, as the strategy planner's may. When the goal is
within Δ, and the motion onto it clear, the robot steps onto it (the
centralised field may come down to the goal's own height for it,
:func:`_onto_goal_clear`). The obstacles are exactly the strategy planner's:
peers at their current and commanded next configuration
(:class:`spp_service.model.scene.Scene`).

On a compiled scene each tick of either field is one compiled call with the same
arithmetic in the same order as the Python routines below, which stay the reference
(:mod:`spp_service.sim.compiled_fields`, :data:`COMPILED_FIELD_STEP`); the simulator runs
a field's ticks between a task's events as one compiled call too, and a free-space run
(:func:`free_ticks`) is one.

The per-robot field runs with the same ordered update as our planner, so that
comparison differs only in the planner. Tuning of the per-robot field: the gains
are swept by :func:`spp_service.sim.tables.pf_sweep` (``spp reproduce
table3 --pf-sweep``); :data:`DEFAULT_PF` is the best setting that sweep found
(docs/reproduction.md gives the sweep table and the command).

The centralised field. The paper ran potential fields on the three robots
"as a single manipulator with 15 degrees of freedom" (Section 3.2, its ref.
[14], Khatib). Its potential, over all joints ``Q = (q_r1, q_r2, q_r3)``::

    U(Q) = Σ_robots Σ_{p ∈ {E, W, T}} ½ k_op |x_p(q) − x_p(q_f)|²    (operational space)
         + Σ_robots ½ k_att (q5 − q5_f)²                             (roll: no position)
         + Σ_{capsule pairs of different robots} ½ η (1/ρ − 1/ρ0)²   (ρ < ρ0)
         + Σ_robots Σ_{upper arm, forearm} Σ_tables ½ η (1/ρ − 1/ρ0)²

Attraction pulls the elbow ``E``, the wrist ``W`` and the tool tip ``T`` to
their places at the task end (Khatib's operational points; below, "The
elbow"; ``well="wrist-tip"`` pulls W and T only, the hand's position and pitch);
repulsion acts between every pair of capsules of different robots, with ρ
their surface distance and the force applied at the closest points (the exact
gradient of the pair term), and between the upper arm and forearm and every
table (the tool must come down to a spot 5 cm above a table, inside any
useful ρ0, so it is exempt, as it is in :class:`Scene`'s clearance). One
synchronous step: the gradient over all 15 joints is taken at the current
configurations of all robots; each robot's 5-joint block is then bounded by
the same Δ as the strategy planner's step, with the same joint-limit clipping
and the same sliding along the tables as the per-robot field. The gradient
of U with respect to one robot's joints only involves that robot's terms,
so :func:`central_step` computes one robot's block of it; the simulation
calls it for every robot with all the others at their current
configurations (no commanded ones: the step is synchronous).

The elbow. A task's goal is a configuration ``q_f`` (the workload draws it in
joint space; arrival is judged in joint space), so the well's only minimum
should be ``q_f``. Wrist and tool tip do not fix it: the waist and the pitch
aside, ``W`` is reached by the upper arm and forearm with the elbow on either
side of the line from shoulder to wrist (elbow up, elbow down), and both
postures put ``W`` and ``T`` exactly on their places: the hand's well is zero
at the second one too. On a long waist travel the straight pull of the wrist
folds the arm until the wrist is near the waist axis, where the waist no
longer moves it (with relative angles every task the hand's well misses
stops so, folded against the shoulder's and the elbow's limits); the elbow
cannot come near the axis that way and keeps the waist turning. The elbow's
place tells the two postures apart: given the waist, ``E`` fixes
the shoulder, ``W`` then the elbow and ``T`` the pitch, so ``(E, W, T)`` at
their places is the goal configuration and nothing else (the roll, which
moves no point, has its joint-space term). Pulling ``E`` as well, with the
same gain, is that well; it holds for either joint convention (the points
are the arm's, whatever the joints measure). What it does not remove: the
mirror of a posture about the waist axis (the waist turned by π, the arm
leaning back over its shoulder) puts every point ``2 a1`` (0.14 m) off its
place, a local minimum of any well of points; where the joint limits let the
shoulder lean back that far (absolute angles), a task with a long waist
travel can stop there, the shoulder and the pitch at their limits.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.geometry import Box, box_set
from spp_service.model.robot import joint_points
from spp_service.model.scene import Scene
from spp_service.sim import compiled_field, compiled_fields

Array = NDArray[np.float64]

WELL_POINTS: dict[str, tuple[int, ...]] = {"wrist-tip": (4, 5), "elbow-wrist-tip": (3, 4, 5)}
"""The operational well's points by name, as indices into joint_points' b, B, S, E, W, T."""

_RHO_MIN_M = 1e-3  # ρ is clamped here: the FIRAS force is unbounded at contact
_JAC_EPS = 1e-6


@dataclass(frozen=True)
class PotentialFieldParams:
    """Gains of the potential field.

    Attributes:
        eta: repulsion gain η (rad·m² per tick: the force η(1/ρ−1/ρ0)/ρ² in
            1/m², through the Jacobian in m/rad, gives a joint step in rad).
        rho0_m: influence distance ρ0 (m); no repulsion beyond it.
        k_att: attractive gain per tick (dimensionless): the unclipped
            attractive step is ``k_att (q_f − q)`` (the centralised field
            uses it for the roll joint only).
        k_op: operational-space attractive gain of the centralised field,
            rad per m² per tick: the step is ``k_op J^T (x_f − x)`` summed
            over the well's points (``well``).
        attraction: the centralised field's well: ``"operational"`` (Khatib's,
            points of the arm pulled in space) or ``"joint"`` (the variant:
            ``½ k_att |q − q_f|²`` over all joints, as the per-robot field).
        well: which points the operational well pulls to their places at the
            goal (:data:`WELL_POINTS`): ``"wrist-tip"`` (wrist W and tool tip
            T, the hand) or ``"elbow-wrist-tip"`` (the elbow E as well, the
            same gain ``k_op``; module docstring, "The elbow"). No effect on
            the joint well or the per-robot field.
    """

    eta: float
    rho0_m: float
    k_att: float
    k_op: float = 1.0
    attraction: Literal["operational", "joint"] = "operational"
    well: Literal["wrist-tip", "elbow-wrist-tip"] = "wrist-tip"

    def __post_init__(self) -> None:
        if self.attraction not in ("operational", "joint"):
            raise ConfigError(
                f"potential field: attraction must be 'operational' or 'joint', "
                f"got {self.attraction!r}"
            )
        if self.well not in WELL_POINTS:
            raise ConfigError(
                f"potential field: well must be one of {', '.join(WELL_POINTS)}, got {self.well!r}"
            )
        for name in ("eta", "rho0_m", "k_att", "k_op"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(
                    f"potential field: {name} must be a positive number, got {value!r}"
                )


DEFAULT_PF = PotentialFieldParams(eta=1e-4, rho0_m=0.2, k_att=0.3)
"""Best setting of the 36-point sweep in docs/reproduction.md (``spp reproduce table3
--pf-sweep --sweep-tasks 60 --seed 1``: 179 of 180 robot tasks, no overlap)."""


DEFAULT_CENTRAL_PF = PotentialFieldParams(
    eta=1e-4, rho0_m=0.2, k_att=0.3, k_op=3.0, well="elbow-wrist-tip"
)
"""The centralised field's gains: the per-robot field's repulsion (η, ρ0) and an
operational-space gain that makes the attraction of a hand 0.1 m from its goal
about as strong as the per-robot field's joint-space well (a stiffness of about
0.5 m/rad per joint); not swept. Its well pulls elbow, wrist and tool tip (module
docstring, "The elbow")."""


@dataclass(frozen=True)
class FieldStep:
    """One potential-field step: next configuration, clearance there (m), arrived, held.

    ``blocked``: the straight step towards the goal (the strategy planner's
    "go to goal" candidate) would have come within h of an obstacle, i.e. the
    strategy planner would have had to go around here; measured the same way
    for both planners so that their ``met_fraction`` compare.
    """

    q_next: Array
    clearance_m: float
    arrived: bool
    held: bool
    blocked: bool = False


def _link_points(p: NDArray[np.float64]) -> Array:
    """Seven points on the links from joint points b,B,S,E,W,T (..., 6, 3) -> (..., 7, 3)."""
    s, e, w, t = p[..., 2, :], p[..., 3, :], p[..., 4, :], p[..., 5, :]
    out: Array = np.stack([s, 0.5 * (s + e), e, 0.5 * (e + w), w, 0.5 * (w + t), t], axis=-2)
    return out


@functools.lru_cache(maxsize=16)
def _point_radii(radii: tuple[float, float, float, float]) -> Array:
    """The radii (7,) of the seven link points' spheres (read-only, built once)."""
    _, r1, r2, r3 = radii
    out = np.array([r1, r1, max(r1, r2), r2, max(r2, r3), r3, r3])
    out.setflags(write=False)
    return out


def repulsive_step(scene: Scene, q: Array, params: PotentialFieldParams) -> tuple[Array, float]:
    """Joint-space repulsion J^T F summed over link points and obstacles, and the smallest ρ (m)
    (the numpy reference of :func:`spp_service.model.compiled.point_repulsion`, which a
    compiled scene uses).

    ``q`` is (5,). Returns the step (5,) in radians per tick (unclipped) and
    the smallest point-to-obstacle surface distance (inf without obstacles).
    """
    obs = scene.obstacles
    starts = np.asarray(obs.starts, dtype=np.float64)
    if starts.shape[0] == 0:
        return np.zeros_like(q), float("inf")
    ends = np.asarray(obs.ends, dtype=np.float64)
    radii = np.asarray(obs.radii, dtype=np.float64)
    n = q.shape[0]
    perturbed = np.repeat(q[None, :], n + 1, axis=0)
    perturbed[1:] += _JAC_EPS * np.eye(n)
    pts = _link_points(
        joint_points(scene.robot, scene.base_m, scene.yaw_rad, perturbed)
    )  # (n+1, 7, 3)
    p0 = pts[0]
    jac = (pts[1:] - p0[None]) / _JAC_EPS  # (n, 7, 3): d point / d q_j
    # Closest points on the obstacle axes.
    seg = ends - starts  # (m, 3)
    seg_len2 = np.einsum("mi,mi->m", seg, seg)
    rel = p0[:, None, :] - starts[None, :, :]  # (7, m, 3)
    t = np.einsum("pmi,mi->pm", rel, seg) / np.where(seg_len2 > 0, seg_len2, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = starts[None] + t[..., None] * seg[None]
    diff = p0[:, None, :] - closest
    dist = np.sqrt(np.einsum("pmi,pmi->pm", diff, diff))
    rho = dist - radii[None, :] - _point_radii(scene.robot.radii_m)[:, None]
    normal = diff / np.where(dist > 0, dist, 1.0)[..., None]
    rho_c = np.maximum(rho, _RHO_MIN_M)
    magnitude = np.where(
        rho < params.rho0_m, params.eta * (1.0 / rho_c - 1.0 / params.rho0_m) / rho_c**2, 0.0
    )
    force = np.einsum("pm,pmi->pi", magnitude, normal)  # (7, 3)
    step: Array = np.einsum("jpi,pi->j", jac, force)
    return step, float(rho.min())


def field_step(
    scene: Scene,
    q: Array,
    goal: Array,
    params: PotentialFieldParams,
    delta_rad: float,
    h_m: float = 0.0,
) -> FieldStep:
    """One tick of the potential-field planner for the robot of ``scene``.

    Args:
        scene: the robot and what it must keep clear of this tick.
        q: current configuration (5,), rad.
        goal: task end (5,), rad.
        params: the field's gains.
        delta_rad: the step limit Δ (rad, Euclidean norm in joint space), > 0.
        h_m: threshold for :attr:`FieldStep.blocked` (m); the field itself ignores it.

    Raises:
        ConfigError: on a non-positive ``delta_rad``.
    """
    if not delta_rad > 0:
        raise ConfigError(f"potential field: delta_rad must be > 0, got {delta_rad!r}")
    if step_compiles(scene, q):
        return _compiled_step(compiled_fields.PER_ROBOT, scene, q, goal, params, delta_rad, h_m)

    def gradient() -> Array:
        if scene.compiled:
            robot, site, obs_s, obs_e, obs_r, _ = scene.kernel_inputs()
            rep, _ = compiled.point_repulsion(
                np.ascontiguousarray(q, dtype=np.float64),
                robot,
                site,
                obs_s,
                obs_e,
                obs_r,
                _point_radii(scene.robot.radii_m),
                _field_constants(params),
            )
        else:
            rep, _ = repulsive_step(scene, q, params)
        out: Array = params.k_att * (goal - q) + rep
        return out

    return _bounded_step(scene, q, goal, gradient, delta_rad, h_m)


COMPILED_FIELD_STEP = True
"""Whether :func:`field_step` and :func:`central_step` run as one compiled call on a compiled
scene (:func:`spp_service.sim.compiled_fields.field_step`, the same arithmetic; only with
:data:`COMPILED_MOTION_TEST` and where the compiled dot products agree with numpy's,
:func:`~spp_service.sim.compiled_fields.dots_agree`). ``False``: the Python step below,
the reference."""


def step_compiles(scene: Scene, q: Array) -> bool:
    """Whether the step of ``scene`` from ``q`` runs compiled (:data:`COMPILED_FIELD_STEP`)."""
    return (
        COMPILED_FIELD_STEP
        and COMPILED_MOTION_TEST
        and scene.compiled
        and q.shape == (5,)
        and compiled_fields.dots_agree()
    )


_KernelArgs = tuple[
    Array, Array, Array, Array, Array, Array, Array, Array, Array, Array, bool, Array
]
#: The last scene's inputs of the compiled step (a free-space run steps in one scene): its
#: scene, gains and tables (compared by identity) and :func:`_kernel_args` of them.
_LAST_ARGS: list[tuple[Scene, PotentialFieldParams, tuple[Box, ...], _KernelArgs]] = []


def _kernel_args(
    scene: Scene, params: PotentialFieldParams, tables: tuple[Box, ...]
) -> _KernelArgs:
    """What :func:`compiled_fields.field_step` takes of the scene, the tables and the gains,
    between the goal and Δ; kept for the next call with the same objects."""
    if _LAST_ARGS:
        last_scene, last_params, last_tables, kept = _LAST_ARGS[0]
        if last_scene is scene and last_params is params and last_tables is tables:
            return kept
    robot, site, obs_s, obs_e, obs_r, boxes = scene.kernel_inputs()
    args: _KernelArgs = (
        robot,
        site,
        obs_s,
        obs_e,
        obs_r,
        boxes,
        compiled_field.floor_boxes(scene.boxes),
        box_set(tables).packed,
        *compiled_inputs(scene, params),
    )
    _LAST_ARGS[:] = [(scene, params, tables, args)]
    return args


def _compiled_step(
    kind: int,
    scene: Scene,
    q: Array,
    goal: Array,
    params: PotentialFieldParams,
    delta_rad: float,
    h_m: float,
    tables: tuple[Box, ...] = (),
) -> FieldStep:
    """The step of :func:`_bounded_step` with the gradient of ``kind`` as one compiled call."""
    q_next, clearance, arrived, held, blocked = compiled_fields.field_step(
        kind,
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(goal, dtype=np.float64),
        *_kernel_args(scene, params, tables),
        float(delta_rad),
        float(h_m),
    )
    return FieldStep(q_next, float(clearance), bool(arrived), bool(held), bool(blocked))


def free_ticks(
    scene: Scene,
    central: bool,
    q_from: Array,
    goal: Array,
    params: PotentialFieldParams,
    delta_rad: float,
    h_m: float,
    cap: int,
    stuck_step_rad: float,
    stuck_ticks: int,
    boxes: tuple[Box, ...] | None = None,
) -> tuple[bool, int, Array, bool] | None:
    """The field's ticks in ``scene`` from ``q_from`` to ``goal`` as one compiled call: what
    calling :func:`central_step` (``central``, its tables ``boxes``, default the scene's) or
    :func:`field_step` tick after tick gives, until arrival or ``cap`` ticks, as
    ``(arrived, ticks, q_end, stuck)`` (``stuck``: ``stuck_ticks`` consecutive steps
    shorter than ``stuck_step_rad``), bit for bit. None where the step does not run
    compiled (:func:`step_compiles`): the caller then calls the step itself. Raises
    ConfigError on a non-positive ``delta_rad``."""
    if not delta_rad > 0:
        raise ConfigError(f"potential field: delta_rad must be > 0, got {delta_rad!r}")
    if not step_compiles(scene, q_from):
        return None
    tables = tuple(scene.boxes if boxes is None else boxes) if central else ()
    arrived, ticks, q_end, stuck = compiled_fields.free_run(
        compiled_fields.CENTRAL if central else compiled_fields.PER_ROBOT,
        np.ascontiguousarray(q_from, dtype=np.float64),
        np.ascontiguousarray(goal, dtype=np.float64),
        *_kernel_args(scene, params, tables),
        float(delta_rad),
        float(h_m),
        int(cap),
        float(stuck_step_rad),
        int(stuck_ticks),
    )
    return bool(arrived), int(ticks), q_end, bool(stuck)


def compiled_inputs(scene: Scene, params: PotentialFieldParams) -> tuple[Array, Array, bool, Array]:
    """What :func:`compiled_fields.field_step` takes of the field beside the scene: the link
    points' radii, the gains (:func:`_field_constants`), whether the centralised field's
    well is operational, and the step's rules."""
    return (
        _point_radii(scene.robot.radii_m),
        _field_constants(params),
        params.attraction == "operational",
        _rules(),
    )


@functools.cache
def _rules() -> Array:
    """The step's rules as :func:`compiled_fields.field_step` takes them."""
    return compiled_fields.pack_rules(
        _SAMPLES, _SURFACE_MARGIN_M, _HALVINGS, _SLIDE_ROUNDS, _JAC_EPS, _CURVATURE_M_PER_RAD2
    )


def _bounded_step(
    scene: Scene,
    q: Array,
    goal: Array,
    gradient: Callable[[], Array],
    delta_rad: float,
    h_m: float,
    down_to_goal: bool = False,
) -> FieldStep:
    """The step of a field: onto the goal when within Δ, else ``gradient()`` bounded by Δ.

    ``down_to_goal``: the step onto the goal may also take tool tip and wrist down to
    where the goal puts them (:func:`_onto_goal_clear`; the centralised field's rule).

    Joint limits by clipping. A step whose motion would take the tool tip or
    the wrist below the working surface, at the tick or between ticks
    (:func:`_motion_clear`), is not refused outright: it slides along the
    surface (:func:`_slide`), and if that is still not clear it is halved
    (up to :data:`_HALVINGS` times); only then does the robot hold for this
    tick. ``blocked`` as in :class:`FieldStep`.
    """
    to_goal = goal - q
    dist = math.sqrt(float(to_goal @ to_goal))  # np.linalg.norm's own sum, without its checks
    if dist <= delta_rad:
        if _motion_clear(scene, q, goal) or (down_to_goal and _onto_goal_clear(scene, q, goal)):
            clearance, _valid = scene.evaluate(goal[None])
            return FieldStep(goal.copy(), float(clearance[0]), True, False, clearance[0] <= h_m)
        straight = goal
    else:
        straight = q + to_goal * (delta_rad / dist)
    step = gradient()
    norm = math.sqrt(float(step @ step))
    if norm > delta_rad:
        step *= delta_rad / norm
    q_next = _admissible(scene, q, step)
    clearance, _valid = scene.evaluate(np.array([q_next, straight]))
    blocked = bool(clearance[1] <= h_m)
    held = q_next is q
    return FieldStep(q_next.copy() if held else q_next, float(clearance[0]), False, held, blocked)


_HALVINGS = 4
"""How often a step that is not clear even after sliding is halved before the robot holds."""

_SAMPLES = 8
"""Points checked along a step's joint-linear motion (the end and 7 between)."""

_SURFACE_MARGIN_M = 5e-5
"""Height above the working surface that tool tip and wrist keep at the sampled points of a
step. Between two samples 1/8 of a step (at most Δ/8) apart a point of the arm leaves
their chord by at most κ s²/8 with κ ≤ 5 m/rad² (the lever arms summed, |dq|₁ ≤ √5|dq|):
2.4e-5 m at Δ = 0.05 rad, less than this margin, so the motion between ticks never
dips into a table."""

_SLIDE_ROUNDS = 3


def _points(scene: Scene, q: Array) -> Array:
    """Joint points (k, 6, 3) of configurations q (k, 5): compiled or numpy kinematics."""
    if scene.compiled:
        robot, site = scene.kernel_inputs()[:2]
        out: Array = compiled.fk_points(np.ascontiguousarray(q), site[0:3], site[3], robot)
        return out
    return joint_points(scene.robot, scene.base_m, scene.yaw_rad, q)


def _floor(scene: Scene, pts: Array) -> Array:
    """Height (...) of the working surface under the points (..., 3): the cell's surface, or
    the top of a raised table whose footprint holds the point (what ``Scene.valid`` uses)."""
    floor = np.full(pts.shape[:-1], scene.table_top_z_m)
    if scene.boxes:
        floor = np.maximum(floor, box_set(scene.boxes).top_below(pts))
    return floor


COMPILED_MOTION_TEST = True
"""Whether :func:`_motion_clear` runs compiled on a compiled scene (``False``: the numpy
reference everywhere, for the tests and ``benchmarks/bench_reproduce.py``)."""


@functools.lru_cache(maxsize=16)
def _limits(lower: tuple[float, ...], upper: tuple[float, ...]) -> tuple[Array, Array]:
    """The joint limits as arrays (rad), made once per robot."""
    return np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)


def _motion_clear(scene: Scene, q: Array, q_next: Array) -> bool:
    """Whether the joint-linear motion q -> q_next keeps within the joint limits and keeps
    tool tip and wrist at least :data:`_SURFACE_MARGIN_M` above the working surface at
    :data:`_SAMPLES` points along it (which bounds the whole motion, see the margin); a
    point that starts within the margin of the surface must not sink below its start.
    On a compiled scene the test is one compiled call with the same arithmetic
    (:func:`spp_service.sim.compiled_field.motion_clear`)."""
    p = scene.robot
    if scene.compiled and COMPILED_MOTION_TEST:
        robot, site = scene.kernel_inputs()[:2]
        lower, upper = _limits(p.lower_rad, p.upper_rad)
        return bool(
            compiled_field.motion_clear(
                q,
                q_next,
                lower,
                upper,
                robot,
                site,
                float(scene.table_top_z_m),
                compiled_field.floor_boxes(scene.boxes),
                _SAMPLES,
                _SURFACE_MARGIN_M,
            )
        )
    return _motion_clear_numpy(scene, q, q_next)


def _motion_clear_numpy(scene: Scene, q: Array, q_next: Array) -> bool:
    """:func:`_motion_clear` in numpy: the reference the compiled test is held to."""
    p = scene.robot
    if not (bool((q_next >= p.lower_rad).all()) and bool((q_next <= p.upper_rad).all())):
        return False
    t = np.arange(0, _SAMPLES + 1, dtype=np.float64)[:, None] / _SAMPLES
    path = q[None, :] + t * (q_next - q)[None, :]
    tip_wrist = _points(scene, path)[:, [5, 4], :]  # (samples + 1, 2, 3), q first
    floor = _floor(scene, tip_wrist)
    # a point that starts closer to the surface than the margin must not go lower
    start_gap = np.maximum(tip_wrist[0, :, 2] - floor[0], 0.0)
    need = floor[1:] + np.minimum(_SURFACE_MARGIN_M, start_gap)[None, :]
    return bool((tip_wrist[1:, :, 2] >= need).all())


_CURVATURE_M_PER_RAD2 = 5.0
"""κ of :data:`_SURFACE_MARGIN_M`: how far (m) a point of the arm can leave the chord of a
joint-linear motion, per rad² of its length squared, over 8."""


def _onto_goal_clear(scene: Scene, q: Array, goal: Array) -> bool:
    """Whether the last step q -> goal (within Δ) is clear when tool tip and wrist may come
    down to the goal's own height above the surface.

    A task's goal may put the tool tip within :data:`_SURFACE_MARGIN_M` of the table it
    picks from (the workload's spots are on the tables). :func:`_motion_clear` keeps every
    point that starts above the margin above it, so such a goal could never be stepped
    onto: the field would hover over it for ever. Here each point must stay above the
    least of the margin, its start's height and its height at the goal, but never below
    the sag of this step between two samples (``κ (|goal − q| / 8)² / 8``), so the motion
    still never dips into a table. Joint limits as :func:`_motion_clear`. numpy only: it
    runs only when the ordinary test refused the step onto the goal.
    """
    p = scene.robot
    if not (bool((goal >= p.lower_rad).all()) and bool((goal <= p.upper_rad).all())):
        return False
    t = np.arange(0, _SAMPLES + 1, dtype=np.float64)[:, None] / _SAMPLES
    path = q[None, :] + t * (goal - q)[None, :]
    tip_wrist = joint_points(p, scene.base_m, scene.yaw_rad, path)[:, [5, 4], :]
    gap = tip_wrist[:, :, 2] - _floor(scene, tip_wrist)  # (samples + 1, 2), q first
    move = goal - q
    sag = _CURVATURE_M_PER_RAD2 * (float(move @ move) / _SAMPLES**2) / 8.0
    need = np.minimum(
        np.minimum(_SURFACE_MARGIN_M, np.maximum(gap[0], 0.0)), np.maximum(gap[-1], sag)
    )
    return bool((gap[1:] >= need[None, :]).all())


def _slide(scene: Scene, q: Array, step: Array) -> Array:
    """``step`` with the parts that push tool tip or wrist into the surface taken out.

    Linearised at q: for a point at height z over a surface at f with
    dz/dq = g, the step must satisfy g·s >= f + margin − z; the step is
    projected onto those half-spaces (alternating projections) — the motion
    slides along the surface and lifts a point that sits on it.
    """
    n = q.shape[0]
    configs = np.repeat(q[None, :], n + 1, axis=0)
    configs[1:] += _JAC_EPS * np.eye(n)
    tip_wrist = _points(scene, configs)[:, [5, 4], :]  # (n+1, 2, 3)
    z0 = tip_wrist[0, :, 2]
    grads = (tip_wrist[1:, :, 2] - z0[None, :]) / _JAC_EPS  # (n, 2)
    # a target a little above the margin, so that the sag of the motion stays clear
    need = _floor(scene, tip_wrist[0]) + 2.0 * _SURFACE_MARGIN_M - z0
    s = step.copy()
    for _ in range(_SLIDE_ROUNDS):
        for c in range(2):
            g = grads[:, c]
            gg = float(g @ g)
            short = need[c] - float(g @ s)
            if short > 0 and gg > 0:
                s += (short / gg) * g
    return s


def _admissible(scene: Scene, q: Array, step: Array) -> Array:
    """The configuration the field moves to with ``step`` (module docstring of
    :func:`_bounded_step`); ``q`` itself (the same object) when it holds."""
    p = scene.robot
    norm = math.sqrt(float(step @ step))
    q_next = np.minimum(np.maximum(q + step, p.lower_rad), p.upper_rad)  # np.clip, bit for bit
    if _motion_clear(scene, q, q_next):
        return q_next
    slid = _slide(scene, q, step)
    slid_norm = math.sqrt(float(slid @ slid))
    if slid_norm > norm > 0:  # sliding never makes the step longer than the field asked
        slid *= norm / slid_norm
    for k in range(_HALVINGS + 1):
        cand = np.minimum(np.maximum(q + slid * 0.5**k, p.lower_rad), p.upper_rad)
        if _motion_clear(scene, q, cand):
            return cand
    return q


# Capsules of the arm as (start, end) indices into joint_points' b, B, S, E, W, T.
_MOVING_CAPSULES = ((2, 3), (3, 4), (4, 5))  # upper arm, forearm, tool (the base never moves)
_TABLE_CAPSULES = (0, 1)  # of _MOVING_CAPSULES: upper arm and forearm feel the tables
_TABLE_SKIP_MARGIN_M = 1e-3  # far above the motion of a Jacobian perturbation (~1e-6 m)


def _closest_parameters(p0: Array, p1: Array, q0: Array, q1: Array) -> tuple[Array, Array]:
    """Parameters ``(s, t)`` in [0, 1] of the closest points of segments p0-p1 and q0-q1.

    Broadcasts over leading dimensions (..., 3). Ericson, Real-Time Collision
    Detection, 5.1.9, with the degenerate (point) cases folded in.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    denom = a * e - b * b
    point_a = a <= 1e-12
    point_b = e <= 1e-12
    safe_a = np.where(point_a, 1.0, a)
    safe_e = np.where(point_b, 1.0, e)
    general = denom > 1e-12
    s_gen = np.where(general, np.clip((b * f - c * e) / np.where(general, denom, 1.0), 0, 1), 0.0)
    t_gen = (b * s_gen + f) / safe_e
    # t outside [0, 1]: clamp it and take the closest s for the clamped t
    s_gen = np.where(
        t_gen < 0.0,
        np.clip(-c / safe_a, 0, 1),
        np.where(t_gen > 1.0, np.clip((b - c) / safe_a, 0, 1), s_gen),
    )
    t_gen = np.clip(t_gen, 0.0, 1.0)
    s = np.where(point_a, 0.0, np.where(point_b, np.clip(-c / safe_a, 0, 1), s_gen))
    t = np.where(
        point_a, np.where(point_b, 0.0, np.clip(f / safe_e, 0, 1)), np.where(point_b, 0.0, t_gen)
    )
    return s, t


def _firas(rho: Array, params: PotentialFieldParams) -> tuple[Array, Array]:
    """Khatib's FIRAS potential ½η(1/ρ−1/ρ0)² and its force magnitude −dU/dρ, for ρ < ρ0."""
    rho_c = np.maximum(rho, _RHO_MIN_M)
    inside = rho < params.rho0_m
    gap = 1.0 / rho_c - 1.0 / params.rho0_m
    potential = np.where(inside, 0.5 * params.eta * gap**2, 0.0)
    force = np.where(inside, params.eta * gap / rho_c**2, 0.0)
    return potential, force


def central_step(
    scene: Scene,
    q: Array,
    goal: Array,
    params: PotentialFieldParams,
    delta_rad: float,
    h_m: float = 0.0,
    boxes: tuple[Box, ...] | None = None,
) -> FieldStep:
    """One robot's block of one synchronous step of the centralised field (module docstring).

    Args:
        scene: the robot; its obstacle capsules are the other robots at their
            current configurations (the step is synchronous).
        q: current configuration (5,), rad.
        goal: task end (5,), rad.
        params: the field's gains (``k_op`` operational, ``k_att`` roll, η, ρ0).
        delta_rad: the step limit Δ of this robot's block (rad, Euclidean norm), > 0.
        h_m: threshold for :attr:`FieldStep.blocked` (m).
        boxes: the tables that repel the arm (default: the scene's boxes).

    Raises:
        ConfigError: on a non-positive ``delta_rad``.
    """
    if not delta_rad > 0:
        raise ConfigError(f"potential field: delta_rad must be > 0, got {delta_rad!r}")
    tables = scene.boxes if boxes is None else boxes
    if step_compiles(scene, q):
        return _compiled_step(
            compiled_fields.CENTRAL, scene, q, goal, params, delta_rad, h_m, tuple(tables)
        )

    def gradient() -> Array:
        if scene.compiled:
            robot, site, obs_s, obs_e, obs_r, _ = scene.kernel_inputs()
            grad: Array = compiled.central_gradient(
                np.ascontiguousarray(q, dtype=np.float64),
                np.ascontiguousarray(goal, dtype=np.float64),
                robot,
                site,
                obs_s,
                obs_e,
                obs_r,
                box_set(tuple(tables)).packed,
                _field_constants(params),
                params.attraction == "operational",
            )
            return -grad
        return -_central_gradient(scene, q, goal, params, tables)

    return _bounded_step(scene, q, goal, gradient, delta_rad, h_m, down_to_goal=True)


@functools.lru_cache(maxsize=16)
def _field_constants(params: PotentialFieldParams) -> Array:
    """The field's constants as :func:`compiled.central_gradient` takes them (the last: the
    elbow's gain in the operational well, 0 without the elbow)."""
    constants = np.array(
        [
            params.eta,
            params.rho0_m,
            params.k_att,
            params.k_op,
            _JAC_EPS,
            _RHO_MIN_M,
            _TABLE_SKIP_MARGIN_M,
            params.k_op if 3 in WELL_POINTS[params.well] else 0.0,
        ]
    )
    constants.setflags(write=False)
    return constants


def _central_gradient(
    scene: Scene, q: Array, goal: Array, params: PotentialFieldParams, tables: tuple[Box, ...]
) -> Array:
    """dU/dq (5,) of one robot's terms of the centralised potential (the numpy reference of
    :func:`spp_service.model.compiled.central_gradient`, which a compiled scene uses)."""
    n = q.shape[0]
    configs = np.repeat(q[None, :], n + 2, axis=0)
    configs[1 : n + 1] += _JAC_EPS * np.eye(n)
    configs[n + 1] = goal
    pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, configs)  # (n+2, 6, 3)
    p0, goal_pts = pts[0], pts[n + 1]
    jac = (pts[1 : n + 1] - p0[None]) / _JAC_EPS  # (n, 6, 3): d point / d q_j
    grad = np.zeros(n)
    if params.attraction == "joint":
        grad += params.k_att * (q - goal)
    else:
        # Attraction: the well's points (wrist and tool tip, and the elbow with the
        # elbow well) to their places at the goal, roll in joint space.
        for k in WELL_POINTS[params.well]:
            grad += params.k_op * (jac[:, k, :] @ (p0[k] - goal_pts[k]))
        grad[4] += params.k_att * (q[4] - goal[4])
    radii = scene.robot.radii_m
    obs = scene.obstacles
    if len(obs):
        o_s = np.asarray(obs.starts, dtype=np.float64)
        o_e = np.asarray(obs.ends, dtype=np.float64)
        o_r = np.asarray(obs.radii, dtype=np.float64)
        for c, (i0, i1) in enumerate(_MOVING_CAPSULES):
            a0, a1 = p0[i0], p0[i1]
            s, t = _closest_parameters(a0[None], a1[None], o_s, o_e)  # (m,)
            on_a = a0[None] + s[:, None] * (a1 - a0)[None]
            on_b = o_s + t[:, None] * (o_e - o_s)
            diff = on_a - on_b
            dist = np.sqrt(np.einsum("mi,mi->m", diff, diff))
            rho = dist - o_r - radii[c + 1]
            _, force = _firas(rho, params)
            normal = diff / np.where(dist > 0, dist, 1.0)[:, None]
            # dρ/dq at the closest point on our capsule: its Jacobian times the normal
            jac_point = (1.0 - s)[None, :, None] * jac[:, i0, None, :] + s[None, :, None] * jac[
                :, i1, None, :
            ]  # (n, m, 3)
            grad -= np.einsum("m,jmi,mi->j", force, jac_point, normal)
    if tables:
        tables_set = box_set(tables)
        caps = [_MOVING_CAPSULES[c] for c in _TABLE_CAPSULES]
        starts = pts[: n + 1][:, [i0 for i0, _ in caps], :]  # (n+1, 2, 3)
        ends = pts[: n + 1][:, [i1 for _, i1 in caps], :]
        cap_r = np.array([radii[c + 1] for c in _TABLE_CAPSULES])
        # Far from every table at q, the perturbed configurations (points moved by at
        # most about 1e-6 m) are too: the table term and its gradient are exactly 0.
        near = tables_set.segment_distances(starts[0], ends[0]) - cap_r[:, None]
        if float(near.min()) < params.rho0_m + _TABLE_SKIP_MARGIN_M:
            dist = tables_set.segment_distances(starts, ends)  # (n+1, 2, nb)
            potential, _ = _firas(dist - cap_r[None, :, None], params)
            total = potential.sum(axis=(1, 2))
            grad += (total[1:] - total[0]) / _JAC_EPS
    return grad


def warm_up() -> None:
    """Compile (or load from numba's cache) the fields' compiled step as :func:`field_step`
    and :func:`central_step` call it: numba compiles one version per kind of argument, a
    read-only array (the workload's goals, a scene without obstacles) being another kind
    than a writable one (the free-space runs' goals, a tick's peers); and the Python
    step's motion test, which runs where the step does not compile (no scipy)."""
    from spp_service.model.cell import load_cell
    from spp_service.model.geometry import Capsules

    cell = load_cell("paper-1.1")
    boxes = tuple(cell.boxes())
    peer = cell.placement("r2")
    starts = np.array([peer.base_m, peer.base_m], dtype=np.float64)
    ends = starts + np.array([0.0, 0.0, 0.3])
    peers = Capsules(starts, ends, np.full(2, 0.05))
    q = np.asarray(cell.spot("r1", cell.placement("r1").tables[0]), dtype=np.float64)
    for obstacles in (Capsules.empty(), peers):
        scene = Scene.in_cell(cell, "r1", obstacles, boxes=boxes)
        for writable in (True, False):
            goal = q + 0.01
            goal.setflags(write=writable)
            field_step(scene, q.copy(), goal, DEFAULT_PF, 0.05)
            central_step(scene, q.copy(), goal, DEFAULT_CENTRAL_PF, 0.05, boxes=boxes)
            free_ticks(scene, True, q, goal, DEFAULT_CENTRAL_PF, 0.05, 0.1, 2, 1e-4, 10, boxes)
            # the Python step's motion test, which runs where the step does not compile
            _motion_clear(scene, q.copy(), goal)
