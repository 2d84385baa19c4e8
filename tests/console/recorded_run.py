"""A short simulated run of the paper's cell, recorded through the cell runner's hooks.

Three robots on a 0.2 s tick for 8 s: r1 carries a job from L1 to L2, r2 one
from L3 towards L2 and back (the two meet over L2), r3 one from L3 to L1.
Each tick every robot publishes a state (mode, job, problem, strategy,
clearance) and the recording gets the runner's trace row, exactly as
``spp cell --record`` writes it (:class:`spp_service.recording.cell.CellRecording`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from spp_service.model.cell import load_cell
from spp_service.recording.cell import CellRecording
from spp_service.wire import messages as msg

ROBOTS = ("r1", "r2", "r3")
TICK_S = 0.2
TICKS = 41
T0 = 1_800_000_000.0
#: (robot, job, first tick moving, last tick moving, strategy)
JOBS = (
    ("r1", "r1-j1", 5, 25, "fold"),
    ("r2", "r2-j1", 10, 34, "wait"),
    ("r3", "r3-j1", 12, 30, "fold"),
)


def _path(a: NDArray[np.float64], b: NDArray[np.float64], k0: int, k1: int) -> NDArray[np.float64]:
    """Per tick: ``a`` before ``k0``, linear to ``b`` until ``k1``, ``b`` after."""
    s = np.clip((np.arange(TICKS) - k0) / (k1 - k0), 0.0, 1.0)[:, None]
    return (1.0 - s) * a + s * b


def motion() -> dict[str, NDArray[np.float64]]:
    """Each robot's commanded configuration per tick (TICKS, 5) rad."""
    cell = load_cell("paper-1.1")
    r2_there = _path(cell.spot("r2", "L3"), cell.spot("r2", "L2"), 10, 22)
    r2_back = _path(cell.spot("r2", "L2"), cell.spot("r2", "L3"), 22, 34)
    return {
        "r1": _path(cell.spot("r1", "L1"), cell.spot("r1", "L2"), 5, 25),
        "r2": np.where((np.arange(TICKS) <= 22)[:, None], r2_there, r2_back),
        "r3": _path(cell.spot("r3", "L3"), cell.spot("r3", "L1"), 12, 30),
    }


def record_run(path: Path) -> dict[str, NDArray[np.float64]]:
    """Write the run's recording at ``path``; returns :func:`motion`."""
    cell = load_cell("paper-1.1")
    q = motion()
    with CellRecording(path, cell, ROBOTS, TICK_S) as rec:
        for r in ROBOTS:
            rec.on_alive(r, True, T0 - 0.5)
        for k in range(TICKS):
            t = T0 + k * TICK_S
            for r in ROBOTS:
                job = next((j for j in JOBS if j[0] == r and j[2] <= k <= j[3]), None)
                state = msg.RobotState(
                    robot=r,
                    seq=100 + k,
                    stamp=t,
                    q=tuple(float(x) for x in q[r][max(k - 1, 0)]),
                    q_cmd=tuple(float(x) for x in q[r][k]),
                    mode=msg.Mode.MOVING if job else msg.Mode.IDLE,
                    job=job[1] if job else None,
                    problem=msg.Problem.P2 if job else None,
                    strategy=job[4] if job else None,
                    clearance=round(0.05 + 0.01 * ((k + len(r)) % 20), 3),
                )
                rec.on_state(state, t + 0.01)
            for r, name, k0, k1, _ in JOBS:
                if k == k0:
                    for kind in (msg.EventKind.ACCEPTED, msg.EventKind.STARTED):
                        rec.on_event(
                            msg.JobEvent(robot=r, job_id=name, event=kind, stamp=t), t + 0.02
                        )
                if k == k1:
                    rec.on_event(
                        msg.JobEvent(robot=r, job_id=name, event=msg.EventKind.DONE, stamp=t),
                        t + 0.02,
                    )
            rec.on_tick({r: tuple(float(x) for x in q[r][k]) for r in ROBOTS}, t)
    return q
