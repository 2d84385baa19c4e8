"""The planner's hot path compiled with numba: forward kinematics, distances, validity.

The same questions as the numpy reference (:mod:`spp_service.model.geometry`,
:class:`spp_service.model.scene.Scene` with ``backend="numpy"``), answered
with scalar loops that numba compiles to machine code: no temporary arrays,
no per-call dispatch of dozens of small ufuncs. A tick's candidates cost a
few microseconds instead of a few hundred.

What is the same as the reference, and what is not:

- the arithmetic follows the reference's formulas (Ericsson's clamped closest
  points for segment pairs, the knot walk of
  :func:`spp_service.model.geometry._segment_box_distance_local` for segment
  and box), but the segment–segment distance is measured from the closest
  points themselves rather than from the expanded quadratic, and the box
  frame is entered by subtracting the centre first. Values therefore agree
  to rounding (about 1e-15 m for separated shapes, 1e-8 m where segments
  touch), not bit for bit; decisions compare clearances with h ≈ 0.1 m,
  and tests/planner/test_compiled.py checks that both backends take the
  same decisions on recorded ticks.
- forward kinematics uses the robot's relative joint angles (th2 = q2,
  th3 = q2 + q3, th4 = q2 + q3 + q4, as :func:`spp_service.model.robot.joint_points`);
  a robot model with another convention is evaluated with the numpy
  kinematics and the compiled distances (:func:`kinematics_supported`).

The functions a tick runs many times allocate nothing and are compiled
without numba's reference counting (:func:`jit_no_alloc`); those that score
one candidate are also inlined into their callers (:func:`jit_inlined`), and
the obstacle pairs are measured in a loop without branches that compiles to
vector instructions (:func:`_capsule_clearance`). Together that halved a
candidate's score (docs/performance.md, "Inside a candidate's score").

Compilation is cached on disk (``cache=True``, next to this file or in
numba's user cache directory), so only the first start on a machine pays it
(see docs/performance.md for the cold and warm start). Importing this module
imports numba, which takes about 0.3 s; callers import it lazily.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, TypeVar, cast

import numpy as np
from numba import njit
from numpy.typing import NDArray

from spp_service.model.robot import RobotParams

__all__ = [
    "CANDIDATES",
    "SCORED_CLEARANCE",
    "SCORED_ROWS",
    "base_clearance",
    "candidates",
    "central_gradient",
    "chain",
    "choose",
    "evaluate",
    "evaluate_points",
    "fk_points",
    "forearm_field",
    "jit",
    "jit_inlined",
    "jit_no_alloc",
    "kinematics_supported",
    "obstacle_table",
    "pack_robot",
    "pack_site",
    "pack_subspace",
    "pairwise_clearance",
    "point_repulsion",
    "qualifies",
    "robot_capsules",
    "scoring_of",
    "segment_distances",
    "step",
]

FloatArray = NDArray[np.float64]
Point = tuple[float, float, float]  # a point or direction in a box's frame

# The same thresholds as the numpy hot path (spp_service.model.geometry).
_PARALLEL_SIN2_FAST = 1e-16
_MIN_DENOM = 1e-200
_TINY = 1e-300

_F = TypeVar("_F", bound=Callable[..., Any])


def jit(fn: _F) -> _F:
    """numba's ``njit`` with this module's options: cached on disk, no GIL held, and
    numpy's error model (a division by zero gives inf, as in the reference)."""
    return cast(_F, njit(cache=True, nogil=True, error_model="numpy")(fn))


# numba's option for compiling without its reference-counting runtime. numba's own
# tests use it, but it is not among the documented options (nor in the type stubs);
# numba rejects an option it does not know when the function is compiled, so a numba
# without it fails the warm-up, never silently.
_NO_NRT: dict[str, Any] = {"_nrt": False}


def jit_no_alloc(fn: _F) -> _F:
    """:func:`jit` for a function that allocates nothing, compiled without numba's
    reference counting (its runtime, NRT, is off: ``_nrt=False``).

    With the runtime on, every array a compiled function passes to another is
    counted in and out: two atomic operations per array per call. A candidate's
    score passes about twenty arrays down five levels of helpers, and the
    counting cost as much as its distances. These functions only read and write
    the arrays they are given, so there is nothing to count; numba refuses to
    compile one of them that allocates (a new array, a copy, ``max()`` of an
    array view).
    """
    return cast(_F, njit(cache=True, nogil=True, error_model="numpy", **_NO_NRT)(fn))


def jit_inlined(fn: _F) -> _F:
    """:func:`jit_no_alloc`, and inlined by numba into every function that calls it
    (``inline="always"``), for the helpers of a candidate's score.

    A call between compiled functions passes each array as a structure of seven
    to nine words, and the score's helpers take a dozen arrays each. Inlined,
    there is nothing to pass and LLVM optimises across them. The price is a copy
    in each caller, which does not lengthen the warm-up measurably.
    """
    return cast(
        _F, njit(cache=True, nogil=True, error_model="numpy", inline="always", **_NO_NRT)(fn)
    )


def kinematics_supported(robot: RobotParams) -> bool:
    """Whether the compiled forward kinematics covers ``robot``'s joint-angle convention.

    The compiled kinematics sums the pitch joints (relative angles). A robot
    model that says otherwise (an ``angles`` attribute other than
    ``"relative"``) is evaluated with the numpy kinematics instead.
    """
    return str(getattr(robot, "angles", "relative")) == "relative"


