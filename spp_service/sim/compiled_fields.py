"""The potential fields' tick, compiled: one call per robot per tick instead of dozens.

:func:`spp_service.sim.potential_fields.field_step` (the per-robot field) and
:func:`~spp_service.sim.potential_fields.central_step` (one robot's block of
the centralised field) are, per tick, a gradient (one compiled call), the step
bounded by Δ, the motion test (several compiled calls), perhaps the slide
along the surface and the halvings, and the clearance at the step and at the
straight step (one more compiled call), glued by a few dozen small numpy
operations. :func:`field_step` is all of it in one compiled call, with the
same arithmetic in the same order, so its answer is the same, bit for bit
(tests/sim/test_compiled_fields.py holds it to the Python reference on random
states; the reference stays in :mod:`~spp_service.sim.potential_fields`).

Dot products. numpy's ``a @ b`` of two vectors is BLAS's ``ddot``, whose
rounding is not a plain loop's (fused multiply-adds, where the processor has
them); numba's ``np.dot`` of two contiguous vectors calls BLAS's too, so the
kernels take every dot product that way (the reference's are all of
contiguous vectors: the slide's gradient columns are, numpy's fancy indexing
leaving them column-major), and the matrix products of the kinematics the step
onto a goal uses (:func:`spp_service.model.robot.joint_points`) through BLAS's
``dgemm`` as numpy does. :func:`dots_agree` checks on the running machine that
numba's BLAS rounds as numpy's does; where it does not, the fields run their
Python reference
(:data:`spp_service.sim.potential_fields.COMPILED_FIELD_STEP`).
"""

from __future__ import annotations

import functools
import importlib
import math

import numpy as np
from numpy.typing import NDArray

from spp_service.model import compiled
from spp_service.model.compiled import jit
from spp_service.sim import compiled_field, compiled_loop

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "CENTRAL",
    "PER_ROBOT",
    "dots_agree",
    "field_step",
    "free_run",
    "pack_rules",
    "run_field_ticks",
]

#: :func:`field_step`'s ``kind``: the per-robot field (joint well and point repulsion)
PER_ROBOT = 0
#: the centralised field's block (its gradient; the step onto the goal may come down to it)
CENTRAL = 1


def pack_rules(
    samples: int,
    margin_m: float,
    halvings: int,
    slide_rounds: int,
    jac_eps: float,
    curvature_m_per_rad2: float,
) -> FloatArray:
    """The step's rules for :func:`field_step`, (6,) read-only: the motion test's samples and
    margin (m), the halvings, the slide's rounds, the Jacobian's difference (rad) and the
    curvature bound of the step onto the goal (m/rad²)."""
    out = np.array(
        [samples, margin_m, halvings, slide_rounds, jac_eps, curvature_m_per_rad2],
        dtype=np.float64,
    )
    out.setflags(write=False)
    return out


@jit
def _contiguous_dot(x: FloatArray, y: FloatArray) -> float:
    """numpy's ``x @ y`` of two contiguous vectors (BLAS ``ddot``, as numpy calls it)."""
    return float(np.dot(x, y))


@jit
def _product(a: FloatArray, b: FloatArray) -> FloatArray:
    """numpy's ``a @ b`` of two contiguous matrices (BLAS ``dgemm``)."""
    out: FloatArray = np.dot(a, b)
    return out


def _blas_present() -> bool:
    """Whether numba's products can reach a BLAS: numba calls scipy's
    (``scipy.linalg.cython_blas``), and a kernel loaded from a cache compiled where
    scipy was installed aborts the process where it is not (a robot PC's lean
    install has no scipy)."""
    try:
        importlib.import_module("scipy.linalg.cython_blas")
    except ImportError:
        return False
    return True


