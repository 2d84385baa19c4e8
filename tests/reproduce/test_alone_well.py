"""The centralised field's elbow well: what it adds to the gradient, and a task it reaches.

docs/reproduction.md "The field alone" and the module docstring of
:mod:`spp_service.sim.potential_fields` ("The elbow"): the hand's well
(wrist and tool tip) is zero at a second posture, the elbow on the other side
of the shoulder-wrist line; the elbow well pulls the elbow too, and its only
zero is the goal configuration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math

import numpy as np
import pytest

from spp_service.cli.main import main
from spp_service.model import compiled
from spp_service.model.cell import load_cell
from spp_service.model.geometry import box_set
from spp_service.model.robot import convert_angles, joint_points
from spp_service.model.scene import Scene, robot_obstacles
from spp_service.reproduce_alone import diagnose_alone, summary
from spp_service.sim import potential_fields as pfm
from spp_service.sim.field_time import alone_outcomes, free_run
from spp_service.sim.simulation import PlannerKind, SimSpec
from spp_service.sim.tables import table2_rows

HAND = dataclasses.replace(pfm.DEFAULT_CENTRAL_PF, well="wrist-tip")
ELBOW = dataclasses.replace(pfm.DEFAULT_CENTRAL_PF, well="elbow-wrist-tip")


def _empty_scene(angles: str) -> Scene:
    cell = load_cell("paper-1.1").with_angles(angles)  # type: ignore[arg-type]
    return Scene.in_cell(cell, "r1", boxes=(), backend="numpy")


def _elbow_flipped(scene: Scene, q: np.ndarray) -> np.ndarray:
    """The posture with the same waist, wrist, tool tip and roll as ``q`` and the elbow
    mirrored across the line from shoulder to wrist (the arm's other solution for W)."""
    pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, q[None])[0]
    heading = np.array([math.cos(scene.yaw_rad + q[0]), math.sin(scene.yaw_rad + q[0])])

    def plane(p: np.ndarray) -> np.ndarray:  # (radial, up) in the arm's plane
        return np.array([float((p[:2] - scene.base_m[:2]) @ heading), float(p[2])])

    s, e, w, t = (plane(pts[k]) for k in (2, 3, 4, 5))
    axis = (w - s) / np.linalg.norm(w - s)
    foot = s + ((e - s) @ axis) * axis
    e2 = 2 * foot - e
    th2 = math.atan2(e2[1] - s[1], e2[0] - s[0])
    th3 = math.atan2(w[1] - e2[1], w[0] - e2[0])
    th4 = math.atan2(t[1] - w[1], t[0] - w[0])
    absolute = np.array([q[0], th2, th3, th4, q[4]])
    return convert_angles(absolute, "absolute", scene.robot.angles)


@pytest.mark.parametrize("angles", ["relative", "absolute"])
def test_the_hands_well_vanishes_at_the_other_elbow_and_the_elbow_well_does_not(
    angles: str,
) -> None:
    scene = _empty_scene(angles)
    goal = convert_angles(np.array([0.4, 0.7, -0.2, -1.0, 0.3]), "absolute", angles)  # type: ignore[arg-type]
    other = _elbow_flipped(scene, goal)
    pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, np.stack([goal, other]))
    np.testing.assert_allclose(pts[1, 4:6], pts[0, 4:6], atol=1e-12)  # the same hand
    assert np.linalg.norm(pts[1, 3] - pts[0, 3]) > 0.2  # another elbow
    assert np.linalg.norm(other - goal) > 0.5  # another configuration
    hand = pfm._central_gradient(scene, other, goal, HAND, ())
    elbow = pfm._central_gradient(scene, other, goal, ELBOW, ())
    assert np.abs(hand).max() < 1e-9  # a zero of the hand's well that is not the goal
    assert np.linalg.norm(elbow) > 0.1  # the elbow well pulls away from it
    for params in (HAND, ELBOW):  # and the goal is a zero of both
        assert np.abs(pfm._central_gradient(scene, goal, goal, params, ())).max() == 0.0


