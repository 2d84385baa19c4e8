"""The strategy planner's simulated ticks compiled as a whole, between a task's events.

:func:`spp_service.sim.simulation.run_batch` runs the strategy planner's tick
loop in Python around one compiled call per decision
(:func:`spp_service.sim.compiled_tick.decide`). Most ticks hold no event of a
task: every robot is either done, waiting out its delay, or planning a leg
that is under way. :func:`run_ticks` runs such ticks one after the other in
one compiled call — the same decision order (the permutations drawn ahead),
the same obstacles and pruned scenes, the same compiled step, the same leg
bookkeeping as :meth:`spp_service.sim.leg.LegRunner.record` and the same
expiry and slowness rule as :class:`spp_service.sim.fault_rule.FaultRule` —
and hands back to Python before a tick in which some robot starts or gives
up a task, and after a tick in which some robot arrived, where the Python
loop does the task's bookkeeping through the leg runner. The outcome is the
same, bit for bit (tests/sim/test_simulation_speed.py).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from spp_service.model import compiled
from spp_service.model.compiled import jit
from spp_service.sim import compiled_tick

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: :func:`run_ticks` stopped before a tick with a task's start or expiry (Python runs it)
EVENT = 0
#: stopped after a tick in which a robot arrived (Python records the task)
ARRIVED = 1
#: the permutations drawn ahead are used up
NO_ORDER = 2
#: the trajectory buffer is full
FULL = 3
#: every robot is done
DONE = 4

__all__ = ["ARRIVED", "DONE", "EVENT", "FULL", "NO_ORDER", "run_ticks"]


@jit
def _needs_python(
    waiting: IntArray,
    moving: BoolArray,
    done: BoolArray,
    barrier: BoolArray,
    planned: IntArray,
    direct: IntArray,
    deadline_factor: float,
) -> bool:
    """Whether some robot starts a task or gives one up in the coming tick."""
    for i in range(waiting.shape[0]):
        if done[i] or barrier[i]:
            continue
        if not moving[i]:
            if waiting[i] <= 0:
                return True
        elif planned[i] >= deadline_factor * direct[i]:
            return True
    return False


@jit
def run_ticks(
    k: int,
    p: int,
    perms: IntArray,
    traj: FloatArray,
    q: FloatArray,
    waiting: IntArray,
    moving: BoolArray,
    done: BoolArray,
    barrier: BoolArray,
    arrived: BoolArray,
    planned: IntArray,
    direct: IntArray,
    went_around: BoolArray,
    dir_changed: BoolArray,
    local_dir: IntArray,
    fault_dir: BoolArray,
    fault_slow: BoolArray,
    sub: FloatArray,
    min_clear: FloatArray,
    peers_min: FloatArray,
    gaps: FloatArray,
    caps: FloatArray,
    flags: BoolArray,
    radii: FloatArray,
    robot: FloatArray,
    sites: FloatArray,
    boxes: FloatArray,
    box_counts: IntArray,
    arm_tops: FloatArray,
    arm_margin: FloatArray,
    reach: float,
    delta: float,
    h: float,
    slow_factor: float,
    deadline_factor: float,
) -> tuple[int, int, int]:
    """Run ticks k, k+1, ... until an event (module docstring); returns (code, k, p).

    ``perms`` (K, n): the decision orders, ``p`` the next one; ``traj`` (T, n, 5):
    the trajectory, row k holds q at tick k and row k + 1 is written per tick. Every
    robot's state in arrays (n,), mutated in place: ``q`` (n, 5); its task state
    (``waiting``, ``moving``, ``done``, ``barrier``, ``arrived``); its leg
    (``planned`` and ``direct`` ticks, ``went_around``, ``dir_changed``,
    ``local_dir``, the faults ``fault_dir`` and ``fault_slow``, ``sub`` (n, 22) the
    packed subspace); ``min_clear`` the task's smallest peer distance; ``peers_min``
    and ``gaps`` (n, n) the tick's clearances; ``caps`` and ``flags`` as
    :func:`compiled_tick.decide` takes them. The pruned scene of robot i with arm-box
    choice c (bit j: arm box j in the scene) is ``boxes[i, c, :box_counts[i, c]]``,
    chosen from its capsules at q as :meth:`simulation._Placed.empty_scene` does
    (``arm_tops`` (n, m), ``arm_margin`` (n,)); ``sites`` (n, 8) the robots' sites.
    """
    n = q.shape[0]
    m = arm_tops.shape[1]
    while True:
        finished = True
        for i in range(n):
            if not done[i]:
                finished = False
        if finished:
            return DONE, k, p
        if p >= perms.shape[0]:
            return NO_ORDER, k, p
        if k + 1 >= traj.shape[0]:
            return FULL, k, p
        if _needs_python(waiting, moving, done, barrier, planned, direct, deadline_factor):
            return EVENT, k, p
        order = perms[p]
        p += 1
        for d in range(n):
            for j in range(5):
                traj[k + 1, d, j] = q[d, j]
        for oi in range(n):
            i = order[oi]
            for j in range(n):
                flags[1, j] = gaps[i, j] <= reach
            flags[1, i] = False
            if done[i] or barrier[i]:
                continue
            if not moving[i]:
                waiting[i] -= 1
                continue
            # the pruned scene: the arm boxes near the upper arm's and forearm's lowest point
            low = min(caps[0, i, 1, 2], caps[0, i, 2, 2], caps[1, i, 1, 2], caps[1, i, 2, 2])
            choice = 0
            for j in range(m):
                if low - arm_tops[i, j] <= arm_margin[i]:
                    choice |= 1 << j
            code, _clearance, direction, got, q_next = compiled_tick.decide(
                q[i],
                sub[i],
                local_dir[i],
                delta,
                h,
                robot,
                sites[i],
                boxes[i, choice, : box_counts[i, choice]],
                caps,
                flags,
                radii,
                i,
            )
            # LegRunner.record
            planned[i] += 1
            if code != compiled.STEP_GOAL:
                went_around[i] = True
            if code == compiled.STEP_DIRECTION_CHANGED or direction != local_dir[i]:
                dir_changed[i] = True
            local_dir[i] = direction
            if dir_changed[i]:
                fault_dir[i] = True
            if planned[i] > slow_factor * direct[i]:
                fault_slow[i] = True
            arrived[i] = got
            for j in range(5):
                traj[k + 1, i, j] = q_next[j]
        any_moved = False
        for i in range(n):
            for j in range(5):
                q[i, j] = traj[k + 1, i, j]
            if flags[0, i]:
                any_moved = True
                for a in range(caps.shape[2]):
                    for d in range(3):
                        caps[0, i, a, d] = caps[2, i, a, d]
                        caps[1, i, a, d] = caps[3, i, a, d]
        if any_moved:
            for i in range(n):
                flags[0, i] = False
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
            return ARRIVED, k, p
