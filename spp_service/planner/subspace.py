"""Strategies and R-subspaces (paper Section 2.1, eqs. 1–8; docs/design.md §4).

An R-subspace is the affine plane through the start configuration ``qi``
spanned by two orthonormal directions::

    q = qi + x1 u1 + x2 u2,        u1 = (qf - qi) / |qf - qi|        (eqs. 1-2)

``u1`` runs along the M-line to the goal; ``u2`` is the detour direction that
carries the strategy. For the 5-DoF arm the user gives a vector
``v2 = (nu, alpha, beta, gamma, delta)`` (waist, shoulder, elbow, wrist pitch,
wrist roll) and ``u2`` is its Gram–Schmidt complement to ``u1``::

    u2 = (v2 - (u1·v2) u1) / |v2 - (u1·v2) u1|

(eqs. 5–7 are misprinted in the paper; this is their intent, docs/design.md §4).
For the 3-DoF arm of Problem 1 a single angle spans the family (eq. 8),
``u2 = cos(a) n1 + sin(a) n2`` with ``n1, n2`` an orthonormal basis of the
plane normal to ``u1``, ``n2 · e3 = 0`` and ``n1`` near the elbow axis (the
printed condition is swapped; Table I shows this one).

A strategy is a plane *plus* a default local direction: ``u2`` and ``-u2``
span the same plane but detour on opposite sides first. Local direction +1
detours along +u2 first (for go-up, the arm goes up).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError, PlanningError
from spp_service.model import compiled

__all__ = ["STRATEGIES", "Strategy", "Subspace", "alpha_subspace", "make_subspace"]

FloatArray = NDArray[np.float64]

_MIN_MOVE_RAD = 1e-9
"""Start and goal closer than this (joint-space norm, rad) give no M-line."""

_MIN_COMPLEMENT = 1e-3
"""The part of v2 normal to u1 must be at least this fraction of |v2| (about 0.06°)."""


@dataclass(frozen=True)
class Strategy:
    """A named strategy: the auxiliary vector ``v2`` (eq. 5, one entry per joint) and the
    default local direction (+1: detour along +u2 first; -1: eq. 12 as printed)."""

    name: str
    v2: tuple[float, ...]
    local_direction: int = 1

    def __post_init__(self) -> None:
        if self.local_direction not in (1, -1):
            raise ConfigError(
                f"Strategy {self.name!r}: local_direction must be +1 or -1, "
                f"got {self.local_direction!r}"
            )
        v2 = tuple(float(v) for v in self.v2)
        if not v2 or not all(math.isfinite(v) for v in v2) or not any(v2):
            raise ConfigError(f"Strategy {self.name!r}: v2 must be finite and non-zero, got {v2}")
        object.__setattr__(self, "v2", v2)


def _strategies(*items: Strategy) -> Mapping[str, Strategy]:
    return MappingProxyType({s.name: s for s in items})


STRATEGIES: Mapping[str, Strategy] = _strategies(
    # Table II, rows 1 and 4 (robot 1): raise shoulder, elbow and hand.
    Strategy("go-up", (0.0, 0.64, 1.0, 1.0, 0.0)),
    Strategy("go-up-0.67", (0.0, 0.67, 1.0, 1.0, 0.0)),
    # Tables II and III: lift the shoulder, fold elbow and hand in.
    Strategy("fold", (0.0, 1.0, -1.0, -1.0, 0.0)),
    Strategy("fold-r2", (0.0, 0.51, -1.0, -1.0, 0.0)),
    # Table II, rows 3 and 4 (robot 2): go up keeping the hand down.
    Strategy("go-up-hand-down", (0.0, 1.53, 1.53, -2.51, 0.0)),
)
"""The paper's strategies (Tables II and III), all with local direction +1."""