def chain(robot: RobotParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The planar chain constants ``links`` (3, 6), ``r0`` (6,), ``z0`` (6,) of ``robot``.

    ``r = cos(th2..th4) @ links + r0`` and ``z = sin(th2..th4) @ links + z0``
    give the radial and vertical coordinates of the points b, B, S, E, W, T
    (docs/design.md §2), metres.
    """
    links = np.zeros((3, 6))
    for i, length in enumerate((robot.a2_m, robot.a3_m, robot.lt_m)):
        links[i, 3 + i :] = length
    r0 = np.array([0.0, 0.0, robot.a1_m, robot.a1_m, robot.a1_m, robot.a1_m])
    z0 = np.array([0.0, robot.d1_m, robot.d1_m, robot.d1_m, robot.d1_m, robot.d1_m])
    return links, r0, z0


@jit_no_alloc
def _fk_one(
    q: FloatArray,
    bx: float,
    by: float,
    bz: float,
    yaw: float,
    robot: FloatArray,
    out: FloatArray,
) -> None:
    """The six points (6, 3) of one configuration q (5,) into ``out``; ``robot`` packed
    (:func:`pack_robot`: its chain ``links``, ``r0``, ``z0`` are read in place)."""
    heading = q[0] + yaw
    th2 = q[1]
    th3 = th2 + q[2]
    th4 = th3 + q[3]
    c2, c3 = math.cos(th2), math.cos(th3)
    s2, s3 = math.sin(th2), math.sin(th3)
    if q[3] == 0.0 and th3 != 0.0:  # a wrist held level (3-DoF tasks): th4 is th3, bit for bit
        c4, s4 = c3, s3
    else:
        c4, s4 = math.cos(th4), math.sin(th4)
    ch, sh = math.cos(heading), math.sin(heading)
    for j in range(6):
        r = c2 * robot[j] + c3 * robot[6 + j] + c4 * robot[12 + j] + robot[18 + j]
        z = s2 * robot[j] + s3 * robot[6 + j] + s4 * robot[12 + j] + robot[24 + j]
        out[j, 0] = bx + r * ch
        out[j, 1] = by + r * sh
        out[j, 2] = bz + z


@jit
def fk_points(q: FloatArray, base: FloatArray, yaw: float, robot: FloatArray) -> FloatArray:
    """Points (k, 6, 3) of configurations q (k, 5) of one robot at ``base`` (3,), ``yaw``;
    ``robot`` packed (:func:`pack_robot`)."""
    k = q.shape[0]
    out = np.empty((k, 6, 3))
    for i in range(k):
        _fk_one(q[i], base[0], base[1], base[2], yaw, robot, out[i])
    return out


@jit
def robot_capsules(
    bases: FloatArray, yaws: FloatArray, qs: FloatArray, robot: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Capsules of P robots at k configurations each, in the order of
    :func:`spp_service.model.scene.robot_obstacles`: the P base capsules, then
    upper arm, forearm and tool of every (robot, configuration).

    ``bases`` (P, 3), ``yaws`` (P,), ``qs`` (P, k, 5), ``robot`` packed
    (:func:`pack_robot`). Raises ValueError when a capsule is not finite (a NaN
    or inf in the inputs).
    """
    radii = robot[30:34]
    n_robots, k = qs.shape[0], qs.shape[1]
    m = n_robots + 3 * n_robots * k
    starts = np.empty((m, 3))
    ends = np.empty((m, 3))
    rad = np.empty(m)
    pts = np.empty((6, 3))
    row = n_robots
    for p in range(n_robots):
        for c in range(k):
            _fk_one(qs[p, c], bases[p, 0], bases[p, 1], bases[p, 2], yaws[p], robot, pts)
            if c == 0:
                for d in range(3):
                    starts[p, d] = pts[0, d]
                    ends[p, d] = pts[1, d]
                rad[p] = radii[0]
            for i in range(3):
                for d in range(3):
                    starts[row, d] = pts[2 + i, d]
                    ends[row, d] = pts[3 + i, d]
                rad[row] = radii[1 + i]
                row += 1
    total = 0.0
    for r in range(m):
        for d in range(3):
            total += starts[r, d] + ends[r, d]
    if not math.isfinite(total):
        raise ValueError("robot_capsules: the bases, yaws and configurations must be finite")
    return starts, ends, rad


@jit_inlined
def _clamp01(x: float) -> float:
    return min(max(x, 0.0), 1.0)


@jit_inlined
def _segment_sq(
    p0x: float,
    p0y: float,
    p0z: float,
    d1x: float,
    d1y: float,
    d1z: float,
    q0x: float,
    q0y: float,
    q0z: float,
    d2x: float,
    d2y: float,
    d2z: float,
) -> float:
    """Squared distance of segments ``p0 + s d1`` and ``q0 + t d2``, s, t in [0, 1].

    Ericsson's clamped closest points (Real-Time Collision Detection 5.1.9),
    as :func:`spp_service.model.geometry._min_sq_distance`, measured between
    the closest points. Written without branches: every case is computed and
    the right one selected (a division by a zero ``denom`` gives inf or nan,
    never selected), so a loop of these compiles to vector instructions.
    """
    rx, ry, rz = p0x - q0x, p0y - q0y, p0z - q0z
    a = d1x * d1x + d1y * d1y + d1z * d1z
    b = d1x * d2x + d1y * d2y + d1z * d2z
    c = d1x * rx + d1y * ry + d1z * rz
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    inv_a = 1.0 / max(a, _TINY)
    s_lo = _clamp01(-c * inv_a)
    s_hi = _clamp01((b - c) * inv_a)
    denom = a * e - b * b
    s_mid = _clamp01((b * f - c * e) / denom)
    s = s_mid if denom > _PARALLEL_SIN2_FAST * a * e + _MIN_DENOM else s_lo
    t = (b * s + f) / max(e, _TINY)
    s = s_lo if t < 0.0 else (s_hi if t > 1.0 else s)
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    gx = rx + s * d1x - t * d2x
    gy = ry + s * d1y - t * d2y
    gz = rz + s * d1z - t * d2z
    return gx * gx + gy * gy + gz * gz


@jit_no_alloc
def _segment_distance(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> float:
    """Distance between the segments p0-p1 and q0-q1, each given by its ends (3,)."""
    sq = _segment_sq(
        p0[0],
        p0[1],
        p0[2],
        p1[0] - p0[0],
        p1[1] - p0[1],
        p1[2] - p0[2],
        q0[0],
        q0[1],
        q0[2],
        q1[0] - q0[0],
        q1[1] - q0[1],
        q1[2] - q0[2],
    )
    return math.sqrt(sq)


@jit
def segment_distances(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> FloatArray:
    """Distances (n, m) between segments ``p0-p1`` (n, 3) and ``q0-q1`` (m, 3), metres."""
    n, m = p0.shape[0], q0.shape[0]
    out = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            out[i, j] = _segment_distance(p0[i], p1[i], q0[j], q1[j])
    return out


@jit_no_alloc
def _gap_along(a: Point, b: Point, h: FloatArray, t: float) -> tuple[float, float]:
    """Squared distance to the box and half its derivative at ``a + t b`` (box frame)."""
    sq = 0.0
    g = 0.0
    for i in range(3):
        p = a[i] + t * b[i]
        gap = p - min(max(p, -h[i]), h[i])
        sq += gap * gap
        g += gap * b[i]
    return sq, g


@jit_no_alloc
def _segment_box(a: Point, b: Point, h: FloatArray) -> float:
    """Exact distance from the segment ``a + t b`` (box frame) to the box ``|x_i| <= h_i``.

    The knot walk of :func:`spp_service.model.geometry._segment_box_distance_local`:
    the squared distance is convex and piecewise quadratic in t, its half
    derivative g piecewise linear and non-decreasing, so the minimiser is an
    end or the root of g between the last knot with g <= 0 and the first
    with g > 0.
    """
    t_lo = -1.0
    g_lo = -math.inf
    t_hi = 2.0
    g_hi = math.inf
    for kn in range(8):
        if kn < 6:
            i = kn % 3
            if abs(b[i]) < _TINY:
                t = 0.0  # no face crossing along this axis: a harmless extra knot
            else:
                face = -h[i] if kn < 3 else h[i]
                t = _clamp01((face - a[i]) * (1.0 / b[i]))  # as the reference rounds
        else:
            t = float(kn - 6)
        g = _gap_along(a, b, h, t)[1]
        if g <= 0.0:
            t_lo = max(t_lo, t)
            g_lo = max(g_lo, g)
        else:
            t_hi = min(t_hi, t)
            g_hi = min(g_hi, g)
    if t_lo < 0.0:
        t = 0.0
    elif t_hi > 1.0:
        t = 1.0
    else:
        t = t_lo - g_lo * (t_hi - t_lo) / (g_hi - g_lo)
    return math.sqrt(_gap_along(a, b, h, t)[0])


@jit
def obstacle_table(obs_s: FloatArray, obs_e: FloatArray, obs_r: FloatArray) -> FloatArray:
    """The obstacle capsules (m,) column by column (7, m): the axis' start x, y, z, its
    direction (end - start) x, y, z, and the radius, as :func:`_capsule_clearance` reads
    them."""
    m = obs_s.shape[0]
    out = np.empty((7, m))
    for j in range(m):
        for d in range(3):
            out[d, j] = obs_s[j, d]
            out[3 + d, j] = obs_e[j, d] - obs_s[j, d]
        out[6, j] = obs_r[j]
    return out


@jit_inlined
def _capsule_clearance(
    sx: float,
    sy: float,
    sz: float,
    ex: float,
    ey: float,
    ez: float,
    radius: float,
    table: FloatArray,
    scratch: FloatArray,
    best: float,
) -> float:
    """``min(best, surface distance of one capsule to every obstacle capsule)``, exactly.

    ``table`` holds the obstacles (:func:`obstacle_table`), ``scratch`` (m,) is room for
    the pairs' distances. Every pair is solved, in one loop without branches that
    compiles to vector instructions (several pairs at a time), then the minimum is taken.
    That is faster than culling pairs by bounding spheres, whose unpredictable skips
    cost more than the pairs they saved.
    """
    dx, dy, dz = ex - sx, ey - sy, ez - sz
    m = table.shape[1]
    for j in range(m):
        sq = _segment_sq(
            sx,
            sy,
            sz,
            dx,
            dy,
            dz,
            table[0, j],
            table[1, j],
            table[2, j],
            table[3, j],
            table[4, j],
            table[5, j],
        )
        scratch[j] = (math.sqrt(sq) - table[6, j]) - radius
    for j in range(m):
        best = min(best, scratch[j])
    return best


@jit_inlined
def _box_clearance(
    p0: FloatArray,
    p1: FloatArray,
    radius: float,
    centers: FloatArray,
    halves: FloatArray,
    cos_yaw: FloatArray,
    sin_yaw: FloatArray,
    best: float,
) -> float:
    """``min(best, surface distance of the capsule p0-p1 to every box)``, exactly.

    The gap between the segment's bounding box and the box (in the box's
    frame) is a lower bound. A pair whose bound is already ``>= best`` cannot
    lower the minimum. A pair whose segment lies within the box's extent
    along two axes and clear of it along the third (an arm above a table, in
    its footprint) is at exactly that gap: the nearer end's distance to the
    face, the very number :func:`_segment_box` would give, bit for bit. Only
    the other pairs are solved by :func:`_segment_box`.
    """
    for j in range(centers.shape[0]):
        c, s = cos_yaw[j], sin_yaw[j]
        x0, y0 = p0[0] - centers[j, 0], p0[1] - centers[j, 1]
        dx, dy = p1[0] - p0[0], p1[1] - p0[1]
        a = (c * x0 + s * y0, c * y0 - s * x0, p0[2] - centers[j, 2])
        b = (c * dx + s * dy, c * dy - s * dx, p1[2] - p0[2])
        lower = 0.0
        within = 0
        for i in range(3):
            lo = min(a[i], a[i] + b[i])
            hi = max(a[i], a[i] + b[i])
            gap = max(max(lo - halves[j, i], -halves[j, i] - hi), 0.0)
            lower += gap * gap
            if lo >= -halves[j, i] and hi <= halves[j, i]:
                within += 1
        distance = math.sqrt(lower)
        if distance - radius >= best:
            continue
        if within < 2 or not lower > 0.0:
            distance = _segment_box(a, b, halves[j])
        best = min(best, distance - radius)
    return best


@jit_inlined
def _top_below(
    x: float,
    y: float,
    centers: FloatArray,
    halves: FloatArray,
    cos_yaw: FloatArray,
    sin_yaw: FloatArray,
    tops: FloatArray,
) -> float:
    """The highest top of the boxes whose footprint holds (x, y); -inf where none does."""
    top = -math.inf
    for j in range(centers.shape[0]):
        dx = x - centers[j, 0]
        dy = y - centers[j, 1]
        c, s = cos_yaw[j], sin_yaw[j]
        if abs(c * dx + s * dy) <= halves[j, 0] and abs(c * dy - s * dx) <= halves[j, 1]:
            top = max(top, tops[j])
    return top


@jit_inlined
def _raised(tops: FloatArray, table_top: float) -> bool:
    """Whether some box top (``tops``) stands above ``table_top``."""
    for j in range(tops.shape[0]):  # noqa: SIM110 - numba compiles no generator here
        if tops[j] > table_top:
            return True
    return False


@jit_inlined
def _score(
    p: FloatArray,
    q: FloatArray,
    c: int,
    radii: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    base: float,
    table: FloatArray,
    scratch: FloatArray,
    centers: FloatArray,
    halves: FloatArray,
    cos_yaw: FloatArray,
    sin_yaw: FloatArray,
    tops: FloatArray,
    table_top: float,
    raised: bool,
) -> tuple[float, bool]:
    """Clearance and validity of one configuration ``q[c]`` whose joint points are ``p``
    (6, 3); ``base`` is the base capsule's clearance (it never moves), ``table`` and
    ``scratch`` the obstacle capsules and room for their distances
    (:func:`_capsule_clearance`), ``raised`` whether some box top stands above
    ``table_top``. The per-row body of :func:`_evaluate`."""
    moving = math.inf
    for i in range(3):
        moving = _capsule_clearance(
            p[2 + i, 0],
            p[2 + i, 1],
            p[2 + i, 2],
            p[3 + i, 0],
            p[3 + i, 1],
            p[3 + i, 2],
            radii[1 + i],
            table,
            scratch,
            moving,
        )
    best = min(moving, base)
    for i in range(2):
        best = _box_clearance(
            p[2 + i], p[3 + i], radii[1 + i], centers, halves, cos_yaw, sin_yaw, best
        )
    ok = True
    for j in range(q.shape[1]):
        if not (q[c, j] >= lower[j] and q[c, j] <= upper[j]):
            ok = False
    for point in (5, 4):  # tool tip, wrist
        floor = table_top
        if raised:
            floor = max(
                table_top,
                _top_below(p[point, 0], p[point, 1], centers, halves, cos_yaw, sin_yaw, tops),
            )
        if not p[point, 2] >= floor:
            ok = False
    return best, ok


@jit_no_alloc
def _base_clearance(
    base_seg: FloatArray, radius: float, table: FloatArray, scratch: FloatArray
) -> float:
    """Clearance of the base capsule ``base_seg`` (2, 3) to the obstacle capsules."""
    return _capsule_clearance(
        base_seg[0, 0],
        base_seg[0, 1],
        base_seg[0, 2],
        base_seg[1, 0],
        base_seg[1, 1],
        base_seg[1, 2],
        radius,
        table,
        scratch,
        math.inf,
    )


@jit
def _evaluate(
    pts: FloatArray,
    q: FloatArray,
    radii: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    base_seg: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    centers: FloatArray,
    halves: FloatArray,
    cos_yaw: FloatArray,
    sin_yaw: FloatArray,
    tops: FloatArray,
    table_top: float,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Clearance (k,) and validity (k,) of the arm at joint points ``pts`` (k, 6, 3).

    The questions of :meth:`spp_service.model.scene.Scene.evaluate`: all four
    capsules (base, upper arm, forearm, tool; radii (4,)) against the
    obstacle capsules, upper arm and forearm against the boxes; joint limits
    ``lower <= q <= upper`` (q (k, 5); no columns: not checked) and tool tip
    and wrist above ``table_top`` and above the top of any box they are over.
    """
    k = pts.shape[0]
    clearance = np.empty(k)
    valid = np.empty(k, dtype=np.bool_)
    table = obstacle_table(obs_s, obs_e, obs_r)
    scratch = np.empty(obs_s.shape[0])
    base = _base_clearance(base_seg, radii[0], table, scratch)
    raised = _raised(tops, table_top)
    for c in range(k):
        clearance[c], valid[c] = _score(
            pts[c],
            q,
            c,
            radii,
            lower,
            upper,
            base,
            table,
            scratch,
            centers,
            halves,
            cos_yaw,
            sin_yaw,
            tops,
            table_top,
            raised,
        )
    return clearance, valid


# The entry points take a few packed arrays rather than a dozen: numba checks
# and unboxes every argument on each call, which would cost more than the
# distances of a tick. Layouts (pack_robot, pack_site, BoxSet.packed):
#   robot (44,): links (3, 6) row by row, r0 (6,), z0 (6,), radii (4,), lower (5,), upper (5,)
#   site (11,):  base (3,), yaw, table_top, base capsule start (3,) and end (3,)
#   boxes (nb, 9): centre (3,), half size (3,), cos yaw, sin yaw, top


def pack_robot(robot: RobotParams) -> FloatArray:
    """The robot's constants for the compiled entry points (layout above)."""
    links, r0, z0 = chain(robot)
    return np.concatenate(
        [
            links.reshape(-1),
            r0,
            z0,
            np.asarray(robot.radii_m, dtype=np.float64),
            np.asarray(robot.lower_rad, dtype=np.float64),
            np.asarray(robot.upper_rad, dtype=np.float64),
        ]
    )


def pack_site(
    base_m: FloatArray, yaw_rad: float, table_top_z_m: float, base_seg: FloatArray
) -> FloatArray:
    """Where the robot stands, for the compiled entry points (layout above)."""
    return np.concatenate([base_m, [yaw_rad, table_top_z_m], base_seg.reshape(-1)])


@jit
def evaluate_points(
    pts: FloatArray,
    q: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Clearance (k,) m and validity (k,) of the arm at joint points ``pts`` (k, 6, 3) and
    configurations ``q`` (k, 5) (no columns: limits not checked); packed layouts above."""
    return _evaluate(
        pts,
        q,
        robot[30:34],
        robot[34:39],
        robot[39:44],
        site[5:11].reshape((2, 3)),
        obs_s,
        obs_e,
        obs_r,
        boxes[:, 0:3],
        boxes[:, 3:6],
        boxes[:, 6],
        boxes[:, 7],
        boxes[:, 8],
        site[4],
    )


@jit
def evaluate(
    q: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """:func:`evaluate_points` of configurations q (k, 5), kinematics included."""
    pts = fk_points(q, site[0:3], site[3], robot)
    return evaluate_points(pts, q, robot, site, obs_s, obs_e, obs_r, boxes)


@jit
def pairwise_clearance(starts: FloatArray, ends: FloatArray, radii: FloatArray) -> FloatArray:
    """Surface distance (n, n) between every two of n robots, m (inf on the diagonal).

    ``starts``, ``ends`` (n, c, 3): each robot's c capsule axes, ``radii`` (c,).
    The simulator's question after every tick (:mod:`spp_service.sim.simulation`).
    """
    n, c = starts.shape[0], starts.shape[1]
    out = np.full((n, n), math.inf)
    for i in range(n):
        for j in range(i + 1, n):
            best = math.inf
            for a in range(c):
                for b in range(c):
                    d = _segment_distance(starts[i, a], ends[i, a], starts[j, b], ends[j, b])
                    best = min(best, d - radii[a] - radii[b])
            out[i, j] = best
            out[j, i] = best
    return out


# The candidate offsets of one tick in the plane basis (uF, uT), rows 1-4 for s = +1 and
# 5-8 for s = -1 (spp_service.planner.step's module docstring; its numpy path uses this
# table too). Row 8 repeats row 4: −ΔuF belongs to both local directions.
_DIAG = 1.0 / math.sqrt(2.0)
STEP_OFFSETS = np.array(
    [
        [1.0, 0.0],
        [_DIAG, _DIAG],
        [0.0, 1.0],
        [-_DIAG, _DIAG],
        [-1.0, 0.0],
        [_DIAG, -_DIAG],
        [0.0, -1.0],
        [-_DIAG, -_DIAG],
        [-1.0, 0.0],
    ]
)
STEP_OFFSETS.setflags(write=False)
STEP_GOAL, STEP_AROUND, STEP_DIRECTION_CHANGED, STEP_HOLD = 0, 1, 2, 3
"""What :func:`step` did: the behaviours of :class:`spp_service.planner.step.Behaviour`."""


def pack_subspace(
    origin: FloatArray, basis: FloatArray, goal: FloatArray, goal_x: FloatArray
) -> FloatArray:
    """An R-subspace for :func:`step`: origin (n,), basis rows (2, n), goal (n,), goal_x (2,)."""
    return np.concatenate([origin, basis.reshape(-1), goal, goal_x])


@jit_no_alloc
def qualifies(
    cands: FloatArray,
    idx: int,
    h: float,
    robot: FloatArray,
    site: FloatArray,
    boxes: FloatArray,
    table: FloatArray,
    scratch: FloatArray,
    base: float,
    pts: FloatArray,
    clearance: FloatArray,
    valid: NDArray[np.bool_],
    scored: NDArray[np.bool_],
) -> bool:
    """Whether candidate ``cands[idx]`` (of (k, 5)) may be moved to: clearance > h and valid.

    The candidate is scored on first asking, into ``clearance[idx]`` and
    ``valid[idx]`` (``scored`` says which rows are; ``pts`` (6, 3) is room for
    its joint points, ``table`` the obstacle capsules, :func:`obstacle_table`,
    ``scratch`` room for their distances, and ``base`` the base capsule's
    clearance, :func:`base_clearance`). A step asks in its order of preference and stops
    at the first yes, so a tick mostly scores one candidate; every score is
    the one :func:`evaluate` gives that row.
    """
    if not scored[idx]:
        _fk_one(
            cands[idx],
            site[0],
            site[1],
            site[2],
            site[3],
            robot,
            pts,
        )
        tops = boxes[:, 8]
        clearance[idx], valid[idx] = _score(
            pts,
            cands,
            idx,
            robot[30:34],
            robot[34:39],
            robot[39:44],
            base,
            table,
            scratch,
            boxes[:, 0:3],
            boxes[:, 3:6],
            boxes[:, 6],
            boxes[:, 7],
            tops,
            site[4],
            _raised(tops, site[4]),
        )
        scored[idx] = True
    return bool(valid[idx] and clearance[idx] > h)


@jit_no_alloc
def base_clearance(
    robot: FloatArray, site: FloatArray, table: FloatArray, scratch: FloatArray
) -> float:
    """Clearance of the robot's base capsule (it never moves) to the obstacle capsules
    ``table`` (:func:`obstacle_table`; ``scratch`` (m,) is room for their distances)."""
    return _base_clearance(site[5:11].reshape((2, 3)), robot[30], table, scratch)


CANDIDATES = STEP_OFFSETS.shape[0] + 1
"""Rows a step evaluates: the moves of both local directions, then q itself (HOLD)."""


@jit
def scoring_of(
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
) -> Any:
    """The arguments of :func:`qualifies` after ``h`` for one scene and one step's
    :data:`CANDIDATES`: the robot, its site and the boxes, the obstacle capsules
    (:func:`obstacle_table`) and room for their distances, the base capsule's clearance,
    room for joint points, then the scores ``clearance`` (index :data:`SCORED_CLEARANCE`),
    ``valid`` and ``scored`` (index :data:`SCORED_ROWS`; none scored yet: clear it to
    score new candidates)."""
    table = obstacle_table(obs_s, obs_e, obs_r)
    scratch = np.empty(obs_s.shape[0])
    base = base_clearance(robot, site, table, scratch)
    clearance = np.empty(CANDIDATES)
    valid = np.empty(CANDIDATES, dtype=np.bool_)
    scored = np.zeros(CANDIDATES, dtype=np.bool_)
    pts = np.empty((6, 3))
    return (robot, site, boxes, table, scratch, base, pts, clearance, valid, scored)


SCORED_CLEARANCE, SCORED_ROWS = 7, 9
"""Where :func:`scoring_of` keeps the candidates' clearances and which rows are scored."""


@jit_no_alloc
def candidates(q: FloatArray, subspace: FloatArray, delta: float, cands: FloatArray) -> bool:
    """A step's candidates from q (n,) inside ``subspace`` (:func:`pack_subspace`).

    Fills the first n columns of ``cands`` (:data:`CANDIDATES`, n or more; the others
    are left as they are) with the moves of
    :mod:`spp_service.planner.step` (``ΔuF``, the diagonals scaled to Δ,
    ``Δ s uT``, ``−ΔuF``, for s = +1 in rows 1-4 and s = −1 in rows 5-8),
    the goal itself in row 0 when it is within Δ, and q in the last row.
    The arithmetic is the numpy reference's, scalar by scalar in its order,
    so the candidates are the same bit for bit. Returns whether the goal is
    within Δ.
    """
    n = q.shape[0]
    origin = subspace[0:n]
    u1 = subspace[n : 2 * n]
    u2 = subspace[2 * n : 3 * n]
    goal = subspace[3 * n : 4 * n]
    gx0, gx1 = subspace[4 * n], subspace[4 * n + 1]
    x0 = 0.0
    x1 = 0.0
    for j in range(n):
        d = q[j] - origin[j]
        x0 += d * u1[j]
        x1 += d * u2[j]
    t0, t1 = gx0 - x0, gx1 - x1
    dist = math.sqrt(t0 * t0 + t1 * t1)
    f0, f1 = (t0 / dist, t1 / dist) if dist > 1e-12 else (1.0, 0.0)
    rows = STEP_OFFSETS.shape[0]
    gap2 = 0.0
    for j in range(n):
        uf = f0 * u1[j] + f1 * u2[j]  # towards the goal, in joint space
        ut = -f1 * u1[j] + f0 * u2[j]  # its normal in the plane
        for r in range(rows):
            cands[r, j] = q[j] + delta * (STEP_OFFSETS[r, 0] * uf + STEP_OFFSETS[r, 1] * ut)
        cands[rows, j] = q[j]
        gap2 += (goal[j] - q[j]) * (goal[j] - q[j])
    within = gap2 <= delta * delta
    if within:
        for j in range(n):
            cands[0, j] = goal[j]
    return within


@jit_no_alloc
def choose(cands: FloatArray, local_direction: int, h: float, scoring: Any) -> tuple[int, int, int]:
    """The behaviour of a step over its ``cands`` (5-DoF rows, :func:`candidates`).

    The first candidate that qualifies (:func:`qualifies`, with ``scoring``
    its arguments after ``h``) in the order of the local direction, then of
    the other one; none: HOLD at q, the last row. Returns ``(behaviour,
    row, local direction)``, behaviour one of ``STEP_*``; the row is scored.
    """
    for attempt in range(2):
        direction = local_direction if attempt == 0 else -local_direction
        for rank in range(5):
            idx = 0 if rank == 0 else (rank if direction == 1 else rank + 4)
            if qualifies(cands, idx, h, *scoring):
                if attempt == 1:
                    return STEP_DIRECTION_CHANGED, idx, direction
                return (STEP_GOAL if rank == 0 else STEP_AROUND), idx, direction
    hold = cands.shape[0] - 1
    qualifies(cands, hold, h, *scoring)
    return STEP_HOLD, hold, local_direction


@jit
def step(
    q: FloatArray,
    subspace: FloatArray,
    local_direction: int,
    delta: float,
    h: float,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
) -> tuple[int, float, int, bool, FloatArray]:
    """One reactive step from q (5,) inside ``subspace`` (:func:`pack_subspace`), compiled whole.

    The algorithm of :func:`spp_service.planner.step.plan_step`: the
    :func:`candidates` of both local directions and q itself, and the first
    that qualifies (clearance > h and valid) in the order of the local
    direction, then of the other one (:func:`choose`). Candidates are scored
    as they are asked: the decision and the scores are those of the batched
    evaluation. Returns ``(behaviour, clearance, local direction, arrived,
    q_next)`` with behaviour one of ``STEP_*``.
    """
    cands = np.empty((CANDIDATES, q.shape[0]))
    within = candidates(q, subspace, delta, cands)
    scoring = scoring_of(robot, site, obs_s, obs_e, obs_r, boxes)
    behaviour, idx, direction = choose(cands, local_direction, h, scoring)
    arrived = within and idx == 0
    return (
        behaviour,
        float(scoring[SCORED_CLEARANCE][idx]),
        direction,
        arrived,
        cands[idx].copy(),
    )


@jit_no_alloc
def _closest_parameters(
    a0: FloatArray, a1: FloatArray, b0: FloatArray, b1: FloatArray
) -> tuple[float, float]:
    """Parameters (s, t) in [0, 1] of the closest points of segments a0-a1 and b0-b1, with
    the degenerate cases of :func:`spp_service.sim.potential_fields._closest_parameters`."""
    a = e = f = c = b = 0.0
    for i in range(3):
        d1 = a1[i] - a0[i]
        d2 = b1[i] - b0[i]
        r = a0[i] - b0[i]
        a += d1 * d1
        e += d2 * d2
        f += d2 * r
        c += d1 * r
        b += d1 * d2
    point_a = a <= 1e-12
    point_b = e <= 1e-12
    safe_a = 1.0 if point_a else a
    safe_e = 1.0 if point_b else e
    denom = a * e - b * b
    s_gen = _clamp01((b * f - c * e) / denom) if denom > 1e-12 else 0.0
    t_gen = (b * s_gen + f) / safe_e
    if t_gen < 0.0:
        s_gen = _clamp01(-c / safe_a)
    elif t_gen > 1.0:
        s_gen = _clamp01((b - c) / safe_a)
    t_gen = _clamp01(t_gen)
    if point_a:
        return 0.0, (0.0 if point_b else _clamp01(f / safe_e))
    if point_b:
        return _clamp01(-c / safe_a), 0.0
    return s_gen, t_gen


@jit_no_alloc
def _firas(rho: float, eta: float, rho0: float, rho_min: float) -> tuple[float, float]:
    """Khatib's FIRAS potential and force magnitude at surface distance rho (0 beyond rho0)."""
    if not rho < rho0:
        return 0.0, 0.0
    rho_c = max(rho, rho_min)
    gap = 1.0 / rho_c - 1.0 / rho0
    return 0.5 * eta * gap * gap, eta * gap / (rho_c * rho_c)


@jit_no_alloc
def _segment_box_distance(p0: FloatArray, p1: FloatArray, box: FloatArray) -> float:
    """Exact distance from the segment p0-p1 to one packed box (centre, half size, yaw)."""
    c, s = box[6], box[7]
    x0, y0 = p0[0] - box[0], p0[1] - box[1]
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    a = (c * x0 + s * y0, c * y0 - s * x0, p0[2] - box[2])
    b = (c * dx + s * dy, c * dy - s * dx, p1[2] - p0[2])
    return _segment_box(a, b, box[3:6])


@jit
def central_gradient(
    q: FloatArray,
    goal: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    tables: FloatArray,
    field: FloatArray,
    operational: bool,
) -> FloatArray:
    """dU/dq (5,) of one robot's terms of the centralised potential field, compiled.

    The computation of :func:`spp_service.sim.potential_fields._central_gradient`
    (its reference; the formulas are in that module's docstring): Jacobians by
    forward differences of the kinematics, the operational (or joint) well,
    FIRAS repulsion between the robot's moving capsules and the obstacle
    capsules at their closest points, and the tables' potential on the upper
    arm and forearm, differentiated numerically where a table is near.
    ``tables`` (nb, 9) packed boxes; ``field`` = (eta, rho0, k_att, k_op,
    jac_eps, rho_min, table_skip_margin[, k_elbow]): the operational well
    pulls wrist and tool tip with ``k_op`` and the elbow with ``k_elbow``
    (0 or absent: the elbow is not in the well).
    """
    eta, rho0, k_att, k_op = field[0], field[1], field[2], field[3]
    eps, rho_min, skip_margin = field[4], field[5], field[6]
    n = q.shape[0]
    radii = robot[30:34]
    pts = np.empty((n + 2, 6, 3))
    config = np.empty(n)
    for c in range(n + 2):
        for j in range(n):
            config[j] = goal[j] if c == n + 1 else q[j]
        if 1 <= c <= n:
            config[c - 1] += eps
        _fk_one(config, site[0], site[1], site[2], site[3], robot, pts[c])
    p0 = pts[0]
    jac = np.empty((n, 6, 3))
    for j in range(n):
        for k in range(6):
            for i in range(3):
                jac[j, k, i] = (pts[1 + j, k, i] - p0[k, i]) / eps
    grad = np.zeros(n)
    if operational:
        k_elbow = field[7] if field.shape[0] > 7 else 0.0
        for k in (3, 4, 5):  # elbow (with its gain, 0: not in the well), wrist, tool tip
            gain = k_elbow if k == 3 else k_op
            if gain == 0.0:
                continue
            for j in range(n):
                acc = 0.0
                for i in range(3):
                    acc += jac[j, k, i] * (p0[k, i] - pts[n + 1, k, i])
                grad[j] += gain * acc
        grad[4] += k_att * (q[4] - goal[4])
    else:
        for j in range(n):
            grad[j] += k_att * (q[j] - goal[j])
    for c in range(3):  # upper arm, forearm, tool: joint points (2, 3), (3, 4), (4, 5)
        i0, i1 = 2 + c, 3 + c
        for m in range(obs_s.shape[0]):
            s, t = _closest_parameters(p0[i0], p0[i1], obs_s[m], obs_e[m])
            diff = np.empty(3)
            dist2 = 0.0
            for i in range(3):
                on_a = p0[i0, i] + s * (p0[i1, i] - p0[i0, i])
                on_b = obs_s[m, i] + t * (obs_e[m, i] - obs_s[m, i])
                diff[i] = on_a - on_b
                dist2 += diff[i] * diff[i]
            dist = math.sqrt(dist2)
            force = _firas(dist - obs_r[m] - radii[c + 1], eta, rho0, rho_min)[1]
            if force == 0.0:
                continue
            scale = dist if dist > 0.0 else 1.0
            for j in range(n):
                acc = 0.0
                for i in range(3):
                    point = (1.0 - s) * jac[j, i0, i] + s * jac[j, i1, i]
                    acc += point * (diff[i] / scale)
                grad[j] -= force * acc
    nb = tables.shape[0]
    if nb:
        near = math.inf
        for c in range(2):  # upper arm, forearm
            for b in range(nb):
                d = _segment_box_distance(p0[2 + c], p0[3 + c], tables[b]) - radii[1 + c]
                near = min(near, d)
        if near < rho0 + skip_margin:
            total = np.zeros(n + 1)
            for k in range(n + 1):
                for c in range(2):
                    for b in range(nb):
                        d = _segment_box_distance(pts[k, 2 + c], pts[k, 3 + c], tables[b])
                        total[k] += _firas(d - radii[1 + c], eta, rho0, rho_min)[0]
            for j in range(n):
                grad[j] += (total[1 + j] - total[0]) / eps
    return grad


@jit
def point_repulsion(
    q: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    point_radii: FloatArray,
    field: FloatArray,
) -> tuple[FloatArray, float]:
    """The per-robot field's repulsion J^T F (5,) and the smallest ρ (m), compiled.

    The computation of :func:`spp_service.sim.potential_fields.repulsive_step`
    (its reference): seven points on the links (S, the middle of S-E, E, the
    middle of E-W, W, the middle of W-T, T; radii ``point_radii`` (7,)), each
    pushed away from the closest point of every obstacle capsule axis by
    Khatib's FIRAS force, mapped to the joints with the points' Jacobians by
    forward differences. ``field`` as for :func:`central_gradient`. No
    obstacles: zeros and inf.
    """
    eta, rho0 = field[0], field[1]
    eps, rho_min = field[4], field[5]
    n = q.shape[0]
    m = obs_s.shape[0]
    step = np.zeros(n)
    if m == 0:
        return step, math.inf
    joints = np.empty((n + 1, 6, 3))
    points = np.empty((n + 1, 7, 3))
    config = np.empty(n)
    for c in range(n + 1):
        for j in range(n):
            config[j] = q[j]
        if c >= 1:
            config[c - 1] += eps
        _fk_one(config, site[0], site[1], site[2], site[3], robot, joints[c])
        for i in range(3):
            for k in range(4):  # S, E, W, T are joint points 2..5
                points[c, 2 * k, i] = joints[c, 2 + k, i]
            for k in range(3):
                points[c, 2 * k + 1, i] = 0.5 * (joints[c, 2 + k, i] + joints[c, 3 + k, i])
    lowest = math.inf
    force = np.zeros((7, 3))
    for p in range(7):
        for o in range(m):
            seg_len2 = 0.0
            proj = 0.0
            for i in range(3):
                d = obs_e[o, i] - obs_s[o, i]
                seg_len2 += d * d
                proj += (points[0, p, i] - obs_s[o, i]) * d
            t = _clamp01(proj / (seg_len2 if seg_len2 > 0 else 1.0))
            diff = np.empty(3)
            dist2 = 0.0
            for i in range(3):
                diff[i] = points[0, p, i] - (obs_s[o, i] + t * (obs_e[o, i] - obs_s[o, i]))
                dist2 += diff[i] * diff[i]
            dist = math.sqrt(dist2)
            rho = dist - obs_r[o] - point_radii[p]
            lowest = min(lowest, rho)
            magnitude = _firas(rho, eta, rho0, rho_min)[1]
            if magnitude == 0.0:
                continue
            scale = dist if dist > 0.0 else 1.0
            for i in range(3):
                force[p, i] += magnitude * (diff[i] / scale)
    for j in range(n):
        acc = 0.0
        for p in range(7):
            for i in range(3):
                acc += (points[1 + j, p, i] - points[0, p, i]) / eps * force[p, i]
        step[j] = acc
    return step, lowest


@jit
def forearm_field(
    starts: FloatArray,
    ends: FloatArray,
    radii: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    ceiling: float,
) -> FloatArray:
    """``min(ceiling, clearance)`` of two capsules per grid node to the obstacle capsules.

    ``starts``, ``ends`` (N, n3, 2, 3): forearm and tool of the nodes of N
    (q1, q2) cells and n3 elbow angles, ``radii`` (2,); returns (N, n3)
    metres. Both capsules stay within their total length of the elbow
    ``starts[n, 0, 0]``, so an obstacle farther than that from the elbow
    (plus radii and ``ceiling``) is skipped for the whole cell.
    """
    n, n3 = starts.shape[0], starts.shape[1]
    out = np.full((n, n3), ceiling)
    if n == 0:
        return out
    reach = 0.0
    for d in range(3):
        reach += (ends[0, 0, 1, d] - starts[0, 0, 0, d]) ** 2
    reach = math.sqrt(reach) + max(radii[0], radii[1])
    for c in range(n):
        ex, ey, ez = starts[c, 0, 0, 0], starts[c, 0, 0, 1], starts[c, 0, 0, 2]
        for j in range(obs_s.shape[0]):
            ox, oy, oz = obs_s[j, 0], obs_s[j, 1], obs_s[j, 2]
            dx, dy, dz = obs_e[j, 0] - ox, obs_e[j, 1] - oy, obs_e[j, 2] - oz
            d_elbow = math.sqrt(_segment_sq(ex, ey, ez, 0.0, 0.0, 0.0, ox, oy, oz, dx, dy, dz))
            if d_elbow - reach - obs_r[j] >= ceiling:
                continue
            for k in range(n3):
                for a in range(2):
                    axis = _segment_distance(starts[c, k, a], ends[c, k, a], obs_s[j], obs_e[j])
                    out[c, k] = min(out[c, k], axis - radii[a] - obs_r[j])
    return out


#: The parts of :func:`warm_up`, each compiled on its own (``make`` runs them side by side).
WARM_UP_PARTS = ("evaluation", "step")


def warm_up(parts: Sequence[str] = WARM_UP_PARTS) -> None:
    """Compile (or load from the cache) the entry points, with inputs of the real types.

    ``parts``: "evaluation" (candidate scoring, capsules, clearances, the
    potential fields) and "step" (the on-line step); both by default.
    numba compiles one specialisation per combination of argument types, a
    read-only array being another type than a writable one: the inputs here
    are flagged as the callers' are (the packed robot, the packed subspace,
    the field's constants and the link points' radii are read-only,
    everything else is writable).
    ``make .venv/.compiled`` runs this once, so that no service start and no
    test pays the compilation.
    """
    from spp_service.model.geometry import BoxSet

    unknown = set(parts) - set(WARM_UP_PARTS)
    if unknown:
        raise ValueError(f"warm-up parts {sorted(unknown)}: known are {WARM_UP_PARTS}")

    def frozen(arr: FloatArray) -> FloatArray:
        arr.setflags(write=False)
        return arr

    robot = frozen(pack_robot(RobotParams()))
    q = np.zeros((2, 5))
    obs = np.zeros((1, 3))
    seg = np.zeros((2, 3))
    boxes = BoxSet([]).packed
    site = pack_site(np.zeros(3), 0.0, 0.0, seg)
    if "step" in parts:
        subspace = frozen(pack_subspace(np.zeros(5), np.eye(2, 5), np.zeros(5), np.zeros(2)))
        step(np.zeros(5), subspace, 1, 0.1, 0.1, robot, site, obs, obs, np.zeros(1), boxes)
    if "evaluation" not in parts:
        return
    evaluate(q, robot, site, obs, obs, np.zeros(1), boxes)
    evaluate_points(np.zeros((2, 6, 3)), q, robot, site, obs, obs, np.zeros(1), boxes)
    robot_capsules(np.zeros((1, 3)), np.zeros(1), np.zeros((1, 2, 5)), robot)
    segment_distances(seg, seg, seg, seg)
    pairwise_clearance(np.zeros((2, 4, 3)), np.ones((2, 4, 3)), np.zeros(4))
    field = frozen(np.array([1e-4, 0.2, 0.3, 1.0, 1e-6, 1e-3, 1e-3, 0.0]))
    for operational in (True, False):
        central_gradient(
            np.zeros(5), np.ones(5), robot, site, obs, obs, np.zeros(1), boxes, field, operational
        )
    point_repulsion(np.zeros(5), robot, site, obs, obs, np.zeros(1), frozen(np.zeros(7)), field)
    forearm_field(
        np.zeros((1, 1, 2, 3)), np.zeros((1, 1, 2, 3)), np.zeros(2), obs, obs, np.zeros(1), 1.0
    )


if __name__ == "__main__":
    # Compile the package's module, not this script's copy of it (``python -m`` runs a
    # second module named __main__): numba's cache records the module of each entry.
    from spp_service.model import compiled as _package_module

    _package_module.warm_up()
