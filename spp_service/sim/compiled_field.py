"""The potential fields' motion test, compiled: one call instead of a dozen array operations.

:func:`spp_service.sim.potential_fields._motion_clear` asks, several times a
tick of every field planner, whether a step's joint-linear motion stays within
the joint limits and keeps the tool tip and the wrist above the working
surface at :data:`~spp_service.sim.potential_fields._SAMPLES` points along it.
:func:`motion_clear` computes the same test with the same arithmetic in the
same order (the compiled kinematics ``compiled._fk_one``, the boxes'
footprints as :meth:`spp_service.model.geometry.BoxSet.top_below` tests
them), so its answer is the same, bit for bit.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from spp_service.model import compiled
from spp_service.model.compiled import jit
from spp_service.model.geometry import Box, box_set

FloatArray = NDArray[np.float64]

__all__ = ["floor_boxes", "motion_clear"]


@functools.lru_cache(maxsize=64)
def floor_boxes(boxes: tuple[Box, ...]) -> FloatArray:
    """The boxes' footprints and tops packed for :func:`motion_clear`: (nb, 7) rows of
    centre x, centre y, cos yaw, sin yaw, half length, half width, top z (m)."""
    bs = box_set(boxes)
    out = np.empty((len(bs.boxes), 7))
    if len(bs.boxes):
        out[:, 0] = bs.centers[:, 0]
        out[:, 1] = bs.centers[:, 1]
        out[:, 2] = bs.cos_yaw
        out[:, 3] = bs.sin_yaw
        out[:, 4] = bs.halves[:, 0]
        out[:, 5] = bs.halves[:, 1]
        out[:, 6] = bs.tops
    out.setflags(write=False)
    return out


@jit
def _floor_at(x: float, y: float, surface: float, boxes: FloatArray) -> float:
    """The working surface's height under (x, y): ``surface`` or the highest top of a box
    whose footprint holds the point."""
    top = -np.inf
    for b in range(boxes.shape[0]):
        dx = x - boxes[b, 0]
        dy = y - boxes[b, 1]
        c, s = boxes[b, 2], boxes[b, 3]
        over = abs(c * dx + s * dy) <= boxes[b, 4] and abs(c * dy - s * dx) <= boxes[b, 5]
        if over and boxes[b, 6] > top:
            top = boxes[b, 6]
    return surface if surface >= top else top


@jit
def motion_clear(
    q: FloatArray,
    q_next: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    robot: FloatArray,
    site: FloatArray,
    surface: float,
    boxes: FloatArray,
    samples: int,
    margin: float,
) -> bool:
    """Whether the motion q -> q_next (5,) keeps within [lower, upper] and keeps tool tip and
    wrist ``margin`` (m) above the working surface at ``samples`` points after q (a point
    that starts within the margin of the surface must not go below its start).

    ``robot`` and ``site`` packed as for :func:`compiled.step`; ``surface`` the cell's
    working surface z (m); ``boxes`` from :func:`floor_boxes`.
    """
    n = q.shape[0]
    for d in range(n):
        if not (q_next[d] >= lower[d]) or not (q_next[d] <= upper[d]):
            return False
    pts = np.empty((6, 3))
    path = np.empty(n)
    start_need = np.empty(2)
    for k in range(samples + 1):
        t = k / samples
        for d in range(n):
            path[d] = q[d] + t * (q_next[d] - q[d])
        compiled._fk_one(path, site[0], site[1], site[2], site[3], robot, pts)
        for c in range(2):
            p = 5 if c == 0 else 4  # tool tip, then wrist
            floor = _floor_at(pts[p, 0], pts[p, 1], surface, boxes)
            z = pts[p, 2]
            if k == 0:
                gap = z - floor
                if gap < 0.0:
                    gap = 0.0
                start_need[c] = margin if margin <= gap else gap
            elif not (z >= floor + start_need[c]):
                return False
    return True
