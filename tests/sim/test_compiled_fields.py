"""The potential fields' compiled step against the Python reference, bit for bit."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.model.geometry import Capsules
from spp_service.model.robot import capsules, joint_points
from spp_service.model.scene import Scene
from spp_service.sim import compiled_fields, potential_fields, simulation
from spp_service.sim.fault_rule import FaultRule
from spp_service.sim.field_time import alone_outcomes, free_run, with_free_space_rule
from spp_service.sim.potential_fields import (
    DEFAULT_CENTRAL_PF,
    DEFAULT_PF,
    FieldStep,
    central_step,
    field_step,
)
from spp_service.sim.simulation import PlannerKind, SimSpec, make_workload, run_batch
from spp_service.sim.tables import table3_rows

CELL = load_cell("paper-1.1")
DELTA = 0.05
H = 0.1


def _peer_obstacles(rng: np.random.Generator, robot_id: str) -> Capsules:
    """The other robots' moving capsules near their own spots (0 to 2 peers)."""
    peers = [r.id for r in CELL.robots if r.id != robot_id][: int(rng.integers(0, 3))]
    starts, ends, radii = [], [], []
    for peer in peers:
        pl = CELL.placement(peer)
        q = CELL.spot(peer, pl.tables[int(rng.integers(0, 2))]) + rng.normal(0.0, 0.3, 5)
        s, e = capsules(CELL.robot, pl.base_m, pl.yaw_rad, q)
        starts.append(s[1:])
        ends.append(e[1:])
        radii.append(np.asarray(CELL.robot.radii_m[1:]))
    if not starts:
        return Capsules.empty()
    return Capsules(np.concatenate(starts), np.concatenate(ends), np.concatenate(radii))


def _near_the_surface(rng: np.random.Generator, scene: Scene, spot: np.ndarray) -> np.ndarray:
    """A configuration near ``spot`` whose tool tip or wrist is 0-5 mm above the surface."""
    qs = spot + rng.normal(0.0, 0.15, (400, 5))
    tip_wrist = joint_points(scene.robot, scene.base_m, scene.yaw_rad, qs)[:, [5, 4], :]
    gap = (tip_wrist[..., 2] - potential_fields._floor(scene, tip_wrist)).min(axis=1)
    fits = np.flatnonzero((gap > 0.0) & (gap < 0.005) & scene.valid(qs))
    assert fits.size
    return qs[int(rng.choice(fits))]


def _same(a: FieldStep, b: FieldStep) -> bool:
    return (
        a.q_next.tobytes() == b.q_next.tobytes()
        and np.float64(a.clearance_m).tobytes() == np.float64(b.clearance_m).tobytes()
        and (a.arrived, a.held, a.blocked) == (b.arrived, b.held, b.blocked)
    )


def _kind(step: FieldStep) -> str:
    if step.arrived:
        return "arrived"
    if step.held:
        return "held"
    return "moved"


