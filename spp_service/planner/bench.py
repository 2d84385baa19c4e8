"""Timing of one planning tick (``spp bench tick``; docs/design.md §10).

One tick is what a robot computes every 0.2 s in Problem 3: the capsules of
its two 5-DoF peers at their current and commanded configurations, the
:class:`Scene` built from them and the cell's tables, and one
:func:`plan_step` (all candidates in one batched evaluation). Backends:
``numpy`` (the reference), ``numba`` (compiled kinematics, distances and
validity) and ``fcl`` (python-fcl distances). The situations
are drawn once from ``seed`` (the robot somewhere in its R-subspace between
its two side-table spots, peers somewhere along their own tasks, each
commanded one step ahead) and replayed identically for every backend, so the
backends answer the very same questions. Timing is ``time.perf_counter_ns``
(wall) per tick, after warm-up ticks that are not counted; the thread's CPU
time per tick (``time.thread_time_ns``) is reported next to it, because on a
shared machine the wall-clock tail mostly measures other processes. The
warm-up also takes the compiled backend's one-off load (or, on a machine
with no cache yet, its compilation) out of the timed ticks.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model.cell import Cell, load_cell
from spp_service.model.geometry import Box
from spp_service.model.scene import BACKENDS, Backend, Scene, robot_obstacles
from spp_service.planner.params import default_step_params
from spp_service.planner.step import Behaviour, StepParams, plan_step
from spp_service.planner.subspace import STRATEGIES, Subspace, make_subspace

__all__ = ["BACKENDS", "Situation", "TickSetup", "bench_tick", "draw_situations", "tick"]

_WARMUP = 20

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Situation:
    """One tick's inputs: own q (5,), local direction, peers' q and q_cmd (P, 2, 5)."""

    q: FloatArray
    local_direction: int
    peers_q: FloatArray


@dataclass(frozen=True)
class TickSetup:
    """What does not change from tick to tick: the robot, its peers' placements, the tables."""

    cell: Cell
    robot_id: str
    peer_ids: tuple[str, ...]
    base_m: FloatArray
    yaw_rad: float
    peer_bases_m: FloatArray
    peer_yaws_rad: FloatArray
    boxes: tuple[Box, ...]
    table_top_z_m: float
    scenes: dict[Backend, Scene] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def of(cls, cell: Cell, robot_id: str) -> TickSetup:
        """The set-up of ``robot_id`` with every other robot of ``cell`` as a peer."""
        own = cell.placement(robot_id)
        peers = [r for r in cell.robots if r.id != robot_id]
        return cls(
            cell=cell,
            robot_id=robot_id,
            peer_ids=tuple(r.id for r in peers),
            base_m=np.array(own.base_m),
            yaw_rad=own.yaw_rad,
            peer_bases_m=np.array([r.base_m for r in peers]).reshape(-1, 3),
            peer_yaws_rad=np.array([r.yaw_rad for r in peers]),
            boxes=tuple(cell.boxes()),
            table_top_z_m=cell.table_top_z_m(robot_id),
        )

    def scene(self, backend: Backend) -> Scene:
        """The robot's scene with no peers (its place and the tables), built once per backend;
        a tick puts the peers in (:meth:`Scene.with_obstacles`), as the live service does."""
        if backend not in self.scenes:
            self.scenes[backend] = Scene.in_cell(self.cell, self.robot_id, backend=backend)
        return self.scenes[backend]


def _task_subspace(cell: Cell, robot_id: str, strategy: str) -> Subspace:
    tables = cell.placement(robot_id).tables
    if len(tables) < 2:
        raise ConfigError(f"robot {robot_id!r} serves {list(tables)}: bench tick needs two tables")
    qi, qf = cell.spot(robot_id, tables[0]), cell.spot(robot_id, tables[1])
    return make_subspace(qi, qf, STRATEGIES[strategy].v2)


