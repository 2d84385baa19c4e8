"""The on-line reactive step (paper Section 2.3, eq. 12; docs/design.md §4).

Every tick (0.2 s) a robot moves at most one step of length Δ inside its
R-subspace. In plane coordinates ``x`` (see :class:`Subspace`), with
``uF = (xf - x)/|xf - x|`` towards the goal and ``uT = (−b, a)`` for
``uF = (a, b)``, the candidates for local direction ``s`` are, in order::

    Δ uF,   Δ (uF + s uT)/√2,   Δ s uT,   Δ (−uF + s uT)/√2,   −Δ uF

The diagonals are scaled back to length Δ (÷√2), so a tick never moves more
than Δ in joint space and h's derivation (:mod:`spp_service.planner.params`)
holds for every candidate. ``s = −1`` is eq. 12 as printed (the paper's
"right"); ``s = +1`` detours along +u2 first.

Behaviours, in order:

1. *go to goal* (GOAL): the first candidate qualifies — clearance > h and
   :meth:`Scene.valid` (joint limits, tool above the tables). Within Δ of the
   goal the first candidate is the goal itself: the robot arrives by stepping
   onto ``qf`` when that is clear (``arrived=True``).
2. *go around obstacle* (AROUND): the first qualifying later candidate.
3. *change local direction* (DIRECTION_CHANGED): none qualifies; s = −s and
   the candidates of −s are tried (the paper counts this as a strategy fault).
4. HOLD: still none; stay this tick (``q_next = q``), local direction kept.

All candidates of both directions and the current configuration are scored
in one batched :meth:`Scene.evaluate` call (the 0.2 s hot path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.scene import Scene
from spp_service.planner.subspace import Subspace

__all__ = ["Behaviour", "StepParams", "StepResult", "plan_step"]

FloatArray = NDArray[np.float64]

# Candidate rows in the plane basis (uF, uT): index 0 is shared by both local
# directions; rows 1-4 belong to s = +1, rows 5-8 to s = -1 (uT replaced by -uT).
# Row 8 repeats row 4 (−ΔuF belongs to both directions); evaluating it twice
# keeps the index arithmetic trivial and costs one row. The compiled step reads
# the same table.
_OFFSETS = compiled.STEP_OFFSETS
_ORDER = {1: (0, 1, 2, 3, 4), -1: (0, 5, 6, 7, 8)}
_CURRENT = len(_OFFSETS)  # the last evaluated row is q itself (for HOLD)


class Behaviour(StrEnum):
    """What the step did (Section 2.3)."""

    GOAL = "goal"
    AROUND = "around"
    DIRECTION_CHANGED = "direction-changed"
    HOLD = "hold"


# The compiled step's answer (compiled.STEP_*) as a behaviour.
_COMPILED_BEHAVIOUR = {
    compiled.STEP_GOAL: Behaviour.GOAL,
    compiled.STEP_AROUND: Behaviour.AROUND,
    compiled.STEP_DIRECTION_CHANGED: Behaviour.DIRECTION_CHANGED,
    compiled.STEP_HOLD: Behaviour.HOLD,
}


@dataclass(frozen=True)
class StepParams:
    """Step length ``delta_rad`` (joint-space norm per tick, rad) and clearance threshold
    ``h_m`` (m); defaults in :func:`spp_service.planner.params.default_step_params`."""

    delta_rad: float
    h_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delta_rad) and self.delta_rad > 0.0):
            raise ConfigError(f"StepParams.delta_rad must be > 0, got {self.delta_rad}")
        if not (math.isfinite(self.h_m) and self.h_m >= 0.0):
            raise ConfigError(f"StepParams.h_m must be >= 0, got {self.h_m}")


@dataclass(frozen=True)
class StepResult:
    """The outcome of one tick.

    ``q_next`` (n,) rad; ``clearance_m`` is the clearance at ``q_next`` (at
    ``q`` for HOLD; ``inf`` when nothing is around); ``local_direction`` the
    direction to use next tick; ``arrived`` whether ``q_next`` is the goal.
    """

    q_next: FloatArray
    behaviour: Behaviour
    clearance_m: float
    local_direction: int
    arrived: bool


def plan_step(
    q: ArrayLike,
    subspace: Subspace,
    local_direction: int,
    scene: Scene,
    params: StepParams,
) -> StepResult:
    """One reactive step from ``q`` inside ``subspace`` (eq. 12; module docstring).

    Candidates ``ΔuF, Δ(uF + s uT)/√2, Δ s uT, Δ(−uF + s uT)/√2, −ΔuF``: the
    diagonals are scaled back to length Δ, so no step is longer than Δ. All
    candidates of both local directions, and ``q`` itself, are scored in one
    batched :meth:`Scene.evaluate` call (clearance and validity together); on
    a compiled scene (:attr:`Scene.compiled`) a 5-DoF step is one call of
    :func:`spp_service.model.compiled.step`, which scores the candidates in
    the order of preference and stops at the first that qualifies (the same
    decision).
    ``q`` (n,) rad has the subspace's dimension (5, or 3 for Problem 1, which
    the scene expands). A ``q`` off the plane keeps its offset: steps are
    added in joint space along ``u1``, ``u2``. Never returns a configuration
    whose clearance is ≤ h or that is invalid, except by holding at ``q``.
    Raises ConfigError for a local direction other than ±1 or a q of the
    wrong shape.
    """
    if local_direction not in (1, -1):
        raise ConfigError(f"local_direction must be +1 or -1, got {local_direction!r}")
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != subspace.origin.shape:
        raise ConfigError(
            f"q must have the subspace's shape {subspace.origin.shape}, got {qa.shape}"
        )
    delta = params.delta_rad
    if scene.compiled and qa.shape[0] == 5:
        code, clearance_m, direction, arrived, q_next = compiled.step(
            qa, subspace.packed, local_direction, delta, params.h_m, *scene.kernel_inputs()
        )
        return StepResult(q_next, _COMPILED_BEHAVIOUR[code], clearance_m, direction, arrived)
    # Scalar by scalar, in the order of the compiled step, so both give the very same
    # candidates (a small matrix product may go through BLAS and fuse its rounding).
    x0 = x1 = 0.0
    for d, a, b in zip(
        (qa - subspace.origin).tolist(), subspace.u1.tolist(), subspace.u2.tolist(), strict=True
    ):
        x0 += d * a
        x1 += d * b
    t0, t1 = float(subspace.goal_x[0]) - x0, float(subspace.goal_x[1]) - x1
    dist_x = math.sqrt(t0 * t0 + t1 * t1)
    # At the goal itself any heading will do (the goal candidate is q itself).
    f0, f1 = (t0 / dist_x, t1 / dist_x) if dist_x > 1e-12 else (1.0, 0.0)
    uf = f0 * subspace.u1 + f1 * subspace.u2  # towards the goal, in joint space
    ut = -f1 * subspace.u1 + f0 * subspace.u2  # its normal in the plane
    cands = np.empty((_CURRENT + 1, qa.shape[0]))
    cands[:_CURRENT] = qa + delta * (_OFFSETS[:, :1] * uf + _OFFSETS[:, 1:] * ut)
    cands[_CURRENT] = qa
    goal = subspace.goal
    gap2 = 0.0
    for g in (goal - qa).tolist():
        gap2 += g * g
    within = gap2 <= delta * delta
    if within:
        cands[0] = goal
    clearance, valid = scene.evaluate(cands)
    ok = (clearance > params.h_m) & valid
    ok_list = ok.tolist()
    for direction, behaviour_first in ((local_direction, None), (-local_direction, True)):
        for rank, idx in enumerate(_ORDER[direction]):
            if not ok_list[idx]:
                continue
            if behaviour_first:
                behaviour = Behaviour.DIRECTION_CHANGED
            else:
                behaviour = Behaviour.GOAL if rank == 0 else Behaviour.AROUND
            return StepResult(
                q_next=cands[idx].copy(),
                behaviour=behaviour,
                clearance_m=float(clearance[idx]),
                local_direction=direction,
                arrived=within and idx == 0,
            )
    return StepResult(
        q_next=qa.copy(),
        behaviour=Behaviour.HOLD,
        clearance_m=float(clearance[_CURRENT]),
        local_direction=local_direction,
        arrived=False,
    )
