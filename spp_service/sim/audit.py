"""Continuous safety audit of a trace: capsule overlaps along the interpolated motion.

The audit is deliberately independent of the planner and of
``spp_service.model``: it rebuilds the capsules from the trace header alone
(forward kinematics of docs/design.md §2, written out again here) and measures
segment distances with its own closed-form routine, so a bug in the core's
geometry cannot hide itself. It answers one question: between consecutive
trace lines, where every robot moves linearly in joint space (docs/design.md §10),
does any capsule of one robot ever overlap a capsule of another robot or a
static box of the cell?

Method: conservative swept bounds with adaptive refinement, so the answer
holds for the *continuous* motion, not only at samples.

* Speed bound. With joints linear in time, a point of the arm moves at most
  ``M = sum_j |dq_j| * l_j`` metres over an interval, where ``l_j`` bounds the
  distance of any arm point from joint j's axis: ``l_1 = a1+a2+a3+lt``
  (waist), ``l_2 = a2+a3+lt`` (shoulder), ``l_3 = a3+lt`` (elbow), ``l_4 = lt``
  (wrist pitch), ``l_5 = 0`` (wrist roll changes no shape). The distance
  between two moving capsule sets is Lipschitz in time with constant
  ``M_a + M_b`` (per interval length), so over an interval with end distances
  ``d0`` and ``d1`` the distance never drops below
  ``(d0 + d1 - (M_a + M_b)) / 2``.
* Refinement. Intervals whose bound is not positive are split into
  ``split`` equal parts and re-examined, until the sub-interval motion bound is
  below ``resolution_m``. A sub-sample with a negative distance is an overlap;
  an interval still unproven at the finest level is counted as
  ``uncertified`` (its true minimum lies within ``resolution_m / 2`` of zero).

Counting: ``overlaps`` is the number of (tick interval, pair) with an overlap,
where a pair is two robots or a robot and a box. Every clean interval is
certified, so ``overlaps == 0 and uncertified == 0`` proves the trace
collision-free under the capsule model.

Boxes: every capsule of every robot is checked against every box of the
header (the cell's tables), with the exact segment–box distance.

Far pairs: a ball around each robot's shoulder holds its capsules in every
posture, which bounds a pair's distance from below for the whole trace. A
pair whose bound, less half its largest motion bound, is positive never
overlaps and is never refined; it is measured only where that bound does not
show it above the report's smallest distances (:data:`SKIP_FAR_PAIRS`), so
the report is the same as with every pair measured.

The distances run compiled (numba, this module's own kernels, not the model's):
the same routines in the same arithmetic order as their numpy versions, which
stay as the reference (:data:`COMPILED_BOX_DISTANCE`); the results are the
same bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.sim.trace import Trace, TraceBox, TraceHeader, TraceRobot

Array = NDArray[np.float64]

_EPS = 1e-30  # squared segment length below which a segment is a point (m²)
_PARALLEL = 1e-12  # relative size of a·e − b² below which two segments count as parallel


@dataclass(frozen=True)
class AuditEvent:
    """One overlapping (or unproven) pair in one tick interval [k, k+1]."""

    k: int
    a: str
    b: str  # a robot id, or "box<i>"
    min_distance_m: float
    certified: bool  # False: neither an overlap nor proven clear at the finest level


@dataclass(frozen=True)
class AuditReport:
    """Result of :func:`audit_trace`.

    ``min_distance_m``: smallest sampled surface distance over all pairs (m),
    ``min_robot_distance_m`` the same over robot–robot pairs only,
    ``min_box_distance_m`` over robot–box pairs only (inf where there are none);
    ``tool_contacts`` counts (interval, robot, box) where the tool capsule
    touches a box (picking; not an overlap), ``min_tool_box_distance_m`` the
    smallest tool-to-box distance (None and inf: not audited,
    ``check_tool_contacts=False``);
    ``min_lower_bound_m``: the certified lower bound of the distance over the
    whole continuous motion. ``events`` lists at most ``max_events`` entries.
    """

    intervals: int
    pairs: int
    overlaps: int
    uncertified: int
    min_distance_m: float
    min_lower_bound_m: float
    samples: int
    min_robot_distance_m: float = float("inf")
    min_box_distance_m: float = float("inf")
    tool_contacts: int | None = 0
    min_tool_box_distance_m: float = float("inf")
    events: tuple[AuditEvent, ...] = field(default=())

    @property
    def clean(self) -> bool:
        return self.overlaps == 0 and self.uncertified == 0


def forward_points(robot: TraceRobot, q: Array) -> Array:
    """Joint points b, B, S, E, W, T of docs/design.md §2 for q (..., 5) -> (..., 6, 3), metres."""
    q = np.asarray(q, dtype=np.float64)
    base = np.asarray(robot.base_m, dtype=np.float64)
    heading = robot.yaw_rad + q[..., 0]
    hx, hy = np.cos(heading), np.sin(heading)
    th2 = q[..., 1]
    if robot.angles == "absolute":
        # each joint is its link's elevation (the header's "angles", docs/design.md §10)
        th3 = q[..., 2]
        th4 = q[..., 3]
    else:
        th3 = th2 + q[..., 2]
        th4 = th3 + q[..., 3]
    # Horizontal distance along the heading and height, per point.
    r_s = robot.a1_m * np.ones_like(th2)
    z_s = robot.d1_m * np.ones_like(th2)
    r_e = r_s + robot.a2_m * np.cos(th2)
    z_e = z_s + robot.a2_m * np.sin(th2)
    r_w = r_e + robot.a3_m * np.cos(th3)
    z_w = z_e + robot.a3_m * np.sin(th3)
    r_t = r_w + robot.lt_m * np.cos(th4)
    z_t = z_w + robot.lt_m * np.sin(th4)
    zeros = np.zeros_like(th2)
    radial = np.stack([zeros, zeros, r_s, r_e, r_w, r_t], axis=-1)
    height = np.stack([zeros, z_s, z_s, z_e, z_w, z_t], axis=-1)
    out = np.empty((*q.shape[:-1], 6, 3))
    out[..., 0] = base[0] + radial * hx[..., None]
    out[..., 1] = base[1] + radial * hy[..., None]
    out[..., 2] = base[2] + height
    return out


def _segments(robot: TraceRobot, q: Array) -> tuple[Array, Array]:
    """Capsule axes (..., 4, 3), starts and ends: base b-B, upper arm S-E, forearm E-W, tool W-T."""
    p = forward_points(robot, q)
    # C order, as the compiled distances take them (every pair of the robot shares them)
    return (
        np.ascontiguousarray(p[..., [0, 2, 3, 4], :]),
        np.ascontiguousarray(p[..., [1, 3, 4, 5], :]),
    )


def segment_distance(p0: Array, p1: Array, q0: Array, q1: Array) -> Array:
    """Exact distance between segments p0-p1 and q0-q1 (broadcast over (..., 3)), metres.

    The squared distance is a convex quadratic in the two segment parameters
    (s, t) on the unit square, so its minimum is the interior stationary
    point when that lies inside, else on an edge, where it is a clamped
    point-to-segment projection. All five candidates are evaluated and the
    smallest distance taken, measured between the actual points (no
    expanded quadratic), so the result is exact to rounding also for
    parallel, touching and zero-length segments.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    inv_a = np.where(a > _EPS, 1.0 / np.where(a > _EPS, a, 1.0), 0.0)
    inv_e = np.where(e > _EPS, 1.0 / np.where(e > _EPS, e, 1.0), 0.0)
    denom = a * e - b * b
    interior_ok = denom > _PARALLEL * a * e
    # a denominator near the smallest float overflows: its si/ti are then not
    # finite and fail the ``inside`` test below, so the endpoint candidates decide
    with np.errstate(over="ignore", invalid="ignore"):
        inv_d = np.where(interior_ok, 1.0 / np.where(interior_ok, denom, 1.0), 0.0)
        si = (b * f - c * e) * inv_d
        ti = (a * f - b * c) * inv_d
    inside = interior_ok & (si >= 0) & (si <= 1) & (ti >= 0) & (ti <= 1)
    zero, one = np.zeros_like(a), np.ones_like(a)
    candidates = (
        (zero, np.clip(f * inv_e, 0.0, 1.0)),  # p0 onto q
        (one, np.clip((f + b) * inv_e, 0.0, 1.0)),  # p1 onto q
        (np.clip(-c * inv_a, 0.0, 1.0), zero),  # q0 onto p
        (np.clip((b - c) * inv_a, 0.0, 1.0), one),  # q1 onto p
        (np.where(inside, si, 0.0), np.where(inside, ti, 0.0)),  # interior (or a repeat)
    )
    best = None
    for s_, t_ in candidates:
        diff = r + s_[..., None] * d1 - t_[..., None] * d2
        dist = np.sqrt(np.einsum("...i,...i->...", diff, diff))
        best = dist if best is None else np.minimum(best, dist)
    assert best is not None
    out: Array = best
    return out


