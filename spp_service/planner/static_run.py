"""The reactive step repeated in a static scene, compiled: a whole task in one call.

Problem 1 (paper Section 3.1; docs/design.md §6) runs a strategy on situations
whose obstacles never move: tick after tick of :func:`plan_step` until the
robot arrives or a fault ends the task. In Python every tick pays the
interpreter (candidates, the scene call, the choice); here the loop, the
candidates, the scene's kinematics, distances and validity and the choice
all run in one compiled function (numba), so a task costs about as much as
its distance computations. A tick scores its candidates in the order of
preference and stops at the first that qualifies
(:func:`spp_service.model.compiled.qualifies`): mostly one candidate a tick.

It is the compiled step of :func:`spp_service.planner.step.plan_step`
(:func:`spp_service.model.compiled.candidates` and
:func:`~spp_service.model.compiled.choose`) in the loop of
:func:`spp_service.offline.problem1.evaluate`, step for step: the
candidates (eq. 12, diagonals scaled to Δ, the goal itself within Δ), the
order of the behaviours, the faults (direction change, hold, budget) and the
cycle test (a state seen before, to 1e-8 rad, repeats for ever). The
outcomes are compared with the Python loop in tests/planner/test_static_run.py.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from spp_service.model.compiled import (
    CANDIDATES,
    SCORED_CLEARANCE,
    SCORED_ROWS,
    STEP_DIRECTION_CHANGED,
    STEP_HOLD,
    WARM_UP_PARTS,
    candidates,
    choose,
    jit,
    jit_no_alloc,
    scoring_of,
)
from spp_service.model.scene import Scene
from spp_service.planner.step import StepParams
from spp_service.planner.subspace import Subspace

__all__ = ["REASONS", "KernelCounts", "StaticRun", "kernel_counts", "run_static", "warm_up"]

FloatArray = NDArray[np.float64]

REASONS = ("none", "direction-changed", "time-over", "cycle", "hold")
"""The end of a run, by code: arrived, or the fault that ended it (Sections 2.2, 2.3)."""


class StaticRun(NamedTuple):
    """A task in a static scene: ``success``, ``reason`` (:data:`REASONS`), ``steps`` taken
    (ticks, the last one included) and the smallest clearance ``min_clearance_m`` (m) of the
    configurations moved to (inf when none).

    A named tuple rather than a frozen dataclass, whose ``__init__`` sets each field
    through ``object.__setattr__``: a whole task costs well under a tenth of a
    millisecond, and that took a few microseconds of it.
    """

    success: bool
    reason: str
    steps: int
    min_clearance_m: float


@jit_no_alloc
def _walk(
    q: FloatArray,
    subspace: FloatArray,
    delta: float,
    h: float,
    budget: int,
    direction: int,
    cycle_scale: float,
    q5: FloatArray,
    keys: NDArray[np.int64],
    key: NDArray[np.int64],
    scoring: Any,
) -> tuple[bool, int, int, float]:
    """The loop of :func:`_run` in the room it allocated: ``q`` moves, ``q5`` holds a tick's
    candidates (n columns written, the rest zero, as the scene scores them), ``keys`` the
    states seen (a row each), ``key`` this one.

    Compiled without numba's runtime (:func:`~spp_service.model.compiled.jit_no_alloc`),
    so rows are copied element by element: a slice assignment would allocate a
    temporary."""
    n = q.shape[0]
    min_clear = math.inf
    steps = 0
    n_keys = 0
    clearance, scored = scoring[SCORED_CLEARANCE], scoring[SCORED_ROWS]
    while steps < budget:
        key[0] = direction
        for j in range(n):
            key[1 + j] = np.int64(np.round(q[j] * cycle_scale))
        for r in range(n_keys):
            same = True
            for j in range(n + 1):
                if keys[r, j] != key[j]:
                    same = False
                    break
            if same:
                return False, 3, steps, min_clear
        for j in range(n + 1):
            keys[n_keys, j] = key[j]
        n_keys += 1
        within = candidates(q, subspace, delta, q5)
        for r in range(CANDIDATES):
            scored[r] = False
        steps += 1
        behaviour, chosen, direction = choose(q5, direction, h, scoring)
        if behaviour == STEP_DIRECTION_CHANGED:
            return False, 1, steps, min_clear
        if behaviour == STEP_HOLD:
            return False, 4, steps, min_clear
        min_clear = min(min_clear, clearance[chosen])
        for j in range(n):
            q[j] = q5[chosen, j]
        if within and chosen == 0:
            return True, 0, steps, min_clear
    return False, 2, steps, min_clear  # time over


@jit
def _run(
    q0: FloatArray,
    subspace: FloatArray,
    delta: float,
    h: float,
    budget: int,
    direction: int,
    cycle_scale: float,
    robot: FloatArray,
    site: FloatArray,
    obs_s: FloatArray,
    obs_e: FloatArray,
    obs_r: FloatArray,
    boxes: FloatArray,
) -> tuple[bool, int, int, float]:
    """A whole task: the room for :func:`_walk`, then the walk."""
    n = q0.shape[0]
    keys = np.empty((budget + 1, n + 1), dtype=np.int64)
    q5 = np.zeros((CANDIDATES, 5))
    scoring = scoring_of(robot, site, obs_s, obs_e, obs_r, boxes)
    key = np.empty(n + 1, dtype=np.int64)
    return _walk(
        q0.copy(), subspace, delta, h, budget, direction, cycle_scale, q5, keys, key, scoring
    )


def run_static(
    q0: FloatArray,
    subspace: Subspace,
    scene: Scene,
    params: StepParams,
    budget: int,
    cycle_scale: float = 1e8,
    local_direction: int = 1,
) -> StaticRun:
    """Repeat the reactive step from ``q0`` in ``subspace`` until arrival or a fault.

    ``scene`` must use the numba backend (:meth:`Scene.kernel_inputs`);
    ``budget`` ticks at most; states equal after rounding ``q * cycle_scale``
    (with the same local direction) count as a cycle. Raises ConfigError for
    a scene the kernels cannot take.
    """
    success, code, steps, min_clear = _run(
        np.ascontiguousarray(q0, dtype=np.float64),
        subspace.packed,
        float(params.delta_rad),
        float(params.h_m),
        int(budget),
        int(local_direction),
        float(cycle_scale),
        *scene.kernel_inputs(),
    )
    return StaticRun(success, REASONS[code], steps, min_clear)  # numba returns Python scalars


def warm_up(parts: Sequence[str] = WARM_UP_PARTS) -> None:
    """Compile (or load from the cache) the compiled kernels, this module's run with the
    "step" part, with inputs of the real types (:func:`spp_service.model.compiled.warm_up`)."""
    from spp_service.model import compiled
    from spp_service.model.cell import load_cell
    from spp_service.planner.params import default_step_params
    from spp_service.planner.subspace import alpha_subspace

    compiled.warm_up(parts)
    if "step" not in parts:
        return
    cell = load_cell("paper-0.8")
    scene = Scene.in_cell(cell, cell.robots[0].id)
    qi = np.zeros(3)
    run_static(qi, alpha_subspace(qi, qi + 0.3, 1.0), scene, default_step_params(), budget=2)


class KernelCounts(NamedTuple):
    """The compiled kernels' specialisations this process has: ``loaded`` from numba's on-disk
    cache, ``compiled`` here (the cache had none for its source and argument types)."""

    loaded: int
    compiled: int


def kernel_counts() -> KernelCounts:
    """How many specialisations of spp's compiled kernels were loaded or compiled so far.

    Every numba dispatcher of every imported ``spp_service`` module counts (the
    planner's, and any other module's a warm-up calls): numba keeps, per
    dispatcher, the signatures it loaded from its cache (``stats.cache_hits``)
    and those it had to compile (``stats.cache_misses``, counted when the
    compilation starts). Safe to call from another thread while a warm-up runs.
    """
    from numba.core.dispatcher import Dispatcher

    seen: set[int] = set()
    loaded = compiled = 0
    for name, module in list(sys.modules.items()):
        if module is None or not (name == "spp_service" or name.startswith("spp_service.")):
            continue
        for value in list(vars(module).values()):
            if not isinstance(value, Dispatcher) or id(value) in seen:
                continue
            seen.add(id(value))
            stats = value.stats
            loaded += sum(dict(stats.cache_hits).values())
            compiled += sum(dict(stats.cache_misses).values())
    return KernelCounts(loaded, compiled)