@dataclass(frozen=True)
class Subspace:
    """An R-subspace: ``q = origin + x1 u1 + x2 u2``; the goal sits at ``goal_x = (|qf-qi|, 0)``.

    ``origin``, ``u1``, ``u2`` have the configuration's dimension n (5, or 3
    for Problem 1); ``u1`` and ``u2`` are orthonormal.
    """

    origin: FloatArray
    u1: FloatArray
    u2: FloatArray
    goal_x: FloatArray
    _basis: FloatArray = field(init=False, repr=False, compare=False)
    _goal: FloatArray = field(init=False, repr=False, compare=False)
    _packed: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("origin", "u1", "u2", "goal_x"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        basis = np.stack([self.u1, self.u2])
        basis.setflags(write=False)
        object.__setattr__(self, "_basis", basis)
        goal = self.origin + self.goal_x @ basis
        goal.setflags(write=False)
        object.__setattr__(self, "_goal", goal)
        packed = compiled.pack_subspace(self.origin, basis, goal, self.goal_x)
        packed.setflags(write=False)
        object.__setattr__(self, "_packed", packed)

    @property
    def basis(self) -> FloatArray:
        """``(u1, u2)`` as rows, (2, n)."""
        return self._basis

    @property
    def goal(self) -> FloatArray:
        """The goal configuration ``qf`` (n,), read-only."""
        return self._goal

    @property
    def packed(self) -> FloatArray:
        """The subspace as the compiled step takes it (:func:`compiled.pack_subspace`)."""
        return self._packed

    def to_q(self, x: ArrayLike) -> FloatArray:
        """Configurations (..., n) of plane coordinates x (..., 2)."""
        result: FloatArray = self.origin + np.asarray(x, dtype=np.float64) @ self._basis
        return result

    def to_x(self, q: ArrayLike) -> FloatArray:
        """Plane coordinates (..., 2) of configurations q (..., n): the orthogonal projection."""
        result: FloatArray = (np.asarray(q, dtype=np.float64) - self.origin) @ self._basis.T
        return result


def _m_line(qi: ArrayLike, qf: ArrayLike) -> tuple[FloatArray, FloatArray, float]:
    a = np.asarray(qi, dtype=np.float64)
    b = np.asarray(qf, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ConfigError(
            f"qi and qf must be finite vectors of one length, got shapes {a.shape} and {b.shape}"
        )
    length = float(np.linalg.norm(b - a))
    if length < _MIN_MOVE_RAD:
        raise PlanningError(
            f"qi == qf ({np.round(a, 6).tolist()}): start and goal coincide, there is no M-line"
        )
    return a, (b - a) / length, length


_MADE: dict[tuple[bytes, bytes, bytes], Subspace] = {}
_MADE_MAX = 8192
"""Subspaces made in this process, by the bytes of ``(qi, qf, v2)``: an optimiser runs the
same tasks with the same strategy for most robots at every point it tries. A Subspace is
read only, so one may be shared; the dict is emptied when full (about 1.7 kB an entry:
at most 14 MB, also in a service that anchors a leg a task for days)."""


def make_subspace(qi: ArrayLike, qf: ArrayLike, v2: ArrayLike) -> Subspace:
    """The R-subspace of the task ``qi -> qf`` for the strategy vector ``v2`` (eqs. 1–7).

    ``u2`` is the Gram–Schmidt complement of ``v2`` to ``u1``. Raises
    PlanningError when ``qi == qf`` or when ``v2`` is (nearly) parallel to the
    M-line (its normal part below 1e-3 of its length), and ConfigError on
    mismatched shapes. The same arguments give the same (shared, read-only)
    Subspace again.
    """
    a = np.asarray(qi, dtype=np.float64)
    b = np.asarray(qf, dtype=np.float64)
    v = np.asarray(v2, dtype=np.float64)
    if not a.ndim == b.ndim == v.ndim == 1:
        return _make_subspace(a, b, v)  # raises with the shapes
    key = (a.tobytes(), b.tobytes(), v.tobytes())
    made = _MADE.get(key)
    if made is not None:
        return made
    made = _make_subspace(a, b, v)
    if len(_MADE) >= _MADE_MAX:
        _MADE.clear()
    _MADE[key] = made
    return made


def _make_subspace(qi: FloatArray, qf: FloatArray, v: FloatArray) -> Subspace:
    origin, u1, length = _m_line(qi, qf)
    if v.shape != u1.shape or not np.all(np.isfinite(v)):
        raise ConfigError(f"v2 must be {u1.shape[0]} finite numbers, got {v.tolist()}")
    norm_v = float(np.linalg.norm(v))
    w = v - (u1 @ v) * u1
    norm_w = float(np.linalg.norm(w))
    if norm_v == 0.0 or norm_w < _MIN_COMPLEMENT * norm_v:
        angle = 0.0 if norm_v == 0.0 else math.degrees(math.asin(min(1.0, norm_w / norm_v)))
        raise PlanningError(
            f"v2={v.tolist()} is parallel to the M-line u1={np.round(u1, 4).tolist()} "
            f"(angle {angle:.3g}°): the strategy spans no plane for this task"
        )
    return Subspace(origin, u1, w / norm_w, np.array([length, 0.0]))


def alpha_subspace(qi: ArrayLike, qf: ArrayLike, alpha: float) -> Subspace:
    """The 3-DoF R-subspace of eq. 8: ``u2 = cos(alpha) n1 + sin(alpha) n2``.

    ``n2`` is normal to ``u1`` with no elbow part (``n2 · e3 = 0``), signed so
    its shoulder part is positive (shoulder up; for a waist-dominated task
    ``n2 ≈ (−0.02, 0.99, 0)`` as in Table I at alpha = 1.57); ``n1`` completes
    the basis, normal to ``u1`` and ``n2``, signed so its elbow part is
    positive (``n1`` is the elbow axis made normal to ``u1``). ``alpha`` in
    radians, any value (the family is 2π-periodic; alpha and alpha + π give
    the same plane with opposite default local directions). Raises
    PlanningError for ``qi == qf`` or a task that moves the elbow only (then
    n2 is undefined), ConfigError unless both ends are 3-DoF.
    """
    origin, u1, length = _m_line(qi, qf)
    if u1.shape != (3,):
        raise ConfigError(f"alpha_subspace needs 3-DoF qi and qf, got {u1.shape[0]} joints")
    if not math.isfinite(alpha):
        raise ConfigError(f"alpha must be finite, got {alpha}")
    e3 = np.array([0.0, 0.0, 1.0])
    n2 = np.cross(e3, u1)  # normal to e3 and u1
    norm2 = float(np.linalg.norm(n2))
    if norm2 < _MIN_COMPLEMENT:
        raise PlanningError(
            f"the task moves the elbow only (u1={np.round(u1, 4).tolist()}): eq. 8 needs an M-line "
            "with a waist or shoulder part"
        )
    n2 /= norm2
    if n2[1] < 0.0 or (n2[1] == 0.0 and n2[0] < 0.0):
        n2 = -n2
    n1 = e3 - (u1 @ e3) * u1  # e3 made normal to u1; normal to n2 by construction
    n1 /= float(np.linalg.norm(n1))
    u2 = math.cos(alpha) * n1 + math.sin(alpha) * n2
    return Subspace(origin, u1, u2, np.array([length, 0.0]))