def test_the_elbow_well_adds_the_elbows_pull_and_nothing_else() -> None:
    """grad_elbow − grad_hand = k_op J_E^T (x_E − x_E(q_f)), J_E by central differences."""
    scene = _empty_scene("relative")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-1.0, 1.0, 5)
        goal = q + 0.5 * rng.normal(size=5)
        eps = 1e-6
        plus = q[None] + eps * np.eye(5)
        minus = q[None] - eps * np.eye(5)
        pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, np.vstack([plus, minus]))
        jac = (pts[:5, 3] - pts[5:, 3]) / (2 * eps)  # (5 joints, 3): d x_E / d q_j
        here, there = joint_points(scene.robot, scene.base_m, scene.yaw_rad, np.stack([q, goal]))
        want = ELBOW.k_op * jac @ (here[3] - there[3])
        got = pfm._central_gradient(scene, q, goal, ELBOW, ()) - pfm._central_gradient(
            scene, q, goal, HAND, ()
        )
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
        assert want[4] == pytest.approx(0.0, abs=1e-9)  # the roll moves no point


def test_the_compiled_elbow_well_is_the_reference_and_the_hands_arithmetic_is_kept() -> None:
    cell = load_cell("paper-1.1")
    peers = [r for r in cell.robots if r.id != "r1"]
    bases = np.array([r.base_m for r in peers])
    yaws = np.array([r.yaw_rad for r in peers])
    tables = tuple(cell.boxes())
    rng = np.random.default_rng(8)
    for _ in range(40):
        q = rng.uniform(-1.0, 1.0, 5) * np.array([1.5, 0.8, 1.2, 1.2, 2.0])
        goal = q + 0.3 * rng.normal(size=5)
        obstacles = robot_obstacles(cell.robot, bases, yaws, rng.uniform(-0.8, 0.8, (2, 1, 5)))
        reference = Scene.in_cell(cell, "r1", obstacles, backend="numpy")
        fast = Scene.in_cell(cell, "r1", obstacles, backend="numba")
        inputs = fast.kernel_inputs()[:5]
        packed = box_set(tables).packed

        def kernel(
            field: np.ndarray, at: tuple[np.ndarray, ...] = (q, goal, *inputs, packed)
        ) -> np.ndarray:
            out: np.ndarray = compiled.central_gradient(*at, field, True)
            return out

        ref = pfm._central_gradient(reference, q, goal, ELBOW, tables)
        got = kernel(pfm._field_constants(ELBOW))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6 * float(np.abs(ref).max()))
        # the hand's well: the constants without the elbow's gain, bit for bit
        seven = np.array(pfm._field_constants(HAND)[:7])
        assert pfm._field_constants(HAND)[7] == 0.0
        assert np.array_equal(kernel(pfm._field_constants(HAND)), kernel(seven))
        assert not np.array_equal(got, kernel(seven))


# r2's task 21 of Table II's workload, seed 31337, relative angles: a waist travel of 2.5 rad.
_START = np.array([-1.2716164606668996, 0.4788736598168959, -1.5036075423092947,
                   -0.664774336623903, 0.12856688748866124])  # fmt: skip
_GOAL = np.array([1.2308108342080173, 0.6615159622215528, -1.5150011377024357,
                  -0.6580109340978252, 0.021748786802657766])  # fmt: skip


def _central_spec(tasks: int, angles: str) -> SimSpec:
    cell = load_cell("paper-1.1").with_angles(angles)  # type: ignore[arg-type]
    rows = table2_rows(cell, tasks, field_tasks=tasks)
    (row,) = [r for r in rows if r.spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL]
    return row.spec