def draw_situations(
    setup: TickSetup, n: int, rng: np.random.Generator, params: StepParams
) -> tuple[Subspace, list[Situation]]:
    """``n`` situations: the robot anywhere in its R-subspace (fold) between its two side-table
    spots, each peer anywhere in its own (fold-r2), commanded one step of Δ ahead."""
    own = _task_subspace(setup.cell, setup.robot_id, "fold")
    peer_tasks = [_task_subspace(setup.cell, pid, "fold-r2") for pid in setup.peer_ids]
    length = float(own.goal_x[0])
    out = []
    for _ in range(n):
        x = np.array([rng.uniform(0.0, length), rng.uniform(-0.1, 0.4)])
        peers = []
        for sub in peer_tasks:
            xp = np.array([rng.uniform(0.0, float(sub.goal_x[0])), rng.uniform(-0.1, 0.4)])
            qp = sub.to_q(xp)
            step = rng.normal(size=qp.shape)
            peers.append([qp, qp + params.delta_rad * step / np.linalg.norm(step)])
        peers_q = np.array(peers).reshape(len(peer_tasks), 2, -1)
        out.append(Situation(own.to_q(x), int(rng.choice([1, -1])), peers_q))
    return own, out


def tick(
    setup: TickSetup,
    subspace: Subspace,
    situation: Situation,
    params: StepParams,
    backend: Backend,
) -> Behaviour:
    """One planning tick: peers' capsules, the scene, one plan_step. Returns the behaviour."""
    obstacles = robot_obstacles(
        setup.cell.robot, setup.peer_bases_m, setup.peer_yaws_rad, situation.peers_q, backend
    )
    scene = setup.scene(backend).with_obstacles(obstacles)
    return plan_step(situation.q, subspace, situation.local_direction, scene, params).behaviour


def _percentile_us(ns: Sequence[int], pct: float) -> float:
    return float(np.percentile(np.asarray(ns, dtype=np.float64), pct) / 1000.0)


def bench_tick(
    ticks: int = 2000,
    seed: int = 1,
    cell: str | Path | Cell = "paper-1.1",
    backends: Sequence[Backend] = BACKENDS,
    robot_id: str = "r1",
) -> dict[str, Any]:
    """Time ``ticks`` planning ticks per backend on the same situations.

    Returns ``{"backends": {name: {"p50_us", "p99_us", "ticks", "mean_us",
    "max_us", "cpu_p50_us", "cpu_p99_us", "behaviours"}}, "seed", "cell",
    "robot", "peers", "delta_rad", "h_m", "wall_s"}`` (microseconds, wall
    clock unless named cpu). Raises ConfigError for ticks < 1 or an unknown
    backend.
    """
    if ticks < 1:
        raise ConfigError(f"ticks must be >= 1, got {ticks}")
    for b in backends:
        if b not in BACKENDS:
            raise ConfigError(f"backend {b!r} is not one of {list(BACKENDS)}")
    started = time.perf_counter()
    the_cell = cell if isinstance(cell, Cell) else load_cell(cell)
    params = default_step_params()
    rng = np.random.default_rng(seed)
    setup = TickSetup.of(the_cell, robot_id)
    subspace, situations = draw_situations(setup, ticks + _WARMUP, rng, params)
    result: dict[str, Any] = {
        "seed": seed,
        "cell": the_cell.name,
        "robot": robot_id,
        "peers": list(setup.peer_ids),
        "delta_rad": params.delta_rad,
        "h_m": params.h_m,
        "backends": {},
    }
    for backend in backends:
        for s in situations[:_WARMUP]:
            tick(setup, subspace, s, params, backend)
        times: list[int] = []
        cpu: list[int] = []
        counts: dict[str, int] = {b.value: 0 for b in Behaviour}
        for s in situations[_WARMUP:]:
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            behaviour = tick(setup, subspace, s, params, backend)
            times.append(time.perf_counter_ns() - t0)
            cpu.append(time.thread_time_ns() - c0)
            counts[behaviour.value] += 1
        result["backends"][backend] = {
            "p50_us": round(_percentile_us(times, 50), 1),
            "p99_us": round(_percentile_us(times, 99), 1),
            "mean_us": round(float(np.mean(times)) / 1000.0, 1),
            "max_us": round(max(times) / 1000.0, 1),
            "cpu_p50_us": round(_percentile_us(cpu, 50), 1),
            "cpu_p99_us": round(_percentile_us(cpu, 99), 1),
            "ticks": len(times),
            "behaviours": counts,
        }
    result["wall_s"] = round(time.perf_counter() - started, 3)
    return result