@pytest.mark.parametrize("central", [False, True], ids=["per-robot", "central"])
def test_the_compiled_step_equals_the_python_step_on_random_states(
    central: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(11 if central else 7)
    boxes = tuple(CELL.boxes())
    params = DEFAULT_CENTRAL_PF if central else DEFAULT_PF
    seen: Counter[str] = Counter()
    blocked = 0
    reference_slide = potential_fields._slide

    def counted_slide(*args: object) -> np.ndarray:
        seen["slid"] += 1
        return reference_slide(*args)  # type: ignore[arg-type]

    for _ in range(800):
        robot_id = ("r1", "r2", "r3")[int(rng.integers(3))]
        pl = CELL.placement(robot_id)
        # some scenes with every table, some with none: the floor and the tables' terms
        scene_boxes = boxes if rng.random() < 0.8 else ()
        scene = Scene.in_cell(CELL, robot_id, _peer_obstacles(rng, robot_id), boxes=scene_boxes)
        assert scene.compiled
        spot = CELL.spot(robot_id, pl.tables[int(rng.integers(0, 2))])
        # near a spot, at times with the tool or wrist a few mm above the surface (the
        # slide, the halvings, the holds)
        q = spot + rng.normal(0.0, 0.06, 5)
        if rng.random() < 0.5:
            q = _near_the_surface(rng, scene, spot)
        draw = rng.random()
        if draw < 0.35:  # a goal within Δ: the step onto it
            goal = q + rng.normal(0.0, DELTA / 4, 5)
        elif draw < 0.7:  # a goal beyond the table top: the step slides along it or holds
            goal = q.copy()
            goal[1:4] += rng.choice([-1.0, 1.0], 3) * rng.uniform(0.3, 0.8, 3)
        else:
            other = CELL.spot(robot_id, pl.tables[int(rng.integers(0, 2))])
            goal = other + rng.normal(0.0, 0.1, 5)
        goal.setflags(write=bool(rng.random() < 0.5))  # the workload's goals are read only
        step = central_step if central else field_step
        fast = step(scene, q, goal, params, DELTA, H)
        with monkeypatch.context() as mp:
            mp.setattr(potential_fields, "COMPILED_FIELD_STEP", False)
            mp.setattr(potential_fields, "_slide", counted_slide)
            slow = step(scene, q, goal, params, DELTA, H)
        assert _same(fast, slow), (robot_id, q.tolist(), goal.tolist())
        seen[_kind(slow)] += 1
        blocked += slow.blocked
    # every branch is exercised: arrivals, slides, holds, ordinary steps, blocked steps
    assert min(seen[k] for k in ("arrived", "slid", "moved")) >= 20, seen
    assert seen["held"] >= 3, seen
    assert blocked >= 3


def _lowest_gap(scene: Scene, q: np.ndarray) -> float:
    """How high (m) the lower of tool tip and wrist is above the surface at q (5,)."""
    tip_wrist = joint_points(scene.robot, scene.base_m, scene.yaw_rad, q[None])[:, [5, 4], :]
    return float((tip_wrist[..., 2] - potential_fields._floor(scene, tip_wrist)).min())


def _down_to(scene: Scene, q: np.ndarray, height_m: float) -> np.ndarray | None:
    """q with its shoulder turned until the lower of tool tip and wrist is ``height_m`` above
    the surface (bisection within 0.2 rad), or None."""
    lo, hi = -0.2, 0.2
    shifted = q.copy()

    def gap(t: float) -> float:
        shifted[1] = q[1] + t
        return _lowest_gap(scene, shifted) - height_m

    if gap(lo) * gap(hi) > 0:
        return None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if (gap(mid) > 0) == (gap(lo) > 0):
            lo = mid
        else:
            hi = mid
    gap(hi)
    return shifted.copy()


def test_the_compiled_step_comes_down_onto_a_goal_at_the_table_as_the_reference() -> None:
    # goals that put the tool within the surface margin: only the centralised field's step
    # onto the goal's own height reaches them
    rng = np.random.default_rng(3)
    scene = Scene.in_cell(CELL, "r1", boxes=tuple(CELL.boxes()))
    spot = CELL.spot("r1", CELL.placement("r1").tables[0])
    onto = 0
    for _ in range(200):
        goal = _down_to(scene, spot + rng.normal(0.0, 0.03, 5), rng.uniform(0.0, 4e-5))
        if goal is None:
            continue
        q = goal + rng.normal(0.0, DELTA / 4, 5)
        fast = central_step(scene, q, goal, DEFAULT_CENTRAL_PF, DELTA, H)
        onto += fast.arrived and not potential_fields._motion_clear(scene, q, goal)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(potential_fields, "COMPILED_FIELD_STEP", False)
            slow = central_step(scene, q, goal, DEFAULT_CENTRAL_PF, DELTA, H)
        assert _same(fast, slow)
    assert onto >= 5  # arrivals only the step onto the goal's own height allows


def test_the_compiled_dot_product_rounds_as_numpy_here() -> None:
    assert compiled_fields.dots_agree()


@pytest.mark.parametrize("row", [1, 2], ids=["central", "per-robot"])
def test_the_field_rows_and_their_alone_runs_are_the_same_with_the_compiled_step(
    row: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = dataclasses.replace(table3_rows(CELL, 6)[row].spec, keep_trajectory=True)
    fast = run_batch(spec, 2), alone_outcomes(spec, 2)
    monkeypatch.setattr(potential_fields, "COMPILED_FIELD_STEP", False)
    slow = run_batch(spec, 2), alone_outcomes(spec, 2)
    assert fast[0] == slow[0]
    assert fast[0].trajectory is not None and slow[0].trajectory is not None
    assert fast[0].trajectory.tobytes() == slow[0].trajectory.tobytes()
    assert fast[1] == slow[1]


def _variant(spec: SimSpec, variant: str, seed: int) -> SimSpec:
    if variant == "park":
        return dataclasses.replace(spec, park=True)
    if variant == "no-prune":
        return dataclasses.replace(spec, prune=False)
    return with_free_space_rule(spec, seed)


@pytest.mark.parametrize("variant", ["park", "no-prune", "free-space-rule"])
@pytest.mark.parametrize("row", [1, 2], ids=["central", "per-robot"])
def test_the_compiled_field_loop_equals_the_python_loop(
    row: int, variant: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    seed = 4
    base = dataclasses.replace(table3_rows(CELL, 5)[row].spec, keep_trajectory=True)
    spec = _variant(base, variant, seed)
    calls: list[int] = []
    compiled_run = simulation._run_fields_compiled

    def counted(*args: Any) -> int:
        calls.append(1)
        return compiled_run(*args)

    monkeypatch.setattr(simulation, "_run_fields_compiled", counted)
    fast = run_batch(spec, seed)
    assert calls == [1]
    monkeypatch.setattr(simulation, "COMPILED_FIELD_LOOP", False)
    slow = run_batch(_variant(base, variant, seed), seed)
    assert calls == [1]
    assert fast == slow
    assert fast.trajectory is not None and slow.trajectory is not None
    assert fast.trajectory.tobytes() == slow.trajectory.tobytes()


_AFTER_WARM_UP = """
import dataclasses, json
from spp_service.model.cell import load_cell
from spp_service.sim import compiled_fields, simulation
from spp_service.sim.fault_rule import FaultRule
from spp_service.sim.field_time import alone_outcomes, free_run, with_free_space_rule
from spp_service.sim.tables import table3_rows

simulation.warm_up()
kernels = (compiled_fields.field_step, compiled_fields.run_field_ticks)
warm = [len(k.signatures) for k in kernels]
for row in table3_rows(load_cell("paper-1.1"), 2)[1:]:
    simulation.run_batch(with_free_space_rule(row.spec, 3), 3)
    alone_outcomes(row.spec, 3)
    simulation.run_batch(dataclasses.replace(row.spec, park=True), 3)
print(json.dumps([warm, [len(k.signatures) for k in kernels]]))
"""


def test_the_warm_up_compiles_what_the_field_rows_and_their_alone_runs_call() -> None:
    # a process of its own: this one's kernels may have been compiled by other tests
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(root / "drivers")]))
    done = subprocess.run(
        [sys.executable, "-c", _AFTER_WARM_UP],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
    )
    warm, after = json.loads(done.stdout.strip().splitlines()[-1])
    assert min(warm) >= 1
    assert after == warm  # nothing compiled after the warm-up


