"""Distances between capsules and boxes: an exact batched numpy path and python-fcl.

The collision model (DESIGN.md §2, the paper's "semi-spherical cylinders")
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
  numpy path and as the second backend of ``spp bench tick``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import fcl
import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError

__all__ = [
    "Box",
    "BoxSet",
    "Capsules",
    "FclScene",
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
_TINY = 1e-300


def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", x, y)  # type: ignore[no-any-return]


def _unit(x: FloatArray) -> FloatArray:
    """Clamp to [0, 1] (np.clip's wrapper costs more than two ufuncs on small arrays)."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def _min_sq_distance(
    a: FloatArray, b: FloatArray, c: FloatArray, e: FloatArray, f: FloatArray, rr: FloatArray
) -> FloatArray:
    """Minimum over s, t in [0, 1] of |r + s d1 - t d2|^2 from its six dot products.

    ``a = d1·d1, b = d1·d2, c = d1·r, e = d2·d2, f = d2·r, rr = r·r``. The
    function is a convex quadratic on the unit square, so its minimum is the
    interior stationary point when that lies inside, else on an edge; each
    edge's minimum is a point-to-segment projection. We evaluate all five
    candidates and take the smallest, which is exact for parallel and
    degenerate (zero-length) segments as well.
    """
    inv_a = 1.0 / np.maximum(a, _TINY)
    inv_e = 1.0 / np.maximum(e, _TINY)
    two_c = 2.0 * c
    two_f = 2.0 * f
    # Edges s = 0 and s = 1 (project p0, p1 onto q), t = 0 and t = 1 (q0, q1 onto p).
    t0 = _unit(f * inv_e)
    t1 = _unit((f + b) * inv_e)
    s2 = _unit(-c * inv_a)
    s3 = _unit((b - c) * inv_a)
    best = t0 * (e * t0 - two_f)
    best = np.minimum(best, a + two_c + t1 * (e * t1 - two_f - 2.0 * b))
    best = np.minimum(best, s2 * (a * s2 + two_c))
    best = np.minimum(best, s3 * (a * s3 + two_c - 2.0 * b) + e - two_f)
    # Interior stationary point, where the segments are not (nearly) parallel.
    denom = a * e - b * b
    ok = denom > _PARALLEL_SIN2 * a * e
    inv_d = 1.0 / np.where(ok, denom, np.inf)
    si = (b * f - c * e) * inv_d
    ti = (a * f - b * c) * inv_d
    inside = ok & (si >= 0.0) & (si <= 1.0) & (ti >= 0.0) & (ti <= 1.0)
    qi = si * (a * si + two_c - 2.0 * b * ti) + ti * (e * ti - two_f)
    best = np.minimum(best, np.where(inside, qi, np.inf))
    result: FloatArray = np.maximum(best + rr, 0.0)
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
    ok = denom > _PARALLEL_SIN2 * a * e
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


@dataclass(frozen=True)
class Capsules:
    """A set of m capsules: segment ``starts`` (m, 3), ``ends`` (m, 3), ``radii`` (m,), metres."""

    starts: FloatArray
    ends: FloatArray
    radii: FloatArray
    _dirs: FloatArray = field(init=False, repr=False, compare=False)
    _len2: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        starts = np.ascontiguousarray(self.starts, dtype=np.float64).reshape(-1, 3)
        ends = np.ascontiguousarray(self.ends, dtype=np.float64).reshape(-1, 3)
        radii = np.ascontiguousarray(self.radii, dtype=np.float64).reshape(-1)
        if not (starts.shape == ends.shape and radii.shape == (starts.shape[0],)):
            raise ConfigError(
                f"Capsules: starts {starts.shape}, ends {ends.shape} and radii {radii.shape} "
                "must be (m, 3), (m, 3), (m,)"
            )
        if np.any(radii < 0) or not np.all(np.isfinite(radii)):
            raise ConfigError(f"Capsules: radii must be finite and >= 0, got {radii.tolist()}")
        if not (np.all(np.isfinite(starts)) and np.all(np.isfinite(ends))):
            raise ConfigError("Capsules: starts and ends must be finite")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "ends", ends)
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "_dirs", ends - starts)
        object.__setattr__(self, "_len2", _dot(ends - starts, ends - starts))

    @classmethod
    def empty(cls) -> Capsules:
        """No capsules."""
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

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


