"""Distances between capsules and boxes: an exact batched numpy path and python-fcl.

The collision model (docs/design.md §2, the paper's "semi-spherical cylinders")
is capsules: segments swept by a ball. The surface distance of two capsules
is the segment–segment distance minus both radii; negative means overlap,
and then its magnitude is the exact penetration depth as long as the two
segments do not touch (translating one capsule along the closest-point
direction changes the segment distance one-for-one). Static obstacles (the
tables) are boxes turned about the vertical axis.

Two independent implementations answer the same question:

- numpy (:func:`segment_distance`, :func:`capsule_clearance`,
  :func:`capsule_box_clearance`): exact closed forms, broadcast over batches,
  no Python loop over capsules — the planner's hot loop;
- :class:`FclScene`: python-fcl capsules and boxes, used to cross-check the
  numpy path and as the second backend of ``spp bench tick``. python-fcl is
  the ``[fcl]`` extra: it is imported when a :class:`FclScene` is made, so
  the numpy path (the live service) runs without it.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError
from spp_service.extras import require

if TYPE_CHECKING:
    import fcl

__all__ = [
    "Box",
    "BoxSet",
    "Capsules",
    "FclScene",
    "box_set",
    "capsule_box_clearance",
    "capsule_clearance",
    "capsule_clearances",
    "segment_box_distance",
    "segment_distance",
]

FloatArray = NDArray[np.float64]

# Below this relative size of a*e - b^2 (the squared sine of the angle
# between the segments) the interior candidate is dropped and the boundary
# candidates, which are exact for parallel segments, decide. The error that
# leaves is below 1e-12 * length^2 / distance.
_PARALLEL_SIN2 = 1e-12
# The hot path's threshold: below it s starts from q0's projection (exact for
# parallel pairs, off by at most angle x length for nearly parallel ones).
_PARALLEL_SIN2_FAST = 1e-16
# And an absolute floor (m^4) so that 1/denominator never overflows for
# vanishingly short segments (which then count as points).
_MIN_DENOM = 1e-200
_TINY = 1e-300


def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", x, y)  # type: ignore[no-any-return]


def _unit(x: FloatArray) -> FloatArray:
    """Clamp to [0, 1] (np.clip's wrapper costs more than two ufuncs on small arrays)."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def _min_sq_distance(
    a: FloatArray,
    b: FloatArray,
    c: FloatArray,
    e: FloatArray,
    f: FloatArray,
    rr: FloatArray,
    inv_e: FloatArray,
) -> FloatArray:
    """Minimum over s, t in [0, 1] of |r + s d1 - t d2|^2 from its dot products (hot path).

    ``a = d1·d1, b = d1·d2, c = d1·r, e = d2·d2, f = d2·r, rr = r·r``,
    ``inv_e = 1/max(e, tiny)``. Ericsson's clamped solution (Real-Time
    Collision Detection, 5.1.9): s from the infinite lines, clamped; t for
    that s; if t leaves [0, 1], clamp it and recompute s. For parallel lines
    and point segments s starts at q0's projection onto p instead, which is
    exact for exactly parallel pairs too. Rounding limits it only for lines
    within about 1e-8 rad of parallel (error below 1e-8 x length);
    :func:`segment_distance` evaluates all five candidates and has no such
    limit.
    """
    inv_a = 1.0 / np.maximum(a, _TINY)
    s_lo = _unit(-c * inv_a)  # q0 projected onto p
    denom = a * e - b * b
    ok = denom > _PARALLEL_SIN2_FAST * a * e + _MIN_DENOM
    s = np.where(ok, _unit((b * f - c * e) / np.where(ok, denom, 1.0)), s_lo)
    t = (b * s + f) * inv_e
    s = np.where(t < 0.0, s_lo, np.where(t > 1.0, _unit((b - c) * inv_a), s))
    t = _unit(t)
    q = rr + s * (a * s + 2.0 * (c - b * t)) + t * (e * t - 2.0 * f)
    result: FloatArray = np.maximum(q, 0.0)
    return result