@pytest.mark.parametrize("row", [1, 2], ids=["central", "per-robot"])
def test_the_compiled_free_run_equals_the_step_by_step_free_run(
    row: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = table3_rows(CELL, 8)[row].spec
    central = spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL
    work = make_workload(spec, np.random.default_rng(8))
    boxes = tuple(CELL.boxes())
    rule = spec.faults
    runs = []
    for w in work.robots:
        scene = Scene.in_cell(CELL, w.robot_id)
        for start, goal in zip(w.ends[:-1], w.ends[1:], strict=True):
            for cap_factor in (20.0, 0.6):  # to the goal, and given up on the way
                cap = max(1, math.ceil(cap_factor * FaultRule.direct_ticks(start, goal, DELTA)))
                got = potential_fields.free_ticks(
                    scene, central, start, goal, spec.pf, DELTA, H, cap,
                    rule.stuck_step_rad, rule.stuck_ticks, boxes,
                )  # fmt: skip
                assert got is not None
                runs.append((w.robot_id, start, goal, cap_factor, got))
    # the reference: the Python step, tick after tick
    monkeypatch.setattr(potential_fields, "COMPILED_FIELD_STEP", False)
    arrivals = 0
    for robot_id, start, goal, cap_factor, (arrived, ticks, q_end, stuck) in runs:
        want = free_run(
            CELL, robot_id, spec.planner, spec.pf, start, goal, DELTA, H,
            cap_factor=cap_factor, rule=rule,
        )  # fmt: skip
        assert (arrived, ticks, stuck) == (want.arrived, want.ticks, want.stuck)
        assert q_end.tobytes() == np.array(want.q_end).tobytes()
        arrivals += arrived
    assert 10 <= arrivals < len(runs)