@functools.cache
def dots_agree(samples: int = 256) -> bool:
    """Whether the compiled dot product equals numpy's ``x @ y``, bit for bit, on
    ``samples`` pairs of random vectors of 5, and the compiled matrix product numpy's on
    ``samples // 16`` products of the kinematics' shape ((9, 3) columns of a (9, 4)
    array, times (3, 6)). False without scipy (:func:`_blas_present`): the fields
    then run their Python step."""
    if not _blas_present():
        return False
    rng = np.random.default_rng(20261221)
    for _ in range(samples):
        x = rng.normal(size=5)
        y = rng.normal(size=5)
        if _contiguous_dot(x, y) != float(x @ y):
            return False
    for _ in range(samples // 16):
        cos = np.cos(rng.normal(size=(9, 4)))
        links = rng.normal(size=(3, 6))
        if not np.array_equal(
            _product(np.ascontiguousarray(cos[:, 1:]), links), cos[:, 1:] @ links
        ):
            return False
    return True


@jit
def _clip(v: float, lo: float, hi: float) -> float:
    """``np.minimum(np.maximum(v, lo), hi)`` of one value."""
    w = v if v >= lo else lo
    return w if w <= hi else hi


@jit
def _fk_rows(qs: FloatArray, robot: FloatArray, site: FloatArray) -> FloatArray:
    """Joint points (k, 6, 3) of configurations qs (k, 5) (the compiled kinematics)."""
    return compiled.fk_points(qs, site[0:3], site[3], robot)


@jit
def _numpy_points(qs: FloatArray, robot: FloatArray, site: FloatArray) -> FloatArray:
    """Joint points (k, 6, 3) as :func:`spp_service.model.robot.joint_points` computes them
    (relative angles; its matrix products as numpy's, through BLAS)."""
    k = qs.shape[0]
    cos = np.empty((k, 3))
    sin = np.empty((k, 3))
    head = np.empty(k)
    for i in range(k):
        head[i] = qs[i, 0] + site[3]
        th = qs[i, 1]
        cos[i, 0], sin[i, 0] = math.cos(th), math.sin(th)
        th = th + qs[i, 2]
        cos[i, 1], sin[i, 1] = math.cos(th), math.sin(th)
        th = th + qs[i, 3]
        cos[i, 2], sin[i, 2] = math.cos(th), math.sin(th)
    links = np.ascontiguousarray(robot[0:18].reshape((3, 6)))
    r = np.dot(cos, links)
    z = np.dot(sin, links)
    out = np.empty((k, 6, 3))
    for i in range(k):
        ch, sh = math.cos(head[i]), math.sin(head[i])
        for j in range(6):
            rr = r[i, j] + robot[18 + j]
            out[i, j, 0] = site[0] + rr * ch
            out[i, j, 1] = site[1] + rr * sh
            out[i, j, 2] = site[2] + (z[i, j] + robot[24 + j])
    return out


@jit
def _motion_clear(
    q: FloatArray,
    q_next: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    floor: FloatArray,
    rules: FloatArray,
) -> bool:
    """:func:`compiled_field.motion_clear` with the robot's limits and the rules' samples."""
    return compiled_field.motion_clear(
        q,
        q_next,
        robot[34:39],
        robot[39:44],
        robot,
        site,
        site[4],
        floor,
        int(rules[0]),
        rules[1],
    )


@jit
def _onto_goal_clear(
    q: FloatArray,
    goal: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    floor: FloatArray,
    rules: FloatArray,
) -> bool:
    """:func:`spp_service.sim.potential_fields._onto_goal_clear`, the same arithmetic."""
    n = q.shape[0]
    for d in range(n):
        if not (goal[d] >= robot[34 + d]) or not (goal[d] <= robot[39 + d]):
            return False
    samples = int(rules[0])
    margin = rules[1]
    path = np.empty((samples + 1, n))
    for k in range(samples + 1):
        t = np.float64(k) / samples
        for d in range(n):
            path[k, d] = q[d] + t * (goal[d] - q[d])
    pts = _numpy_points(path, robot, site)
    gap = np.empty((samples + 1, 2))
    for k in range(samples + 1):
        for c in range(2):
            p = 5 if c == 0 else 4  # tool tip, then wrist
            gap[k, c] = pts[k, p, 2] - compiled_field._floor_at(
                pts[k, p, 0], pts[k, p, 1], site[4], floor
            )
    move = np.empty(n)
    for d in range(n):
        move[d] = goal[d] - q[d]
    sag = rules[5] * (_contiguous_dot(move, move) / (samples * samples)) / 8.0
    for c in range(2):
        start = gap[0, c] if gap[0, c] >= 0.0 else 0.0
        low = margin if margin <= start else start
        end = gap[samples, c] if gap[samples, c] >= sag else sag
        need = low if low <= end else end
        for k in range(1, samples + 1):
            if not (gap[k, c] >= need):
                return False
    return True


@jit
def _slide(
    q: FloatArray,
    step: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    floor: FloatArray,
    rules: FloatArray,
) -> FloatArray:
    """:func:`spp_service.sim.potential_fields._slide`, the same arithmetic."""
    n = q.shape[0]
    eps = rules[4]
    margin = rules[1]
    configs = np.empty((n + 1, n))
    for c in range(n + 1):
        for d in range(n):
            configs[c, d] = q[d] + (eps if c == d + 1 else 0.0)
    pts = _fk_rows(configs, robot, site)
    z0 = np.empty(2)
    need = np.empty(2)
    grads = np.empty((2, n))  # the reference's (n, 2) columns, each contiguous as there
    for c in range(2):
        p = 5 if c == 0 else 4
        z0[c] = pts[0, p, 2]
        level = compiled_field._floor_at(pts[0, p, 0], pts[0, p, 1], site[4], floor)
        need[c] = level + 2.0 * margin - z0[c]
        for j in range(n):
            grads[c, j] = (pts[1 + j, p, 2] - z0[c]) / eps
    s = step.copy()
    for _ in range(int(rules[3])):
        for c in range(2):
            g = grads[c]
            gg = _contiguous_dot(g, g)
            short = need[c] - _contiguous_dot(g, s)
            if short > 0 and gg > 0:
                f = short / gg
                for d in range(n):
                    s[d] += f * g[d]
    return s


@jit
def _bounded(q: FloatArray, step: FloatArray, robot: FloatArray) -> FloatArray:
    """``np.minimum(np.maximum(q + step, lower), upper)``."""
    out = np.empty(q.shape[0])
    for d in range(q.shape[0]):
        out[d] = _clip(q[d] + step[d], robot[34 + d], robot[39 + d])
    return out


@jit
def _admissible(
    q: FloatArray,
    step: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    floor: FloatArray,
    rules: FloatArray,
) -> tuple[FloatArray, bool]:
    """:func:`spp_service.sim.potential_fields._admissible`: the next configuration and
    whether the robot holds (then it is q)."""
    norm = math.sqrt(_contiguous_dot(step, step))
    q_next = _bounded(q, step, robot)
    if _motion_clear(q, q_next, robot, site, floor, rules):
        return q_next, False
    slid = _slide(q, step, robot, site, floor, rules)
    slid_norm = math.sqrt(_contiguous_dot(slid, slid))
    if slid_norm > norm > 0:
        f = norm / slid_norm
        for d in range(q.shape[0]):
            slid[d] *= f
    part = np.empty(q.shape[0])
    for k in range(int(rules[2]) + 1):
        scale = 0.5**k
        for d in range(q.shape[0]):
            part[d] = slid[d] * scale
        cand = _bounded(q, part, robot)
        if _motion_clear(q, cand, robot, site, floor, rules):
            return cand, False
    return q.copy(), True


@jit
def field_step(
    kind: int,
    q: FloatArray,
    goal: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
    floor: FloatArray,
    tables: FloatArray,
    point_radii: FloatArray,
    constants: FloatArray,
    operational: bool,
    rules: FloatArray,
    delta: float,
    h: float,
) -> tuple[FloatArray, float, bool, bool, bool]:
    """One tick of a field for one robot: ``(q_next, clearance, arrived, held, blocked)``.

    :func:`spp_service.sim.potential_fields._bounded_step` with the gradient of
    ``kind`` (:data:`PER_ROBOT`: ``k_att (goal − q)`` plus
    :func:`compiled.point_repulsion`; :data:`CENTRAL`: minus
    :func:`compiled.central_gradient`, and the step onto the goal may come down to it).
    ``q``, ``goal`` (5,) rad; ``robot``, ``site``, the obstacles ``obs_*`` and the
    scene's ``boxes`` packed as :meth:`spp_service.model.scene.Scene.kernel_inputs`
    gives them; ``floor`` the scene's boxes as :func:`compiled_field.floor_boxes`
    packs them; ``tables`` (nb, 9) the boxes that repel the centralised field's arm;
    ``point_radii`` (7,) and ``constants`` the per-robot field's and the gradients'
    (``potential_fields._point_radii``, ``_field_constants``); ``operational``: the
    centralised field's well; ``rules`` from :func:`pack_rules`; Δ ``delta`` (rad,
    > 0) and ``h`` (m) as in the reference. ``q_next`` is a new array.
    """
    n = q.shape[0]
    to_goal = np.empty(n)
    for d in range(n):
        to_goal[d] = goal[d] - q[d]
    dist = math.sqrt(_contiguous_dot(to_goal, to_goal))
    straight = np.empty((2, n))
    if dist <= delta:
        onto = _motion_clear(q, goal, robot, site, floor, rules)
        if not onto and kind == CENTRAL:
            onto = _onto_goal_clear(q, goal, robot, site, floor, rules)
        if onto:
            at_goal = np.empty((1, n))
            for d in range(n):
                at_goal[0, d] = goal[d]
            clearance, _valid = compiled.evaluate(at_goal, robot, site, obs_s, obs_e, obs_r, boxes)
            return at_goal[0].copy(), clearance[0], True, False, clearance[0] <= h
        for d in range(n):
            straight[1, d] = goal[d]
    else:
        f = delta / dist
        for d in range(n):
            straight[1, d] = q[d] + to_goal[d] * f
    if kind == CENTRAL:
        grad = compiled.central_gradient(
            q, goal, robot, site, obs_s, obs_e, obs_r, tables, constants, operational
        )
        step = np.empty(n)
        for d in range(n):
            step[d] = -grad[d]
    else:
        rep, _lowest = compiled.point_repulsion(
            q, robot, site, obs_s, obs_e, obs_r, point_radii, constants
        )
        step = np.empty(n)
        k_att = constants[2]
        for d in range(n):
            step[d] = k_att * (goal[d] - q[d]) + rep[d]
    norm = math.sqrt(_contiguous_dot(step, step))
    if norm > delta:
        f = delta / norm
        for d in range(n):
            step[d] *= f
    q_next, held = _admissible(q, step, robot, site, floor, rules)
    for d in range(n):
        straight[0, d] = q_next[d]
    clearance, _valid = compiled.evaluate(straight, robot, site, obs_s, obs_e, obs_r, boxes)
    return q_next, clearance[0], False, held, clearance[1] <= h


@jit
def run_field_ticks(
    k: int,
    p: int,
    begun: bool,
    perms: IntArray,
    traj: FloatArray,
    q: FloatArray,
    goals: FloatArray,
    waiting: IntArray,
    planned: IntArray,
    direct: IntArray,
    still: IntArray,
    moving: BoolArray,
    done: BoolArray,
    barrier: BoolArray,
    arrived: BoolArray,
    went_around: BoolArray,
    stuck: BoolArray,
    has_next: BoolArray,
    min_clear: FloatArray,
    peers_min: FloatArray,
    gaps: FloatArray,
    caps: FloatArray,
    radii: FloatArray,
    robot: FloatArray,
    sites: FloatArray,
    boxes: FloatArray,
    floors: FloatArray,
    box_counts: IntArray,
    arm_tops: FloatArray,
    arm_margin: FloatArray,
    tables: FloatArray,
    point_radii: FloatArray,
    constants: FloatArray,
    operational: bool,
    rules: FloatArray,
    kind: int,
    reach: float,
    delta: float,
    h: float,
    deadline_factor: float,
    stuck_step: float,
    stuck_ticks: int,
) -> tuple[int, int, int]:
    """Run the field's ticks k, k+1, ... until an event; returns (code, k, p).

    The tick of :func:`spp_service.sim.simulation._run_reference` for the field
    ``kind`` (:data:`PER_ROBOT`: a robot sees the peers that decided before it at their
    command too; :data:`CENTRAL`: every peer at q only), each robot's step by
    :func:`field_step`; the codes as :func:`spp_service.sim.compiled_loop.run_ticks`
    gives them (an event: a task starts or is given up in the coming tick; a robot
    arrived in the last one). ``perms`` (K, n) the decision orders, ``p`` the next one;
    ``traj`` (T, n, 5) the trajectory, row k holds q at tick k; ``begun``: tick k's
    starts and expiries are done (it runs even if every robot is done now, as the
    reference's tick does). Every robot's state in arrays (n,), mutated in place:
    ``q`` and ``goals`` (n, 5); ``waiting``, the leg's
    ``planned`` and ``direct`` ticks, ``still`` (ticks of a vanishing step), the task
    state and the leg's ``went_around`` and ``stuck``; ``min_clear`` the task's smallest
    peer distance; ``peers_min`` and ``gaps`` (n, n) the clearances at tick k. ``caps``
    (4, n, 4, 3): every robot's capsule axes at q (starts, ends) and at its command this
    tick (``has_next``). The pruned scene of robot i with arm-box choice c is
    ``boxes[i, c, :box_counts[i, c]]`` (``floors`` the same boxes as
    :func:`compiled_field.floor_boxes` packs them), chosen as
    :meth:`spp_service.sim.simulation._Placed.empty_scene` does. Raises ValueError when
    a command gives capsules that are not finite.
    """
    n = q.shape[0]
    c = caps.shape[2]
    m = arm_tops.shape[1]
    central = kind == CENTRAL
    pts = np.empty((6, 3))
    while True:
        finished = not begun
        for i in range(n):
            if not done[i]:
                finished = False
        if finished:
            return compiled_loop.DONE, k, p
        if p >= perms.shape[0]:
            return compiled_loop.NO_ORDER, k, p
        if k + 1 >= traj.shape[0]:
            return compiled_loop.FULL, k, p
        if not begun and compiled_loop._needs_python(
            waiting, moving, done, barrier, planned, direct, deadline_factor
        ):
            return compiled_loop.EVENT, k, p
        begun = False
        order = perms[p]
        p += 1
        for i in range(n):
            for j in range(5):
                traj[k + 1, i, j] = q[i, j]
        for oi in range(n):
            i = order[oi]
            if done[i] or barrier[i]:
                continue
            if not moving[i]:
                waiting[i] -= 1
                continue
            planned[i] += 1
            # the peers near at the start of the tick, at q and (per-robot field) at q_cmd
            count = 0
            for j in range(n):
                if j != i and gaps[i, j] <= reach:
                    count += 2 if has_next[j] and not central else 1
            obs_s = np.empty((count * c, 3))
            obs_e = np.empty((count * c, 3))
            obs_r = np.empty(count * c)
            row = 0
            for j in range(n):
                if j == i or not gaps[i, j] <= reach:
                    continue
                for a in range(c):
                    for d in range(3):
                        obs_s[row, d] = caps[0, j, a, d]
                        obs_e[row, d] = caps[1, j, a, d]
                    obs_r[row] = radii[a]
                    row += 1
                if has_next[j] and not central:
                    for a in range(c):
                        for d in range(3):
                            obs_s[row, d] = caps[2, j, a, d]
                            obs_e[row, d] = caps[3, j, a, d]
                        obs_r[row] = radii[a]
                        row += 1
            # the pruned scene: the arm boxes near the upper arm's and forearm's lowest point
            low = min(caps[0, i, 1, 2], caps[0, i, 2, 2], caps[1, i, 1, 2], caps[1, i, 2, 2])
            choice = 0
            for j in range(m):
                if low - arm_tops[i, j] <= arm_margin[i]:
                    choice |= 1 << j
            nb = box_counts[i, choice]
            q_next, _clearance, got, held, blocked = field_step(
                kind,
                q[i],
                goals[i],
                robot,
                sites[i],
                obs_s,
                obs_e,
                obs_r,
                boxes[i, choice, :nb],
                floors[i, choice, :nb],
                tables,
                point_radii,
                constants,
                operational,
                rules,
                delta,
                h,
            )
            if held or blocked:
                went_around[i] = True
            arrived[i] = got
            step = np.empty(5)
            moved = False
            for j in range(5):
                step[j] = q_next[j] - q[i, j]
                if q_next[j] != q[i, j]:
                    moved = True
            if not got and math.sqrt(_contiguous_dot(step, step)) < stuck_step:
                still[i] += 1
                stuck[i] = stuck[i] or still[i] >= stuck_ticks
            else:
                still[i] = 0
            for j in range(5):
                traj[k + 1, i, j] = q_next[j]
            if moved:
                site = sites[i]
                compiled._fk_one(q_next, site[0], site[1], site[2], site[3], robot, pts)
                total = 0.0
                for a in range(c):  # the base capsule, then upper arm, forearm and tool
                    for d in range(3):
                        caps[2, i, a, d] = pts[0 if a == 0 else a + 1, d]
                        caps[3, i, a, d] = pts[1 if a == 0 else a + 2, d]
                        total += caps[2, i, a, d] + caps[3, i, a, d]
                if not math.isfinite(total):
                    raise ValueError("run_field_ticks: a command gives capsules not finite")
                has_next[i] = True
        any_moved = False
        for i in range(n):
            for j in range(5):
                q[i, j] = traj[k + 1, i, j]
            if has_next[i]:
                any_moved = True
                for a in range(c):
                    for d in range(3):
                        caps[0, i, a, d] = caps[2, i, a, d]
                        caps[1, i, a, d] = caps[3, i, a, d]
        if any_moved:
            for i in range(n):
                has_next[i] = False
            fresh = compiled.pairwise_clearance(caps[0], caps[1], radii)
            for i in range(n):
                best = np.inf
                for j in range(n):
                    gaps[i, j] = fresh[i, j]
                    if fresh[i, j] < best:
                        best = fresh[i, j]
                peers_min[i] = best
        any_arrived = False
        for i in range(n):
            if (moving[i] or arrived[i]) and peers_min[i] < min_clear[i]:
                min_clear[i] = peers_min[i]
            if arrived[i]:
                any_arrived = True
        k += 1
        if any_arrived:
            return compiled_loop.ARRIVED, k, p


@jit
def free_run(
    kind: int,
    q_from: FloatArray,
    goal: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
    floor: FloatArray,
    tables: FloatArray,
    point_radii: FloatArray,
    constants: FloatArray,
    operational: bool,
    rules: FloatArray,
    delta: float,
    h: float,
    cap: int,
    stuck_step: float,
    stuck_ticks: int,
) -> tuple[bool, int, FloatArray, bool]:
    """The field's steps (:func:`field_step`, arguments as there) from ``q_from`` to
    ``goal`` in one scene, until arrival or ``cap`` ticks: ``(arrived, ticks, q_end,
    stuck)``, ``stuck`` as the fault rule counts it (``stuck_ticks`` consecutive steps
    shorter than ``stuck_step`` rad). The loop of
    :func:`spp_service.sim.field_time.free_run`, the same bit for bit."""
    x = q_from.copy()
    moved = np.empty(x.shape[0])
    still = 0
    stuck = False
    for k in range(cap):
        q_next, _clearance, got, _held, _blocked = field_step(
            kind,
            x,
            goal,
            robot,
            site,
            obs_s,
            obs_e,
            obs_r,
            boxes,
            floor,
            tables,
            point_radii,
            constants,
            operational,
            rules,
            delta,
            h,
        )
        for d in range(x.shape[0]):
            moved[d] = q_next[d] - x[d]
        x = q_next
        if got:
            return True, k + 1, x, stuck
        if math.sqrt(_contiguous_dot(moved, moved)) < stuck_step:
            still += 1
            stuck = stuck or still >= stuck_ticks
        else:
            still = 0
    return False, cap, x, stuck