def _candidate_parameters(
    a: FloatArray, b: FloatArray, c: FloatArray, e: FloatArray, f: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The five candidate (s, t) pairs of :func:`_min_sq_distance`, stacked (5, ...)."""
    inv_a = 1.0 / np.maximum(a, _TINY)
    inv_e = 1.0 / np.maximum(e, _TINY)
    zeros = np.zeros_like(a * b * c * e * f)
    ones = zeros + 1.0
    denom = a * e - b * b
    ok = denom > _PARALLEL_SIN2 * a * e + _MIN_DENOM
    inv_d = 1.0 / np.where(ok, denom, np.inf)
    si = (b * f - c * e) * inv_d
    ti = (a * f - b * c) * inv_d
    inside = ok & (si >= 0.0) & (si <= 1.0) & (ti >= 0.0) & (ti <= 1.0)
    t0 = _unit(f * inv_e)
    s = np.stack(
        [zeros, ones, _unit(-c * inv_a), _unit((b - c) * inv_a), np.where(inside, si, zeros)]
    )
    t = np.stack([t0, _unit((f + b) * inv_e), zeros, ones, np.where(inside, ti, t0)])
    return s, t


def segment_distance(p0: ArrayLike, p1: ArrayLike, q0: ArrayLike, q1: ArrayLike) -> FloatArray:
    """Exact distance between segments ``p0-p1`` and ``q0-q1``, broadcasting over (..., 3).

    Handles parallel and degenerate (point) segments. Metres in, metres out;
    the result has the broadcast batch shape. The closest points are found
    from the five candidates of the convex problem (interior, four edges) and
    each candidate's distance is measured between its points (not from the
    expanded quadratic), so it is accurate to rounding even for touching
    segments.
    """
    p0a, p1a, q0a, q1a = (np.asarray(x, dtype=np.float64) for x in (p0, p1, q0, q1))
    d1 = p1a - p0a
    d2 = q1a - q0a
    r = p0a - q0a
    d1, d2, r = np.broadcast_arrays(d1, d2, r)
    s, t = _candidate_parameters(_dot(d1, d1), _dot(d1, d2), _dot(d1, r), _dot(d2, d2), _dot(d2, r))
    gap = r + s[..., None] * d1 - t[..., None] * d2
    result: FloatArray = np.sqrt(_dot(gap, gap).min(axis=0))
    return result


class _Prepared(NamedTuple):
    """What the batched numpy distance needs of the obstacle side, computed once."""

    ref: FloatArray  # (3,) reference point
    right: FloatArray  # (3, 2m): relative starts and directions as columns
    len2: FloatArray  # (m,) squared lengths
    inv_len2: FloatArray  # (m,)
    d2o: FloatArray  # (m,) direction · relative start
    oo: FloatArray  # (m,) |relative start|^2


@dataclass(frozen=True)
class Capsules:
    """A set of m capsules: segment ``starts`` (m, 3), ``ends`` (m, 3), ``radii`` (m,), metres."""

    starts: FloatArray
    ends: FloatArray
    radii: FloatArray

    def __post_init__(self) -> None:
        starts = np.ascontiguousarray(self.starts, dtype=np.float64).reshape(-1, 3)
        ends = np.ascontiguousarray(self.ends, dtype=np.float64).reshape(-1, 3)
        radii = np.ascontiguousarray(self.radii, dtype=np.float64).reshape(-1)
        if not (starts.shape == ends.shape and radii.shape == (starts.shape[0],)):
            raise ConfigError(
                f"Capsules: starts {starts.shape}, ends {ends.shape} and radii {radii.shape} "
                "must be (m, 3), (m, 3), (m,)"
            )
        # One finiteness test for everything (a NaN or inf anywhere shows in the sum).
        if not np.isfinite(starts.sum() + ends.sum() + radii.sum()) or (radii < 0).any():
            raise ConfigError(
                "Capsules: starts, ends and radii must be finite and radii >= 0, got radii "
                f"{radii.tolist()}"
            )
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "ends", ends)
        object.__setattr__(self, "radii", radii)

    @classmethod
    def of_kernel(cls, starts: FloatArray, ends: FloatArray, radii: FloatArray) -> Capsules:
        """Capsules as the compiled kinematics returns them, taken as they are: fresh
        float64 arrays (m, 3), (m, 3), (m,), the robot's radii, finite where their
        configurations were (the caller checks those). The per-tick constructor."""
        caps = object.__new__(cls)
        object.__setattr__(caps, "starts", starts)
        object.__setattr__(caps, "ends", ends)
        object.__setattr__(caps, "radii", radii)
        return caps

    @functools.cached_property
    def _prepared(self) -> _Prepared:
        """The obstacle side of the batched numpy distance, on first use only (the compiled
        backend never needs it, and a tick's obstacles are built fresh every tick)."""
        starts = self.starts
        dirs = self.ends - starts
        # Coordinates relative to a reference point (keeps |s - o|^2 = |s|^2 - 2 s.o + |o|^2
        # free of cancellation far from the origin) and the obstacle side of the dot
        # products as one matrix.
        ref = starts[0].copy() if len(starts) else np.zeros(3)
        rel = starts - ref
        len2 = (dirs * dirs).sum(axis=1)
        return _Prepared(
            ref=ref,
            right=np.concatenate([rel, dirs]).T,
            len2=len2,
            inv_len2=1.0 / np.maximum(len2, _TINY),
            d2o=(dirs * rel).sum(axis=1),
            oo=(rel * rel).sum(axis=1),
        )

    @classmethod
    def empty(cls) -> Capsules:
        """No capsules (one shared, read-only instance: a tick without peers builds nothing)."""
        return _EMPTY

    @classmethod
    def concat(cls, parts: Sequence[Capsules]) -> Capsules:
        """All capsules of ``parts`` as one set."""
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([c.starts for c in parts]),
            np.concatenate([c.ends for c in parts]),
            np.concatenate([c.radii for c in parts]),
        )

    def __len__(self) -> int:
        return int(self.radii.shape[0])


