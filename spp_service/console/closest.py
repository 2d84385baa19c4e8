"""Where two arms come closest: the distance and the two surface points that realise it.

The replay marks the run's closest approach and the snapshot draws it, so
both need the points, not only the distance the planner's
:func:`~spp_service.model.geometry.capsule_clearance` gives. Same capsules
(:func:`spp_service.model.robot.capsules`), same surface distance (segment
distance minus both radii; negative = overlap), evaluated over a whole batch
of ticks at once with numpy: no Python loop over ticks or capsule pairs.
Lengths in metres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.model.robot import RobotParams, capsules

FloatArray = NDArray[np.float64]

#: Squared lengths below this (m²) count as a point, not a segment.
_EPS = 1e-18
#: Ticks evaluated at once by :func:`closest_approach`.
_BLOCK = 4096


@dataclass(frozen=True)
class ArmPose:
    """One arm as placed in the cell: its geometry, base (m) and yaw (rad)."""

    id: str
    params: RobotParams
    base_m: tuple[float, float, float]
    yaw_rad: float


@dataclass(frozen=True)
class Approach:
    """The closest approach of two arms: ``a`` < ``b``, at batch index ``index``.

    ``distance_m`` surface to surface (negative = overlap); ``point_a`` on
    ``a``'s surface, ``point_b`` on ``b``'s (m, world frame).
    """

    a: str
    b: str
    index: int
    distance_m: float
    point_a: tuple[float, float, float]
    point_b: tuple[float, float, float]


def segment_closest_points(
    p1: ArrayLike, q1: ArrayLike, p2: ArrayLike, q2: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The closest points of segments ``p1-q1`` and ``p2-q2`` (..., 3), broadcast.

    Ericson's clamped closest-point method, branch-free over the batch; a
    segment of zero length is its point. Returns ``(c1, c2)`` (..., 3).
    """
    a0 = np.asarray(p1, dtype=np.float64)
    b0 = np.asarray(p2, dtype=np.float64)
    d1 = np.asarray(q1, dtype=np.float64) - a0
    d2 = np.asarray(q2, dtype=np.float64) - b0
    r = a0 - b0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    a_ok, e_ok = a > _EPS, e > _EPS
    a_safe, e_safe = np.where(a_ok, a, 1.0), np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > _EPS * np.maximum(a * e, _EPS), (b * f - c * e) / denom, 0.0)
    s = np.clip(s, 0.0, 1.0)
    t = (b * s + f) / e_safe
    s = np.where(t < 0.0, np.clip(-c / a_safe, 0.0, 1.0), s)
    s = np.where(t > 1.0, np.clip((b - c) / a_safe, 0.0, 1.0), s)
    t = np.clip(t, 0.0, 1.0)
    # a point (no length) against a segment, either way round
    s = np.where(a_ok, s, 0.0)
    t = np.where(e_ok, t, 0.0)
    s = np.where(a_ok & ~e_ok, np.clip(-c / a_safe, 0.0, 1.0), s)
    t = np.where(~a_ok & e_ok, np.clip(f / e_safe, 0.0, 1.0), t)
    c1 = a0 + d1 * s[..., None]
    c2 = b0 + d2 * t[..., None]
    return c1, c2


def arm_capsules(arm: ArmPose, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The arm's capsule segments at ``q`` (..., 5 rad): starts and ends (..., 4, 3)."""
    return capsules(arm.params, np.asarray(arm.base_m), arm.yaw_rad, np.asarray(q))


def pair_approach(
    a: ArmPose, qa: ArrayLike, b: ArmPose, qb: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Arms ``a`` and ``b`` at a batch of configurations ``qa``, ``qb`` (T, 5).

    Returns the surface distance per tick (T,) and the two surface points
    (T, 3) each: on ``a`` and on ``b``.
    """
    sa, ea = arm_capsules(a, np.atleast_2d(qa))
    sb, eb = arm_capsules(b, np.atleast_2d(qb))
    ra = np.asarray(a.params.radii_m, dtype=np.float64)
    rb = np.asarray(b.params.radii_m, dtype=np.float64)
    # every capsule of a (axis -3) against every capsule of b (axis -2)
    c1, c2 = segment_closest_points(
        sa[..., :, None, :], ea[..., :, None, :], sb[..., None, :, :], eb[..., None, :, :]
    )
    gap = c2 - c1
    length = np.sqrt(np.einsum("...i,...i->...", gap, gap))
    surface = length - ra[:, None] - rb[None, :]
    t_n = surface.shape[0]
    flat = surface.reshape(t_n, -1)
    best = np.argmin(flat, axis=1)
    rows = np.arange(t_n)
    i, j = np.unravel_index(best, surface.shape[1:])
    p1, p2, d = c1[rows, i, j], c2[rows, i, j], length[rows, i, j]
    unit = np.where(d[:, None] > 1e-12, (p2 - p1) / np.where(d > 1e-12, d, 1.0)[:, None], 0.0)
    on_a = p1 + unit * ra[i][:, None]
    on_b = p2 - unit * rb[j][:, None]
    return flat[rows, best], on_a, on_b


def closest_approach(arms: Sequence[ArmPose], q: Mapping[str, ArrayLike]) -> Approach | None:
    """The smallest robot-robot distance over a batch of ticks, with its two points.

    ``q``: each robot's configurations (T, 5) rad, the same T for all (a
    single configuration (5,) is a batch of one). Robots missing from ``q``
    are left out; None when fewer than two remain.
    """
    present = sorted((arm for arm in arms if arm.id in q), key=lambda arm: arm.id)
    qs = {arm.id: np.atleast_2d(np.asarray(q[arm.id], dtype=np.float64)) for arm in present}
    best: Approach | None = None
    for n, arm_a in enumerate(present):
        for arm_b in present[n + 1 :]:
            ticks = min(qs[arm_a.id].shape[0], qs[arm_b.id].shape[0])
            # in blocks of ticks: a long recording's temporaries stay a few MB
            for lo in range(0, ticks, _BLOCK):
                hi = min(lo + _BLOCK, ticks)
                dist, on_a, on_b = pair_approach(
                    arm_a, qs[arm_a.id][lo:hi], arm_b, qs[arm_b.id][lo:hi]
                )
                k = int(np.argmin(dist))
                if best is None or dist[k] < best.distance_m:
                    best = Approach(
                        a=arm_a.id,
                        b=arm_b.id,
                        index=lo + k,
                        distance_m=float(dist[k]),
                        point_a=(float(on_a[k, 0]), float(on_a[k, 1]), float(on_a[k, 2])),
                        point_b=(float(on_b[k, 0]), float(on_b[k, 1]), float(on_b[k, 2])),
                    )
    return best