def capsule_clearances(
    starts: ArrayLike, ends: ArrayLike, radii: ArrayLike, obstacles: Capsules
) -> FloatArray:
    """Each capsule's smallest surface distance to all obstacle capsules.

    ``starts``, ``ends`` (..., 3) and ``radii`` (broadcastable to ``...``)
    describe any batch of capsules; returns (...) metres (negative = overlap,
    ``inf`` when there are no obstacles). One broadcast evaluation over all
    (capsule, obstacle) pairs, no Python loop. The squared distance comes from
    the expanded quadratic, so it is exact to rounding for separated segments
    but only to about 1e-8 m where two segments touch (deep overlap), which
    no decision depends on.
    """
    s = np.asarray(starts, dtype=np.float64)
    e = np.asarray(ends, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    batch = s.shape[:-1]
    if len(obstacles) == 0:
        return np.full(batch, np.inf)
    # Component-wise (x, y, z separately): cheaper than einsum on these small arrays.
    d1 = e - s
    d1x, d1y, d1z = d1[..., 0, None], d1[..., 1, None], d1[..., 2, None]  # (..., 1)
    d2x, d2y, d2z = obstacles._dirs.T  # (m,)
    rx = s[..., 0, None] - obstacles.starts[:, 0]  # (..., m)
    ry = s[..., 1, None] - obstacles.starts[:, 1]
    rz = s[..., 2, None] - obstacles.starts[:, 2]
    sq = _min_sq_distance(
        d1x * d1x + d1y * d1y + d1z * d1z,
        d1x * d2x + d1y * d2y + d1z * d2z,
        d1x * rx + d1y * ry + d1z * rz,
        obstacles._len2,
        rx * d2x + ry * d2y + rz * d2z,
        rx * rx + ry * ry + rz * rz,
    )
    surface = np.sqrt(sq) - obstacles.radii
    result: FloatArray = surface.min(axis=-1) - rad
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


@dataclass(frozen=True)
class Box:
    """A static box obstacle: ``center`` (3,) and full ``size`` (3,) in metres, turned by
    ``yaw_rad`` about the vertical axis through its centre."""

    center: FloatArray
    size: FloatArray
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        center = np.asarray(self.center, dtype=np.float64)
        size = np.asarray(self.size, dtype=np.float64)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ConfigError(f"Box: center must be 3 finite numbers, got {center.tolist()}")
        if size.shape != (3,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
            raise ConfigError(f"Box: size must be 3 positive numbers, got {size.tolist()}")
        if not np.isfinite(self.yaw_rad):
            raise ConfigError(f"Box: yaw_rad must be finite, got {self.yaw_rad}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))


class BoxSet:
    """Boxes stacked into arrays for batched queries (built once per scene)."""

    def __init__(self, boxes: Sequence[Box]) -> None:
        self.boxes = tuple(boxes)
        self.centers = np.array([b.center for b in self.boxes]).reshape(-1, 3)
        self.halves = np.array([b.size / 2.0 for b in self.boxes]).reshape(-1, 3)
        yaw = np.array([b.yaw_rad for b in self.boxes], dtype=np.float64)
        self.cos_yaw = np.cos(yaw)
        self.sin_yaw = np.sin(yaw)
        self.tops = self.centers[:, 2] + self.halves[:, 2]

    def __len__(self) -> int:
        return len(self.boxes)

    def segment_distances(self, p0: ArrayLike, p1: ArrayLike) -> FloatArray:
        """Exact distances from segments ``p0-p1`` (..., 3) to every box -> (..., nb), metres."""
        p0a = np.asarray(p0, dtype=np.float64)[..., None, :]
        p1a = np.asarray(p1, dtype=np.float64)[..., None, :]
        return _segment_box_distance_stacked(
            p0a, p1a, self.centers, self.halves, self.cos_yaw, self.sin_yaw
        )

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


def _segment_box_distance_stacked(
    p0: FloatArray,
    p1: FloatArray,
    centers: FloatArray,
    halves: FloatArray,
    cos_yaw: FloatArray,
    sin_yaw: FloatArray,
) -> FloatArray:
    """Distance from segments (..., 1, 3) to boxes (nb, ...) -> (..., nb); exact.

    In the box frame the squared distance of p(t) = A + t B to the box is
    convex and piecewise quadratic in t, with pieces that change where a
    coordinate crosses a face plane (at most six knots, plus the ends). Its
    derivative ``g(t) = 2 sum_i B_i (p_i - clamp(p_i))`` is therefore
    non-decreasing and linear between knots: the minimiser is the end where g
    does not change sign, or the root of g between the last knot with g <= 0
    and the first with g > 0 (consecutive knots), found by linear interpolation.
    """
    rel0 = p0 - centers
    rel1 = p1 - centers
    x0 = cos_yaw * rel0[..., 0] + sin_yaw * rel0[..., 1]
    y0 = cos_yaw * rel0[..., 1] - sin_yaw * rel0[..., 0]
    x1 = cos_yaw * rel1[..., 0] + sin_yaw * rel1[..., 1]
    y1 = cos_yaw * rel1[..., 1] - sin_yaw * rel1[..., 0]
    a = np.stack([x0, y0, rel0[..., 2] + 0.0 * x0], axis=-1)
    b = np.stack([x1 - x0, y1 - y0, rel1[..., 2] - rel0[..., 2] + 0.0 * x0], axis=-1)
    moving = np.abs(b) > _TINY
    inv_b = 1.0 / np.where(moving, b, np.inf)
    knots = np.concatenate(
        [
            np.zeros((*a.shape[:-1], 1)),
            np.ones((*a.shape[:-1], 1)),
            (-halves - a) * inv_b,
            (halves - a) * inv_b,
        ],
        axis=-1,
    )
    knots = _unit(knots)  # (..., 8); unsorted is fine, g is monotone
    h = halves[..., None, :]
    pts = a[..., None, :] + knots[..., None] * b[..., None, :]  # (..., 8, 3)
    gap = pts - np.minimum(np.maximum(pts, -h), h)
    g = _dot(gap, b[..., None, :])  # (..., 8), half the derivative
    below = g <= 0.0
    t_lo = np.where(below, knots, -1.0).max(axis=-1)
    t_hi = np.where(below, 2.0, knots).min(axis=-1)
    g_lo = np.where(below & (knots == t_lo[..., None]), g, -np.inf).max(axis=-1)
    g_hi = np.where(~below & (knots == t_hi[..., None]), g, np.inf).min(axis=-1)
    # All g > 0: minimum at t = 0; all g <= 0: at t = 1; else the root.
    bracketed = (t_lo >= 0.0) & (t_hi <= 1.0)
    span = np.where(bracketed, g_hi - g_lo, 1.0)
    frac = np.where(bracketed & (span > 0.0), np.where(bracketed, -g_lo, 0.0) / span, 0.0)
    root = np.where(bracketed, t_lo + frac * (t_hi - t_lo), 0.0)
    t = np.where(t_lo < 0.0, 0.0, np.where(t_hi > 1.0, 1.0, root))
    p = a + t[..., None] * b
    gap_t = p - np.minimum(np.maximum(p, -halves), halves)
    result: FloatArray = np.sqrt(_dot(gap_t, gap_t))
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


def _capsule_transform(start: FloatArray, end: FloatArray) -> tuple[fcl.Transform, float]:
    """The fcl transform of a capsule from ``start`` to ``end`` and its length.

    fcl capsules lie along their local z axis, centred on the origin, so the
    transform turns e_z onto the segment direction and moves the origin to
    the midpoint.
    """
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
    tf, length = _capsule_transform(start, end)
    shape = fcl.Capsule(radius, length) if length > 0.0 else fcl.Sphere(radius)
    return fcl.CollisionObject(shape, tf)


def _box_object(box: Box) -> fcl.CollisionObject:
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

    @staticmethod
    def _distance(a: fcl.CollisionObject, b: fcl.CollisionObject) -> float:
        # Unsigned first: fcl's capsule-capsule distance is then analytic (exact
        # to rounding); only for overlaps ask for the (EPA) signed depth. A
        # fresh DistanceResult each call: fcl keeps the smallest distance seen.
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
        for k in range(flat_s.shape[0]):
            best = np.inf
            for i in range(n):
                if not use[i]:
                    continue
                obj = _capsule_object(flat_s[k, i], flat_e[k, i], float(radii[i]))
                for target in targets:
                    best = min(best, self._distance(obj, target))
            out[k] = best
        return out.reshape(batch)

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