def _empty_capsules() -> Capsules:
    # Its arrays have no element to change, so they stay writable like every other
    # obstacle array: the compiled kernels then need one specialisation, not two.
    return Capsules(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))


_EMPTY = _empty_capsules()


def capsule_clearances(
    starts: ArrayLike, ends: ArrayLike, radii: ArrayLike, obstacles: Capsules
) -> FloatArray:
    """Each capsule's smallest surface distance to all obstacle capsules.

    ``starts``, ``ends`` (..., 3) and ``radii`` (broadcastable to ``...``)
    describe any batch of capsules; returns (...) metres (negative = overlap,
    ``inf`` when there are no obstacles). One broadcast evaluation over all
    (capsule, obstacle) pairs, no Python loop. The squared distance comes from
    the expanded quadratic (Ericsson's closest points, :func:`_min_sq_distance`):
    exact to rounding for separated segments, to about 1e-8 m where two
    segments touch (deep overlap) or lie within 1e-8 rad of parallel — no
    decision depends on those digits.
    """
    s = np.asarray(starts, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    batch = s.shape[:-1]
    m = len(obstacles)
    if m == 0:
        return np.full(batch, np.inf)
    pre = obstacles._prepared
    flat = s.reshape(-1, 3) - pre.ref
    d1 = np.asarray(ends, dtype=np.float64).reshape(-1, 3) - pre.ref - flat
    n = flat.shape[0]
    # All dot products between (s, d1) and (o, d2) in one matrix product.
    both = np.concatenate([flat, d1])
    g = both @ pre.right  # (2n, 2m)
    s_o, s_d2, d1_o, b = g[:n, :m], g[:n, m:], g[n:, :m], g[n:, m:]
    squares = np.einsum("ij,ij->i", both, both)[:, None]
    s_s, a = squares[:n], squares[n:]
    d1_s = np.einsum("ij,ij->i", d1, flat)[:, None]
    sq = _min_sq_distance(
        a,
        b,
        d1_s - d1_o,
        pre.len2,
        s_d2 - pre.d2o,
        s_s - 2.0 * s_o + pre.oo,
        pre.inv_len2,
    )
    surface = np.sqrt(sq) - obstacles.radii
    result: FloatArray = surface.min(axis=-1).reshape(batch) - rad
    return result


def capsule_clearance(
    starts: ArrayLike, ends: ArrayLike, radii: ArrayLike, obstacles: Capsules
) -> FloatArray:
    """Smallest surface distance from a batch of capsule sets to all obstacle capsules.

    ``starts``, ``ends`` (..., n, 3) and ``radii`` (n,) are e.g. a robot's four
    capsules at a batch of configurations. Returns (...,) metres (negative =
    overlap, ``inf`` when there are no obstacles); see :func:`capsule_clearances`.
    """
    per_capsule = capsule_clearances(starts, ends, radii, obstacles)
    result: FloatArray = per_capsule.min(axis=-1)
    return result


@dataclass(frozen=True, eq=False)
class Box:
    """A static box obstacle: ``center`` (3,) and full ``size`` (3,) in metres, turned by
    ``yaw_rad`` about the vertical axis through its centre.

    Immutable (read-only arrays); compared and hashed by identity, so that a
    scene can reuse the stacked arrays of the same boxes (:func:`box_set`)."""

    center: FloatArray
    size: FloatArray
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        center = np.array(self.center, dtype=np.float64)
        size = np.array(self.size, dtype=np.float64)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ConfigError(f"Box: center must be 3 finite numbers, got {center.tolist()}")
        if size.shape != (3,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
            raise ConfigError(f"Box: size must be 3 positive numbers, got {size.tolist()}")
        if not np.isfinite(self.yaw_rad):
            raise ConfigError(f"Box: yaw_rad must be finite, got {self.yaw_rad}")
        center.setflags(write=False)
        size.setflags(write=False)
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))