def test_a_task_the_hands_well_leaves_folded_the_elbow_well_reaches_alone() -> None:
    spec = _central_spec(1, "relative")
    assert spec.pf.well == "elbow-wrist-tip"  # the fair baseline's default

    def run(params: pfm.PotentialFieldParams) -> tuple[bool, int, int, bool, np.ndarray]:
        fr = free_run(
            spec.cell, "r2", spec.planner, params, _START, _GOAL,
            spec.step.delta_rad, spec.step.h_m, 5.0, rule=spec.faults,
        )  # fmt: skip
        return fr.arrived, fr.ticks, fr.line_ticks, fr.stuck, np.asarray(fr.q_end)

    arrived, ticks, line, stuck, end = run(HAND)
    assert not arrived and ticks == 5 * line
    lower, upper = np.asarray(spec.cell.robot.lower_rad), np.asarray(spec.cell.robot.upper_rad)
    folded = np.flatnonzero((end <= lower + 1e-6) | (end >= upper - 1e-6))
    assert {1, 2} <= set(folded.tolist())  # folded against the shoulder and elbow limits
    arrived, ticks, line, stuck, end = run(ELBOW)
    assert arrived and not stuck and ticks <= 5 * line
    assert np.array_equal(end, _GOAL)


def test_a_short_alone_run_of_the_default_field_reaches_every_goal_and_counts_as_the_row() -> None:
    spec = _central_spec(6, "relative")
    tasks = diagnose_alone(spec, 31337)
    row = alone_outcomes(spec, 31337)
    assert [(t.robot_id, t.index, t.ok) for t in tasks] == [
        (o.robot_id, o.index, o.within_line_deadline) for o in row
    ]
    counts = summary(tasks)
    assert counts["robot_tasks"] == 12 and counts["ok"] == 12


@pytest.mark.parametrize("well", ["wrist-tip", "elbow-wrist-tip"])
def test_central_well_chooses_the_field_rows_well(well: str) -> None:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = main(
            ["reproduce", "table2", "--rows", "fields", "--tasks", "1", "--no-alone",
             "--workers", "1", "--central-well", well, "--json", "--quiet"]
        )  # fmt: skip
    assert status == 0
    doc = json.loads(buf.getvalue())
    assert doc["central_well"] == well
    central = [r for r in doc["rows"] if r["method"] == "potential_fields_central"]
    assert len(central) == 1 and f"operational {well} well" in central[0]["name"]


# r3's task 78 of Table III's workload, seed 1, relative angles: its goal puts the tool tip
# 4.7e-5 m above the table it picks from, under the 5e-5 m margin of the step rule.
_LOW_START = np.array([1.2475177153731352, 0.3881234179641926, -1.3172868791512133,
                       -0.5212486738278087, -0.13390458938797054])  # fmt: skip
_LOW_GOAL = np.array([-0.9314851115349454, 0.38370824353203836, -1.5969361918961358,
                      -0.5453891616824429, -0.18980675161365443])  # fmt: skip


def test_the_field_steps_down_onto_a_goal_at_the_table_without_dipping_into_it() -> None:
    cell = load_cell("paper-1.1")
    scene = Scene.in_cell(cell, "r3")
    spec = _central_spec(1, "relative")
    tip_at_goal = joint_points(cell.robot, scene.base_m, scene.yaw_rad, _LOW_GOAL[None])[0, 5, 2]
    assert 0.0 < tip_at_goal - scene.table_top_z_m < pfm._SURFACE_MARGIN_M
    x, last = _LOW_START.copy(), _LOW_START.copy()
    for _ in range(5 * 44):
        fs = pfm.central_step(
            scene, x, _LOW_GOAL, spec.pf, spec.step.delta_rad, spec.step.h_m, tuple(cell.boxes())
        )
        last, x = x, fs.q_next
        if fs.arrived:
            break
    assert fs.arrived and np.array_equal(x, _LOW_GOAL)
    # the ordinary test refuses the last step (the tip would go under the margin) ...
    assert not pfm._motion_clear(scene, last, _LOW_GOAL)
    assert pfm._onto_goal_clear(scene, last, _LOW_GOAL)
    # ... and the motion onto the goal keeps tool tip and wrist above the table throughout
    t = np.linspace(0.0, 1.0, 257)[:, None]
    path = last[None] + t * (_LOW_GOAL - last)[None]
    tip_wrist = joint_points(cell.robot, scene.base_m, scene.yaw_rad, path)[:, [5, 4], :]
    assert (tip_wrist[..., 2] - pfm._floor(scene, tip_wrist) > 0.0).all()
    # a goal under the table is still refused
    assert not pfm._onto_goal_clear(scene, last, _LOW_GOAL + np.array([0, -0.01, 0, 0, 0]))