def segment_box_distance(p0: Array, p1: Array, box: TraceBox) -> Array:
    """Distance from segments p0-p1 (..., 3) to a solid upright box, m (0 when touching or
    inside); exact to rounding.

    In the box's frame the point ``a + t b`` (t in [0, 1]) lies outside the
    box along axis i by ``g_i(t) = max(|a_i + t b_i| - h_i, 0)``. The squared
    distance, the sum of ``g_i²``, is convex and piecewise quadratic in t: its
    knots are the six face crossings ``a_i + t b_i = ±h_i``. Between two knots
    every ``g_i`` is either 0 or one linear function, so the minimum of each
    piece is its stationary point clipped to the piece, and the distance is
    the smallest of the seven pieces' minima.
    """
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    center = np.asarray(box.center_m)
    half = 0.5 * np.asarray(box.size_m)

    def to_box(p: Array) -> Array:
        d = p - center
        return np.stack(
            [c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1
        )

    a_all = to_box(np.asarray(p0, dtype=np.float64))
    b_all = to_box(np.asarray(p1, dtype=np.float64)) - a_all
    shape = np.broadcast_shapes(a_all.shape, b_all.shape)
    a_flat = np.broadcast_to(a_all, shape).reshape(-1, 3)
    b_flat = np.broadcast_to(b_all, shape).reshape(-1, 3)
    out = np.empty(a_flat.shape[0])
    if COMPILED_BOX_DISTANCE:
        _compiled_box_distance(
            np.ascontiguousarray(a_flat), np.ascontiguousarray(b_flat), half, out
        )
    else:
        for lo in range(0, a_flat.shape[0], _BOX_CHUNK):  # chunks that stay in cache
            chunk = slice(lo, lo + _BOX_CHUNK)
            out[chunk] = _local_box_distance(a_flat[chunk], b_flat[chunk], half)
    result: Array = out.reshape(shape[:-1])
    return result


COMPILED_BOX_DISTANCE = True
"""Whether the audit's distances run compiled — :func:`segment_box_distance` through
:func:`_compiled_box_distance`, a robot pair's through :func:`_compiled_pair_distance`
(``False``: the numpy routines :func:`_local_box_distance` and :func:`segment_distance`,
the references they are held to)."""


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _box_knot(face: float, a: float, b: float) -> float:
    """Where ``a + t b`` crosses the face plane at ``face``, clipped to [0, 1] (0: never)."""
    c = (face - a) / b
    return min(max(c, 0.0), 1.0) if math.isfinite(c) else 0.0


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sort6(
    k0: float, k1: float, k2: float, k3: float, k4: float, k5: float
) -> tuple[float, float, float, float, float, float]:
    """Six numbers in ascending order: an optimal sorting network of 12 comparators
    (Knuth, TAOCP 5.3.4)."""
    k1, k2 = min(k1, k2), max(k1, k2)
    k4, k5 = min(k4, k5), max(k4, k5)
    k0, k2 = min(k0, k2), max(k0, k2)
    k3, k5 = min(k3, k5), max(k3, k5)
    k0, k1 = min(k0, k1), max(k0, k1)
    k3, k4 = min(k3, k4), max(k3, k4)
    k1, k4 = min(k1, k4), max(k1, k4)
    k0, k3 = min(k0, k3), max(k0, k3)
    k2, k5 = min(k2, k5), max(k2, k5)
    k1, k3 = min(k1, k3), max(k1, k3)
    k2, k4 = min(k2, k4), max(k2, k4)
    k2, k3 = min(k2, k3), max(k2, k3)
    return k0, k1, k2, k3, k4, k5


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _box_piece(
    lo: float,
    hi: float,
    a0: float,
    a1: float,
    a2: float,
    b0: float,
    b1: float,
    b2: float,
    h0: float,
    h1: float,
    h2: float,
) -> float:
    """The smallest squared distance to the box on the piece [lo, hi] of ``a + t b``."""
    middle_t = 0.5 * (lo + hi)
    m0 = a0 + middle_t * b0
    m1 = a1 + middle_t * b1
    m2 = a2 + middle_t * b2
    s0 = (1.0 if m0 > h0 else 0.0) - (1.0 if m0 < -h0 else 0.0)
    s1 = (1.0 if m1 > h1 else 0.0) - (1.0 if m1 < -h1 else 0.0)
    s2 = (1.0 if m2 > h2 else 0.0) - (1.0 if m2 < -h2 else 0.0)
    al0 = s0 * a0 - abs(s0) * h0
    al1 = s1 * a1 - abs(s1) * h1
    al2 = s2 * a2 - abs(s2) * h2
    be0 = s0 * b0
    be1 = s1 * b1
    be2 = s2 * b2
    bb = (be0 * be0 + be2 * be2) + be1 * be1
    t = -((al0 * be0 + al2 * be2) + al1 * be1) / bb if bb > 0.0 else lo
    t = min(max(t, lo), hi)
    g0 = al0 + be0 * t
    g1 = al1 + be1 * t
    g2 = al2 + be2 * t
    return (g0 * g0 + g2 * g2) + g1 * g1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _box_distance_xyz(
    a0: float,
    a1: float,
    a2: float,
    b0: float,
    b1: float,
    b2: float,
    h0: float,
    h1: float,
    h2: float,
) -> float:
    """The distance of the segment ``a + t b`` (t in [0, 1], the box's frame) to the box of
    half sizes ``h`` (:func:`_compiled_box_distance`), m."""
    k0 = _box_knot(-h0, a0, b0)
    k1 = _box_knot(-h1, a1, b1)
    k2 = _box_knot(-h2, a2, b2)
    k3 = _box_knot(h0, a0, b0)
    k4 = _box_knot(h1, a1, b1)
    k5 = _box_knot(h2, a2, b2)
    k0, k1, k2, k3, k4, k5 = _sort6(k0, k1, k2, k3, k4, k5)
    best = np.inf  # the smallest squared distance of the seven pieces, in order
    squared = _box_piece(0.0, k0, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k0, k1, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k1, k2, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k2, k3, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k3, k4, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k4, k5, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    squared = _box_piece(k5, 1.0, a0, a1, a2, b0, b1, b2, h0, h1, h2)
    if squared < best:
        best = squared
    return math.sqrt(best)


@njit(cache=True, nogil=True, error_model="numpy")
def _compiled_box_distance(a: Array, b: Array, half: Array, out: Array) -> None:
    """:func:`_local_box_distance` compiled, segment by segment, into ``out`` (k,).

    The audit's own routine, not the model's: the same pieces, knots and clipped
    stationary points in the same arithmetic order as the numpy routine (its
    three-term dot products summed as numpy's ``einsum`` sums them here, first
    and third term first), so the distances are the same bit for bit
    (tests/sim/test_audit_compiled.py holds it to the numpy routine). Every
    quantity is a scalar in registers: the six face crossings (all in [0, 1],
    between the knots 0 and 1) are sorted by a 12-comparator network, and the
    seven pieces are unrolled. Equal knots may come out in another order than
    numpy's sort puts them, which changes no piece (only a zero's sign can
    differ, and it vanishes in the squares).
    """
    h0, h1, h2 = half[0], half[1], half[2]
    for r in range(a.shape[0]):
        out[r] = _box_distance_xyz(a[r, 0], a[r, 1], a[r, 2], b[r, 0], b[r, 1], b[r, 2], h0, h1, h2)


@njit(cache=True, nogil=True, error_model="numpy")
def _compiled_links_box_distance(
    starts: Array,
    ends: Array,
    first: int,
    stop: int,
    center: Array,
    cos_yaw: float,
    sin_yaw: float,
    half: Array,
    radii: Array,
    out: Array,
) -> None:
    """The box branch of :func:`_pair_distance` compiled into ``out`` (n,): the capsules
    ``first`` to ``stop - 1`` of (n, 4, 3) against one box, less their radii, the
    smallest. Into the box's frame as :func:`segment_box_distance` takes them (the same
    products and sums), then :func:`_compiled_box_distance`'s routine."""
    h0, h1, h2 = half[0], half[1], half[2]
    c0, c1, c2 = center[0], center[1], center[2]
    for n in range(starts.shape[0]):
        best = np.inf
        for link in range(first, stop):
            d0, d1, d2 = starts[n, link, 0] - c0, starts[n, link, 1] - c1, starts[n, link, 2] - c2
            a0 = cos_yaw * d0 + sin_yaw * d1
            a1 = -sin_yaw * d0 + cos_yaw * d1
            a2 = d2
            d0, d1, d2 = ends[n, link, 0] - c0, ends[n, link, 1] - c1, ends[n, link, 2] - c2
            b0 = (cos_yaw * d0 + sin_yaw * d1) - a0
            b1 = (-sin_yaw * d0 + cos_yaw * d1) - a1
            b2 = d2 - a2
            d = _box_distance_xyz(a0, a1, a2, b0, b1, b2, h0, h1, h2) - radii[link]
            if d < best:
                best = d
        out[n] = best


_BOX_CHUNK = 2048  # segments per chunk of :func:`segment_box_distance`


def _local_box_distance(a: Array, b: Array, half: Array) -> Array:
    """:func:`segment_box_distance` of segments ``a + t b`` (k, 3) in the box's frame."""
    with np.errstate(divide="ignore", invalid="ignore"):
        crossings = np.concatenate([(-half - a) / b, (half - a) / b], axis=-1)  # (..., 6)
    crossings = np.where(np.isfinite(crossings), np.clip(crossings, 0.0, 1.0), 0.0)
    ends = np.broadcast_to(np.array([0.0, 1.0]), (*a.shape[:-1], 2))
    knots = np.sort(np.concatenate([ends, crossings], axis=-1), axis=-1)  # (..., 8)
    lo, hi = knots[..., :-1], knots[..., 1:]  # the seven pieces (..., 7)
    a_, b_ = a[..., None, :], b[..., None, :]
    middle = a_ + (0.5 * (lo + hi))[..., None] * b_  # (..., 7, 3)
    # On a piece, axis i is outside above the box (+1), below it (-1) or within (0),
    # and g_i = side * (a_i + t b_i) - h_i where it is outside.
    side = np.where(middle > half, 1.0, 0.0) - np.where(middle < -half, 1.0, 0.0)
    alpha = side * a_ - np.abs(side) * half
    beta = side * b_
    bb = np.einsum("...i,...i->...", beta, beta)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(bb > 0.0, -np.einsum("...i,...i->...", alpha, beta) / bb, lo)
    t = np.clip(t, lo, hi)
    gap = alpha + beta * t[..., None]
    out: Array = np.sqrt(np.einsum("...i,...i->...", gap, gap).min(axis=-1))
    return out


def _lever_arms(robot: TraceRobot) -> Array:
    """l_j of the speed bound (see the module docstring), metres per radian.

    With absolute angles a joint turns its own link only; the links after it
    are carried along rigidly, so its lever arm is that link's length.
    """
    if robot.angles == "absolute":
        return np.array(
            [
                robot.a1_m + robot.a2_m + robot.a3_m + robot.lt_m,
                robot.a2_m,
                robot.a3_m,
                robot.lt_m,
                0.0,
            ]
        )
    return np.array(
        [
            robot.a1_m + robot.a2_m + robot.a3_m + robot.lt_m,
            robot.a2_m + robot.a3_m + robot.lt_m,
            robot.a3_m + robot.lt_m,
            robot.lt_m,
            0.0,
        ]
    )


@dataclass(frozen=True)
class _Pair:
    """What is checked against what: robot ia's capsules ``links`` against robot ib or a box."""

    ia: int
    ib: int | None
    box: TraceBox | None
    name_a: str
    name_b: str
    links: tuple[int, ...] = (0, 1, 2, 3)
    tool_contact: bool = False  # tool against a box: a contact, not an overlap


Segments = tuple[Array, Array]
"""Capsule axes of a robot at n configurations: starts and ends (n, 4, 3) (:func:`_segments`)."""


def _pair_distance(
    header: TraceHeader,
    pair: _Pair,
    qa: Array,
    qb: Array | None,
    segments_a: Segments | None = None,
    segments_b: Segments | None = None,
) -> Array:
    """Min surface distance of the pair at qa (n, 5) and qb (n, 5) (robot pairs): (n,).

    ``segments_a`` and ``segments_b``: the robots' capsule axes at qa and qb
    when already known (every pair of a robot shares those of the trace's ticks).
    """
    ra = header.robots[pair.ia]
    sa, ea = segments_a if segments_a is not None else _segments(ra, qa)  # (n, 4, 3)
    rad_a = np.asarray(ra.radii_m)
    ib, box = pair.ib, pair.box
    if ib is not None and qb is not None:
        rb = header.robots[ib]
        sb, eb = segments_b if segments_b is not None else _segments(rb, qb)
        rad_b = np.asarray(rb.radii_m, dtype=np.float64)
        out: Array = np.empty(sa.shape[0])
        if COMPILED_BOX_DISTANCE:
            _compiled_pair_distance(
                np.ascontiguousarray(sa),
                np.ascontiguousarray(ea),
                np.ascontiguousarray(sb),
                np.ascontiguousarray(eb),
                np.asarray(rad_a, dtype=np.float64),
                rad_b,
                out,
            )
            return out
        d = segment_distance(
            sa[:, :, None, :], ea[:, :, None, :], sb[:, None, :, :], eb[:, None, :, :]
        )
        d = d - rad_a[None, :, None] - rad_b[None, None, :]
        out[:] = d.reshape(d.shape[0], -1).min(axis=1)
        return out
    assert box is not None
    links = list(pair.links)
    if COMPILED_BOX_DISTANCE and links == list(range(links[0], links[-1] + 1)):
        near: Array = np.empty(sa.shape[0])
        _compiled_links_box_distance(
            np.ascontiguousarray(sa),
            np.ascontiguousarray(ea),
            links[0],
            links[-1] + 1,
            np.asarray(box.center_m, dtype=np.float64),
            float(np.cos(box.yaw_rad)),  # as segment_box_distance turns them (numpy's)
            float(np.sin(box.yaw_rad)),
            0.5 * np.asarray(box.size_m, dtype=np.float64),
            np.asarray(rad_a, dtype=np.float64),
            near,
        )
        return near
    d = segment_box_distance(sa[:, links], ea[:, links], box) - rad_a[None, links]
    result: Array = d.min(axis=1)
    return result


@njit(cache=True, nogil=True, error_model="numpy")
def _dot3(x0: float, x1: float, x2: float, y0: float, y1: float, y2: float) -> float:
    """A three-term dot product summed as numpy's ``einsum`` sums it (first and third first)."""
    return (x0 * y0 + x2 * y2) + x1 * y1


@njit(cache=True, nogil=True, error_model="numpy")
def _compiled_segment_distance(p0: Array, p1: Array, q0: Array, q1: Array) -> float:
    """:func:`segment_distance` of one pair of segments (3,), the same arithmetic."""
    return _segment_distance_xyz(
        p0[0], p0[1], p0[2], p1[0], p1[1], p1[2], q0[0], q0[1], q0[2], q1[0], q1[1], q1[2]
    )


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _segment_distance_xyz(
    p00: float,
    p01: float,
    p02: float,
    p10: float,
    p11: float,
    p12: float,
    q00: float,
    q01: float,
    q02: float,
    q10: float,
    q11: float,
    q12: float,
) -> float:
    """:func:`_compiled_segment_distance` of the segments p0-p1 and q0-q1 given by their
    coordinates (scalars in registers, no array views)."""
    d10, d11, d12 = p10 - p00, p11 - p01, p12 - p02
    d20, d21, d22 = q10 - q00, q11 - q01, q12 - q02
    r0, r1, r2 = p00 - q00, p01 - q01, p02 - q02
    a = _dot3(d10, d11, d12, d10, d11, d12)
    e = _dot3(d20, d21, d22, d20, d21, d22)
    b = _dot3(d10, d11, d12, d20, d21, d22)
    c = _dot3(d10, d11, d12, r0, r1, r2)
    f = _dot3(d20, d21, d22, r0, r1, r2)
    inv_a = 1.0 / a if a > _EPS else 0.0
    inv_e = 1.0 / e if e > _EPS else 0.0
    denom = a * e - b * b
    interior_ok = denom > _PARALLEL * a * e
    inv_d = 1.0 / denom if interior_ok else 0.0
    si = (b * f - c * e) * inv_d
    ti = (a * f - b * c) * inv_d
    inside = interior_ok and si >= 0 and si <= 1 and ti >= 0 and ti <= 1
    best = np.inf
    for k in range(5):
        if k == 0:
            s_, t_ = 0.0, min(max(f * inv_e, 0.0), 1.0)
        elif k == 1:
            s_, t_ = 1.0, min(max((f + b) * inv_e, 0.0), 1.0)
        elif k == 2:
            s_, t_ = min(max(-c * inv_a, 0.0), 1.0), 0.0
        elif k == 3:
            s_, t_ = min(max((b - c) * inv_a, 0.0), 1.0), 1.0
        else:
            s_, t_ = (si, ti) if inside else (0.0, 0.0)
        x0 = r0 + s_ * d10 - t_ * d20
        x1 = r1 + s_ * d11 - t_ * d21
        x2 = r2 + s_ * d12 - t_ * d22
        dist = math.sqrt(_dot3(x0, x1, x2, x0, x1, x2))
        best = dist if k == 0 else min(best, dist)
    return best


@njit(cache=True, nogil=True, error_model="numpy")
def _compiled_pair_distance(
    sa: Array, ea: Array, sb: Array, eb: Array, rad_a: Array, rad_b: Array, out: Array
) -> None:
    """The robot-pair branch of :func:`_pair_distance` compiled into ``out`` (n,): every
    capsule of a (n, 4, 3) against every one of b, less both radii, the smallest."""
    for n in range(sa.shape[0]):
        best = np.inf
        for i in range(sa.shape[1]):
            for j in range(sb.shape[1]):
                d = _segment_distance_xyz(
                    sa[n, i, 0], sa[n, i, 1], sa[n, i, 2], ea[n, i, 0], ea[n, i, 1], ea[n, i, 2],
                    sb[n, j, 0], sb[n, j, 1], sb[n, j, 2], eb[n, j, 0], eb[n, j, 1], eb[n, j, 2],
                )  # fmt: skip
                d = d - rad_a[i] - rad_b[j]
                if d < best:
                    best = d
        out[n] = best


SKIP_FAR_PAIRS = True
"""Whether :func:`audit_trace` leaves out the pairs too far apart ever to touch or to
hold the report's smallest distance (:func:`_far_bound`); ``False`` measures every pair
(the report is the same, field by field)."""

_FAR_SLACK_M = 1e-6
"""Taken off every far bound: more than the rounding of the distances it bounds (m)."""


def _reach_ball(robot: TraceRobot) -> tuple[Array, float]:
    """A ball holding every capsule of ``robot`` in every posture: centre (3,) and radius, m.

    The centre is the waist axis at shoulder height: the base capsule's ends lie ``d1``
    below it or on it, every other joint point within ``a1 + a2 + a3 + lt`` of it
    (the chain of :func:`forward_points`, either angle convention); the capsules' radii
    on top.
    """
    center = np.asarray(robot.base_m, dtype=np.float64) + np.array([0.0, 0.0, robot.d1_m])
    arm = max(robot.d1_m, robot.a1_m + robot.a2_m + robot.a3_m + robot.lt_m)
    return center, arm + max(robot.radii_m)


def _far_bound(pair: _Pair, balls: list[tuple[Array, float]]) -> float:
    """A lower bound of the pair's surface distance in every posture, m (may be negative)."""
    ca, ra = balls[pair.ia]
    if pair.ib is not None:
        cb, rb = balls[pair.ib]
        return float(np.linalg.norm(ca - cb)) - ra - rb - _FAR_SLACK_M
    box = pair.box
    assert box is not None
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    d = ca - np.asarray(box.center_m, dtype=np.float64)
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    outside = np.maximum(np.abs(local) - 0.5 * np.asarray(box.size_m, dtype=np.float64), 0.0)
    return float(np.linalg.norm(outside)) - ra - _FAR_SLACK_M


def audit_trace(
    trace: Trace,
    resolution_m: float = 1e-3,
    split: int = 8,
    check_boxes: bool = True,
    max_events: int = 100,
    check_tool_contacts: bool = True,
) -> AuditReport:
    """Audit the continuous, joint-linear motion of a trace for capsule overlaps.

    Robot pairs: all four capsules of each against all four of the other.
    Robots and boxes: base, upper arm and forearm against every box are
    overlaps; the tool against a box is counted apart as a *tool contact*
    (picking brings the gripper down to the table top; the planner keeps
    the tool tip and wrist above the tables instead of checking the tool's
    capsule, see :mod:`spp_service.model.scene`).

    Args:
        trace: the trace (header and q of shape (ticks, robots, 5)).
        resolution_m: finest motion bound per sub-interval (m), > 0; an
            unproven interval at this level counts as ``uncertified``.
        split: sub-intervals per refinement step, >= 2.
        check_boxes: also audit robots against the header's boxes.
        max_events: how many overlap events to keep in the report.
        check_tool_contacts: also measure the tools against the boxes (picking's
            contacts, no overlap: a caller that reports none of it saves their
            refinement, about half of the audit of a pick-and-place trace).

    Raises:
        ConfigError: on a bad parameter or a q array of the wrong shape.
    """
    if not resolution_m > 0:
        raise ConfigError(f"audit: resolution_m must be > 0, got {resolution_m!r}")
    if split < 2:
        raise ConfigError(f"audit: split must be >= 2, got {split!r}")
    header = trace.header
    q = np.asarray(trace.q, dtype=np.float64)
    n_rob = len(header.robots)
    if q.ndim != 3 or q.shape[1:] != (n_rob, 5):
        raise ConfigError(f"audit: q must have shape (ticks, {n_rob}, 5), got {q.shape}")
    if q.shape[0] == 0:
        return AuditReport(0, 0, 0, 0, float("inf"), float("inf"), 0)
    if q.shape[0] == 1:
        q = np.concatenate([q, q], axis=0)
    n_int = q.shape[0] - 1
    levers = [_lever_arms(r) for r in header.robots]
    # Motion bound per robot per interval (n_int, robots).
    motion = np.stack(
        [np.abs(np.diff(q[:, i, :], axis=0)) @ levers[i] for i in range(n_rob)], axis=1
    )
    ids = header.robot_ids
    robot_pairs = [
        _Pair(ra, rb, None, ids[ra], ids[rb]) for ra in range(n_rob) for rb in range(ra + 1, n_rob)
    ]
    box_pairs: list[_Pair] = []
    tool_pairs: list[_Pair] = []
    if check_boxes:
        for ra in range(n_rob):
            for j, bx in enumerate(header.boxes):
                box_pairs.append(_Pair(ra, None, bx, ids[ra], f"box{j}", links=(0, 1, 2)))
                if check_tool_contacts:
                    tool_pairs.append(
                        _Pair(ra, None, bx, ids[ra], f"box{j}", links=(3,), tool_contact=True)
                    )

    overlaps = uncertified = contacts = samples = 0
    min_robot = min_box = min_tool = min_lower = float("inf")
    events: list[AuditEvent] = []
    at_ticks = [_segments(r, q[:, i, :]) for i, r in enumerate(header.robots)]
    balls = [_reach_ball(r) for r in header.robots]
    far: list[tuple[_Pair, Array, float, float]] = []
    for pair in robot_pairs + box_pairs + tool_pairs:
        m_pair = motion[:, pair.ia] + (motion[:, pair.ib] if pair.ib is not None else 0.0)
        if SKIP_FAR_PAIRS:
            bound = _far_bound(pair, balls)
            lower_bound = bound - 0.5 * float(m_pair.max())
            if lower_bound > 0.0:  # never refined, nothing to report unless a smallest
                far.append((pair, m_pair, bound, lower_bound))
                continue
        out = _audit_pair(header, q, pair, m_pair, resolution_m, split, at_ticks)
        samples += out.samples
        if pair.tool_contact:
            contacts += int((out.overlap | out.unproven).sum())
            min_tool = min(min_tool, float(out.min_distance.min()))
            continue
        overlaps += int(out.overlap.sum())
        uncertified += int(out.unproven.sum())
        min_lower = min(min_lower, float(out.lower.min()))
        if pair.ib is not None:
            min_robot = min(min_robot, float(out.min_distance.min()))
        else:
            min_box = min(min_box, float(out.min_distance.min()))
        for kk in np.flatnonzero(out.overlap | out.unproven):
            if len(events) >= max_events:
                break
            events.append(
                AuditEvent(
                    k=int(kk),
                    a=pair.name_a,
                    b=pair.name_b,
                    min_distance_m=float(out.min_distance[kk]),
                    certified=bool(out.overlap[kk]),
                )
            )
    # The far pairs: no overlap, no refinement (every interval's bound is positive), no
    # event; each is measured only where its bounds do not show that it cannot hold the
    # smallest distance or bound of the report (the smallest can only fall meanwhile).
    for pair, m_pair, bound, lower_bound in far:
        if pair.tool_contact:
            known = bound > min_tool
        elif pair.ib is not None:
            known = bound > min_robot and lower_bound > min_lower
        else:
            known = bound > min_box and lower_bound > min_lower
        if known:
            samples += q.shape[0]  # the nodes it would have measured
            continue
        out = _audit_pair(header, q, pair, m_pair, resolution_m, split, at_ticks)
        samples += out.samples
        if pair.tool_contact:
            min_tool = min(min_tool, float(out.min_distance.min()))
            continue
        min_lower = min(min_lower, float(out.lower.min()))
        if pair.ib is not None:
            min_robot = min(min_robot, float(out.min_distance.min()))
        else:
            min_box = min(min_box, float(out.min_distance.min()))
    return AuditReport(
        intervals=n_int,
        pairs=len(robot_pairs) + len(box_pairs),
        overlaps=overlaps,
        uncertified=uncertified,
        min_distance_m=min(min_robot, min_box),
        min_lower_bound_m=min_lower,
        samples=samples,
        min_robot_distance_m=min_robot,
        min_box_distance_m=min_box,
        tool_contacts=contacts if check_tool_contacts else None,
        min_tool_box_distance_m=min_tool,
        events=tuple(events),
    )


@dataclass(frozen=True)
class _PairOutcome:
    """Per interval (n_int,): overlap, unproven, smallest sampled distance, certified bound."""

    overlap: NDArray[np.bool_]
    unproven: NDArray[np.bool_]
    min_distance: Array
    lower: Array
    samples: int


def _audit_pair(
    header: TraceHeader,
    q: Array,
    pair: _Pair,
    m_pair: Array,
    resolution_m: float,
    split: int,
    at_ticks: list[Segments],
) -> _PairOutcome:
    """Audit one pair over every interval, refining where the swept bound is not positive.

    ``at_ticks``: every robot's capsule axes at the trace's ticks."""
    n_int = q.shape[0] - 1
    ib = pair.ib
    qb_all = q[:, ib, :] if ib is not None else None
    d_nodes = _pair_distance(
        header,
        pair,
        q[:, pair.ia, :],
        qb_all,
        at_ticks[pair.ia],
        at_ticks[ib] if ib is not None else None,
    )
    samples = d_nodes.size
    k = np.arange(n_int)
    d0, d1 = d_nodes[:-1], d_nodes[1:]
    lower = 0.5 * (d0 + d1 - m_pair)
    bad_nodes = (d0 < 0) | (d1 < 0)
    overl = bad_nodes.copy()
    mind = np.minimum(d0, d1)
    certified_lower = np.where(lower > 0, lower, np.inf)
    active = (lower <= 0) & ~bad_nodes
    ak, at0, adt, ad0, ad1, am = (
        k[active],
        np.zeros(active.sum()),
        np.ones(active.sum()),
        d0[active],
        d1[active],
        m_pair[active],
    )
    unproven = np.zeros(n_int, dtype=bool)
    while ak.size:
        fine = am <= resolution_m
        if fine.any():
            unproven[ak[fine]] = True
            keep = ~fine
            ak, at0, adt, ad0, ad1, am = (
                ak[keep],
                at0[keep],
                adt[keep],
                ad0[keep],
                ad1[keep],
                am[keep],
            )
            if not ak.size:
                break
        # Split each active sub-interval into `split` parts; evaluate the interior nodes.
        j = np.arange(1, split)
        tn = at0[:, None] + adt[:, None] * (j[None, :] / split)  # (m, split-1)
        kk = np.repeat(ak, split - 1)
        tt = tn.reshape(-1)
        qa = q[kk, pair.ia] + tt[:, None] * (q[kk + 1, pair.ia] - q[kk, pair.ia])
        qb = None
        if qb_all is not None:
            qb = q[kk, ib] + tt[:, None] * (q[kk + 1, ib] - q[kk, ib])
        dn = _pair_distance(header, pair, qa, qb).reshape(ak.size, split - 1)
        samples += dn.size
        np.minimum.at(mind, ak, dn.min(axis=1))
        neg = (dn < 0).any(axis=1)
        overl[ak[neg]] = True
        # Child sub-intervals of the intervals without a negative sample.
        ok = ~neg
        nodes = np.concatenate([ad0[ok, None], dn[ok], ad1[ok, None]], axis=1)  # (m', split+1)
        cm = am[ok] / split
        c_lower = 0.5 * (nodes[:, :-1] + nodes[:, 1:] - cm[:, None])
        ck = np.repeat(ak[ok], split)
        c_t0 = (at0[ok, None] + adt[ok, None] * (np.arange(split)[None, :] / split)).reshape(-1)
        c_dt = np.repeat(adt[ok] / split, split)
        c_d0 = nodes[:, :-1].reshape(-1)
        c_d1 = nodes[:, 1:].reshape(-1)
        c_m = np.repeat(cm, split)
        c_lower_f = c_lower.reshape(-1)
        proven = c_lower_f > 0
        np.minimum.at(certified_lower, ck[proven], c_lower_f[proven])
        nxt = ~proven
        ak, at0, adt, ad0, ad1, am = ck[nxt], c_t0[nxt], c_dt[nxt], c_d0[nxt], c_d1[nxt], c_m[nxt]
    unproven &= ~overl
    # Certified lower bound per interval: an overlap or an unproven interval gives <= 0.
    cl = np.where(overl, np.minimum(mind, 0.0), certified_lower)
    cl = np.where(unproven, np.minimum(cl, -0.5 * resolution_m), cl)
    return _PairOutcome(
        overlap=overl, unproven=unproven, min_distance=mind, lower=cl, samples=samples
    )