class BoxSet:
    """Boxes stacked into arrays for batched queries.

    Segments are taken into every box's frame with one matrix product:
    ``local = p @ R - c @ R`` with ``R``'s columns the box axes.
    """

    def __init__(self, boxes: Sequence[Box]) -> None:
        self.boxes = tuple(boxes)
        nb = len(self.boxes)
        self.centers = np.array([b.center for b in self.boxes]).reshape(-1, 3)
        self.halves = np.array([b.size / 2.0 for b in self.boxes]).reshape(-1, 3)
        yaw = np.array([b.yaw_rad for b in self.boxes], dtype=np.float64)
        self.cos_yaw = np.cos(yaw)
        self.sin_yaw = np.sin(yaw)
        self.tops = self.centers[:, 2] + self.halves[:, 2]
        rot = np.zeros((nb, 3, 3))
        rot[:, 0, 0] = self.cos_yaw
        rot[:, 0, 1] = -self.sin_yaw
        rot[:, 1, 0] = self.sin_yaw
        rot[:, 1, 1] = self.cos_yaw
        rot[:, 2, 2] = 1.0
        self._rot = np.ascontiguousarray(rot.transpose(1, 0, 2).reshape(3, 3 * nb))  # (3, 3nb)
        self._c_rot = np.einsum("ji,jik->jk", self.centers, rot)  # (nb, 3): c_j @ R_j
        # The compiled backend's layout (spp_service.model.compiled), (nb, 9): centre,
        # half size, cos and sin of the yaw, top.
        self.packed = np.ascontiguousarray(
            np.column_stack(
                [self.centers, self.halves, self.cos_yaw, self.sin_yaw, self.tops]
            ).reshape(-1, 9)
        )

    def __len__(self) -> int:
        return len(self.boxes)

    def _local(self, p0: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Segment starts and directions (N, 3) in every box frame -> (N, nb, 3) each."""
        n, nb = p0.shape[0], len(self.boxes)
        a = (p0 @ self._rot).reshape(n, nb, 3) - self._c_rot
        b = (d @ self._rot).reshape(n, nb, 3)
        return a, b

    def segment_distances(self, p0: ArrayLike, p1: ArrayLike) -> FloatArray:
        """Exact distances from segments ``p0-p1`` (..., 3) to every box -> (..., nb), metres."""
        s0 = np.asarray(p0, dtype=np.float64)
        s1 = np.broadcast_to(np.asarray(p1, dtype=np.float64), s0.shape)
        batch = s0.shape[:-1]
        flat0 = s0.reshape(-1, 3)
        a, b = self._local(flat0, s1.reshape(-1, 3) - flat0)
        h = np.broadcast_to(self.halves, a.shape)
        dist = _segment_box_distance_local(a.reshape(-1, 3), b.reshape(-1, 3), h.reshape(-1, 3))
        return dist.reshape(*batch, len(self.boxes))

    def clearance_below(
        self, starts: ArrayLike, ends: ArrayLike, radii: ArrayLike, ceiling: ArrayLike
    ) -> FloatArray:
        """``min(ceiling, clearance of capsule sets to the boxes)`` per set, exactly.

        ``starts``, ``ends`` (k, n, 3), ``radii`` (n,), ``ceiling`` (k,), metres.
        Cheap bounds decide most (capsule, box) pairs: the distance between
        the segment's bounding box and the box is a lower bound, the nearer
        endpoint's distance an upper bound. Only pairs whose lower bound is
        below both the ceiling and every upper bound of their set are solved
        exactly (:func:`_segment_box_distance_local`), so the result equals
        the exact minimum.
        """
        s = np.asarray(starts, dtype=np.float64)
        cap = np.array(ceiling, dtype=np.float64)
        k, n = s.shape[0], s.shape[1]
        nb = len(self.boxes)
        if nb == 0:
            return cap
        rad = np.repeat(np.asarray(radii, dtype=np.float64), nb)  # (n * nb,) per pair of a set
        flat0 = s.reshape(-1, 3)
        a, b = self._local(flat0, np.asarray(ends, dtype=np.float64).reshape(-1, 3) - flat0)
        a1 = a + b
        h = self.halves
        gap = np.maximum(np.maximum(np.minimum(a, a1) - h, -h - np.maximum(a, a1)), 0.0)
        lower = np.sqrt(np.einsum("...i,...i->...", gap, gap)).reshape(k, n * nb) - rad
        g0 = a - np.minimum(np.maximum(a, -h), h)
        g1 = a1 - np.minimum(np.maximum(a1, -h), h)
        end_sq = np.minimum(
            np.einsum("...i,...i->...", g0, g0), np.einsum("...i,...i->...", g1, g1)
        )
        upper = np.sqrt(end_sq).reshape(k, n * nb) - rad
        best: FloatArray = np.minimum(cap, upper.min(axis=1))
        need = lower < best[:, None]
        if need.any():
            flat_need = need.reshape(-1)
            pair_a = a.reshape(-1, 3)[flat_need]  # pairs in (set, capsule, box) order
            pair_b = b.reshape(-1, 3)[flat_need]
            pair_h = np.broadcast_to(h, a.shape).reshape(-1, 3)[flat_need]
            exact = np.full(k * n * nb, np.inf)
            exact[flat_need] = _segment_box_distance_local(pair_a, pair_b, pair_h)
            best = np.minimum(best, (exact.reshape(k, n * nb) - rad).min(axis=1))
        return best

    def top_below(self, points: ArrayLike) -> FloatArray:
        """The highest top (...) of the boxes whose footprint holds each point (..., 3);
        ``-inf`` where none does. Metres."""
        pts = np.asarray(points, dtype=np.float64)
        dx = pts[..., 0, None] - self.centers[:, 0]
        dy = pts[..., 1, None] - self.centers[:, 1]
        over = (np.abs(self.cos_yaw * dx + self.sin_yaw * dy) <= self.halves[:, 0]) & (
            np.abs(self.cos_yaw * dy - self.sin_yaw * dx) <= self.halves[:, 1]
        )
        result: FloatArray = np.where(over, self.tops, -np.inf).max(axis=-1, initial=-np.inf)
        return result


@functools.lru_cache(maxsize=64)
def box_set(boxes: tuple[Box, ...]) -> BoxSet:
    """The :class:`BoxSet` of ``boxes``, built once per tuple of (immutable) boxes.

    A cell's boxes are the same objects every tick (:meth:`Cell.boxes`), so
    the live tick and the simulation stack them once.
    """
    return BoxSet(boxes)


def _segment_box_distance_local(a: FloatArray, b: FloatArray, h: FloatArray) -> FloatArray:
    """Exact distance from segments ``a + t b``, t in [0, 1], to boxes ``|x_i| <= h_i``.

    All arrays (M, 3) in the box frames -> (M,). The squared distance is
    convex and piecewise quadratic in t, with pieces that change where a
    coordinate crosses a face plane (at most six knots, plus the ends). Its
    derivative ``g(t) = 2 sum_i b_i (p_i - clamp(p_i))`` is therefore
    non-decreasing and linear between knots: the minimiser is an end where g
    does not change sign, or the root of g between the last knot with g <= 0
    and the first with g > 0 (consecutive knots, no sorting needed), found by
    linear interpolation.
    """
    m = a.shape[0]
    # 1/b, with 0 where the segment does not move along an axis (no crossing there:
    # those knots land on t = 0, a harmless extra knot).
    inv = 1.0 / np.where(np.abs(b) < _TINY, np.inf, b)
    knots = np.empty((m, 8))
    knots[:, 0:3] = (-h - a) * inv
    knots[:, 3:6] = (h - a) * inv
    knots[:, 6] = 0.0
    knots[:, 7] = 1.0
    np.minimum(np.maximum(knots, 0.0, out=knots), 1.0, out=knots)
    hk = h[:, None, :]
    pts = a[:, None, :] + knots[..., None] * b[:, None, :]  # (M, 8, 3)
    gap = pts - np.minimum(np.maximum(pts, -hk), hk)
    g = (gap * b[:, None, :]).sum(axis=2)  # half the derivative at each knot
    # g is non-decreasing in t, so among the knots with g <= 0 the last one also
    # has the largest g, and among those with g > 0 the first has the smallest.
    below = g <= 0.0
    t_lo = np.where(below, knots, -1.0).max(axis=1)  # -1: no knot with g <= 0
    t_hi = np.where(below, 2.0, knots).min(axis=1)  # 2: no knot with g > 0
    g_lo = np.where(t_lo < 0.0, 0.0, np.where(below, g, -np.inf).max(axis=1))
    g_hi = np.where(t_hi > 1.0, 1.0, np.where(below, np.inf, g).min(axis=1))
    root = t_lo - g_lo * (t_hi - t_lo) / (g_hi - g_lo)  # g_hi > 0 >= g_lo here
    # No knot with g <= 0: g > 0 everywhere, minimum at t = 0; none with g > 0: at t = 1.
    t = np.where(t_lo < 0.0, 0.0, np.where(t_hi > 1.0, 1.0, root))
    p = a + t[:, None] * b
    gp = p - np.minimum(np.maximum(p, -h), h)
    result: FloatArray = np.sqrt((gp * gp).sum(axis=1))
    return result


def segment_box_distance(p0: ArrayLike, p1: ArrayLike, box: Box) -> FloatArray:
    """Exact distance from segments ``p0-p1`` (..., 3) to a box, metres (0 if they touch)."""
    return BoxSet([box]).segment_distances(p0, p1)[..., 0]


def capsule_box_clearance(
    starts: ArrayLike, ends: ArrayLike, radii: ArrayLike, boxes: Sequence[Box] | BoxSet
) -> FloatArray:
    """Smallest surface distance from capsule sets (..., n, 3) with radii (n,) to boxes.

    Returns (...,) metres; ``inf`` when there are no boxes. Where a capsule's
    segment touches a box the value is ``-radius`` (the overlap is not
    measured deeper than that: for the planner any overlap is a refusal).
    """
    s = np.asarray(starts, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    box_set = boxes if isinstance(boxes, BoxSet) else BoxSet(boxes)
    if len(box_set) == 0:
        return np.full(s.shape[:-2], np.inf)
    dist = box_set.segment_distances(s, ends)  # (..., n, nb)
    result: FloatArray = (dist - rad[:, None]).min(axis=(-2, -1))
    return result


def _fcl() -> ModuleType:
    """python-fcl, or MissingExtraError naming the extra that installs it."""
    return require("fcl")


def _capsule_transform(start: FloatArray, end: FloatArray) -> tuple[fcl.Transform, float]:
    """The fcl transform of a capsule from ``start`` to ``end`` and its length.

    fcl capsules lie along their local z axis, centred on the origin, so the
    transform turns e_z onto the segment direction and moves the origin to
    the midpoint.
    """
    fcl = _fcl()
    axis = end - start
    length = float(np.linalg.norm(axis))
    center = 0.5 * (start + end)
    if length < 1e-15:
        return fcl.Transform(np.eye(3), center), 0.0
    z = axis / length
    # Rodrigues: rotation about e_z x z by the angle between them.
    v = np.array([-z[1], z[0], 0.0])
    cos_t = z[2]
    if 1.0 + cos_t < 1e-12:
        rot = np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        rot = np.eye(3) + vx + vx @ vx / (1.0 + cos_t)
    return fcl.Transform(rot, center), length


def _capsule_object(start: FloatArray, end: FloatArray, radius: float) -> fcl.CollisionObject:
    fcl = _fcl()
    tf, length = _capsule_transform(start, end)
    shape = fcl.Capsule(radius, length) if length > 0.0 else fcl.Sphere(radius)
    return fcl.CollisionObject(shape, tf)


def _box_object(box: Box) -> fcl.CollisionObject:
    fcl = _fcl()
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return fcl.CollisionObject(fcl.Box(*box.size), fcl.Transform(rot, box.center))


class FclScene:
    """The clearance question answered with python-fcl (capsules as ``fcl.Capsule``,
    boxes as ``fcl.Box``), for cross-checks and the fcl backend of ``spp bench tick``.

    Obstacle capsules and boxes are built once. For separated shapes fcl's
    capsule–capsule distance is analytic (agrees with the numpy path to
    1e-9 m and better), its capsule–box distance is GJK (about 1e-5 m); for
    overlaps fcl's signed distance (EPA) gives the depth, negative.
    """

    def __init__(self, obstacles: Capsules, boxes: Sequence[Box] = ()) -> None:
        self._obstacles = [
            _capsule_object(s, e, float(r))
            for s, e, r in zip(obstacles.starts, obstacles.ends, obstacles.radii, strict=True)
        ]
        self._boxes = [_box_object(b) for b in boxes]
        self._moving: dict[tuple[float, float], fcl.CollisionObject] = {}

    @staticmethod
    def _distance(a: fcl.CollisionObject, b: fcl.CollisionObject) -> float:
        # Unsigned first: fcl's capsule-capsule distance is then analytic (exact
        # to rounding); only for overlaps ask for the (EPA) signed depth. A
        # fresh DistanceResult each call: fcl keeps the smallest distance seen.
        fcl = _fcl()
        d = float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))
        if d > 0.0:
            return d
        request = fcl.DistanceRequest(enable_signed_distance=True)
        return min(float(fcl.distance(a, b, request, fcl.DistanceResult())), 0.0)

    def _clearance(
        self,
        starts: FloatArray,
        ends: FloatArray,
        radii: FloatArray,
        targets: list[fcl.CollisionObject],
        capsule_mask: Sequence[bool] | None,
    ) -> FloatArray:
        batch = starts.shape[:-2]
        flat_s = starts.reshape(-1, *starts.shape[-2:])
        flat_e = ends.reshape(-1, *ends.shape[-2:])
        out = np.full(flat_s.shape[0], np.inf)
        n = flat_s.shape[1]
        use = [True] * n if capsule_mask is None else list(capsule_mask)
        if not targets:
            return out.reshape(batch)
        for k in range(flat_s.shape[0]):
            best = np.inf
            for i in range(n):
                if not use[i]:
                    continue
                obj = self._moving_object(flat_s[k, i], flat_e[k, i], float(radii[i]))
                for target in targets:
                    best = min(best, self._distance(obj, target))
            out[k] = best
        return out.reshape(batch)

    def _moving_object(
        self, start: FloatArray, end: FloatArray, radius: float
    ) -> fcl.CollisionObject:
        """A capsule object for the query, reusing the geometry of equal capsules (a link's
        length and radius never change; only its transform does)."""
        tf, length = _capsule_transform(start, end)
        key = (round(length, 12), radius)
        obj = self._moving.get(key)
        if obj is None:
            fcl = _fcl()
            shape = fcl.Capsule(radius, length) if length > 0.0 else fcl.Sphere(radius)
            obj = fcl.CollisionObject(shape, tf)
            self._moving[key] = obj
        else:
            obj.setTransform(tf)
        return obj

    def capsule_clearance(self, starts: ArrayLike, ends: ArrayLike, radii: ArrayLike) -> FloatArray:
        """As :func:`capsule_clearance`: capsule sets (..., n, 3), radii (n,) -> (...,) metres."""
        return self._clearance(
            np.asarray(starts, dtype=np.float64),
            np.asarray(ends, dtype=np.float64),
            np.asarray(radii, dtype=np.float64),
            self._obstacles,
            None,
        )

    def box_clearance(
        self,
        starts: ArrayLike,
        ends: ArrayLike,
        radii: ArrayLike,
        capsule_mask: Sequence[bool] | None = None,
    ) -> FloatArray:
        """As :func:`capsule_box_clearance`, for the capsules selected by ``capsule_mask``."""
        return self._clearance(
            np.asarray(starts, dtype=np.float64),
            np.asarray(ends, dtype=np.float64),
            np.asarray(radii, dtype=np.float64),
            self._boxes,
            capsule_mask,
        )
