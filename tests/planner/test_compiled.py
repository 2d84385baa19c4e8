"""The compiled backend takes the numpy reference's decisions, tick by tick.

A recorded scene: 2000 planning ticks of robot r1 in the paper-1.1 cell,
its two peers at their current and commanded configurations (the situations
of ``spp bench tick``, drawn from one seed), replayed through both backends.
Every candidate of every tick must get the same validity and the same side
of h; clearances agree to 1e-9 m (not bit for bit: the compiled path
measures the segment distance between the closest points, the reference
from the expanded quadratic, and their rounding differs in the last digits;
the same holds for the forward kinematics, summed in another order).
"""

from __future__ import annotations

import numpy as np
import pytest

from spp_service.model.cell import Cell
from spp_service.model.geometry import Box, Capsules
from spp_service.model.robot import joint_points
from spp_service.model.scene import Scene, robot_obstacles
from spp_service.planner.bench import Situation, TickSetup, draw_situations
from spp_service.planner.params import default_step_params
from spp_service.planner.step import plan_step
from spp_service.planner.subspace import Subspace

TICKS = 2000


Recorded = tuple[TickSetup, Subspace, list[Situation]]


@pytest.fixture(scope="module")
def recorded(cell: Cell) -> Recorded:
    params = default_step_params()
    setup = TickSetup.of(cell, "r1")
    sub, situations = draw_situations(setup, TICKS, np.random.default_rng(20), params)
    return setup, sub, situations


def test_same_decisions_on_2000_recorded_ticks(cell: Cell, recorded: Recorded) -> None:
    setup, sub, situations = recorded
    params = default_step_params()
    behaviours: dict[str, int] = {}
    for s in situations:
        obstacles = {
            backend: robot_obstacles(
                cell.robot, setup.peer_bases_m, setup.peer_yaws_rad, s.peers_q, backend
            )
            for backend in ("numpy", "numba")
        }
        np.testing.assert_allclose(
            obstacles["numba"].starts, obstacles["numpy"].starts, rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(
            obstacles["numba"].ends, obstacles["numpy"].ends, rtol=0, atol=1e-12
        )
        scenes = {b: Scene.in_cell(cell, "r1", obstacles[b], backend=b) for b in ("numpy", "numba")}
        ref = plan_step(s.q, sub, s.local_direction, scenes["numpy"], params)
        fast = plan_step(s.q, sub, s.local_direction, scenes["numba"], params)
        assert fast.behaviour is ref.behaviour
        assert fast.local_direction == ref.local_direction
        assert fast.arrived == ref.arrived
        np.testing.assert_array_equal(fast.q_next, ref.q_next)
        assert fast.clearance_m == pytest.approx(ref.clearance_m, abs=1e-9)
        behaviours[ref.behaviour.value] = behaviours.get(ref.behaviour.value, 0) + 1
    # The recording exercises more than going straight to the goal.
    assert len(behaviours) >= 3, behaviours


def test_every_candidate_scored_alike(cell: Cell, recorded: Recorded) -> None:
    setup, _sub, situations = recorded
    rng = np.random.default_rng(3)
    h = default_step_params().h_m
    for s in situations[:400]:
        obstacles = robot_obstacles(
            cell.robot, setup.peer_bases_m, setup.peer_yaws_rad, s.peers_q, "numpy"
        )
        q = s.q + 0.3 * rng.normal(size=(12, 5))
        c_ref, v_ref = Scene.in_cell(cell, "r1", obstacles, backend="numpy").evaluate(q)
        c_fast, v_fast = Scene.in_cell(cell, "r1", obstacles, backend="numba").evaluate(q)
        np.testing.assert_array_equal(v_fast, v_ref)
        np.testing.assert_array_equal(c_fast > h, c_ref > h)
        np.testing.assert_allclose(c_fast, c_ref, rtol=0, atol=1e-9)


def test_raised_tables_empty_scene_and_problem1_shapes(cell: Cell) -> None:
    pl = cell.placement("r1")
    rng = np.random.default_rng(5)
    lo, hi = np.array(cell.robot.lower_rad), np.array(cell.robot.upper_rad)
    q = rng.uniform(lo, hi, size=(300, 5))
    pts = joint_points(cell.robot, np.array(pl.base_m), pl.yaw_rad, q)
    # a raised, turned table under some of the wrists, and no obstacles at all
    raised = Box(
        center=pts[7, 4] - np.array([0.0, 0.0, 0.2]), size=np.array([0.4, 0.3, 0.2]), yaw_rad=0.6
    )
    for boxes in ((), (raised,), (*cell.boxes(), raised)):
        scenes = [
            Scene.in_cell(cell, "r1", Capsules.empty(), boxes=boxes, backend=b)
            for b in ("numpy", "numba")
        ]
        c_ref, v_ref = scenes[0].evaluate(q)
        c_fast, v_fast = scenes[1].evaluate(q)
        np.testing.assert_array_equal(v_fast, v_ref)
        np.testing.assert_allclose(c_fast, c_ref, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(scenes[1].valid(q), v_ref)
        np.testing.assert_allclose(scenes[1].clearance(q), c_ref, rtol=0, atol=1e-9)
    q3 = q[:50, :3]
    scenes = [Scene.in_cell(cell, "r1", backend=b) for b in ("numpy", "numba")]
    np.testing.assert_array_equal(scenes[1].valid(q3), scenes[0].valid(q3))
    np.testing.assert_allclose(scenes[1].clearance(q3), scenes[0].clearance(q3), rtol=0, atol=1e-9)


def test_warm_up_takes_only_its_parts() -> None:
    from spp_service.model import compiled

    compiled.warm_up(["step"])  # loaded from the cache `make` filled
    with pytest.raises(ValueError, match="warm-up parts"):
        compiled.warm_up(["steps"])


def test_box_clearance_shortcut_is_the_knot_walk_bit_for_bit() -> None:
    """A segment within a box's extent along two axes is at its bounding-box gap along
    the third; the compiled clearance takes that gap instead of the knot walk. The two
    must be the same number, on random segments, level and vertical ones, and ends
    lying on the faces."""
    from spp_service.model import compiled

    centers = np.array([[0.1, -0.2, -0.015], [0.5, 0.3, 0.2]])
    halves = np.array([[0.375, 0.225, 0.015], [0.1, 0.2, 0.05]])
    yaws = np.array([0.0, 0.7])
    cos_yaw, sin_yaw = np.cos(yaws), np.sin(yaws)
    rng = np.random.default_rng(11)
    n = 1500
    p0 = rng.uniform(-0.6, 0.9, (4, n, 3))
    p1 = p0 + rng.normal(0.0, 0.2, (4, n, 3))
    p1[1, :, 2] = p0[1, :, 2]  # level
    p1[2, :, :2] = p0[2, :, :2]  # vertical
    p0[3, ::2, 2] = centers[0, 2] + halves[0, 2]  # on the top face
    p1[3, ::3, 0] = centers[0, 0] + halves[0, 0]  # on a side face
    shortcut_taken = 0
    for a_end, b_end in zip(p0.reshape(-1, 3), p1.reshape(-1, 3), strict=True):
        walks = []
        for j in range(2):
            c, s = cos_yaw[j], sin_yaw[j]
            x0, y0 = a_end[0] - centers[j, 0], a_end[1] - centers[j, 1]
            dx, dy = b_end[0] - a_end[0], b_end[1] - a_end[1]
            a = (c * x0 + s * y0, c * y0 - s * x0, a_end[2] - centers[j, 2])
            b = (c * dx + s * dy, c * dy - s * dx, b_end[2] - a_end[2])
            walks.append(compiled._segment_box(a, b, halves[j]))
            lo = np.minimum(a, np.add(a, b))
            hi = np.maximum(a, np.add(a, b))
            shortcut_taken += int(np.sum((lo >= -halves[j]) & (hi <= halves[j])) == 2)
        got = compiled._box_clearance(a_end, b_end, 0.05, centers, halves, cos_yaw, sin_yaw, np.inf)
        assert got == min(walks) - 0.05
    assert shortcut_taken > 500  # the shortcut is exercised, not just the walk


def _segment_sq_branching(p0, d1, q0, d2) -> float:  # type: ignore[no-untyped-def]
    """Ericsson's clamped closest points with their branches, in plain Python floats."""

    def clamp(x: float) -> float:
        return min(max(x, 0.0), 1.0)

    r = [p0[i] - q0[i] for i in range(3)]
    a = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
    c = d1[0] * r[0] + d1[1] * r[1] + d1[2] * r[2]
    e = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    f = d2[0] * r[0] + d2[1] * r[1] + d2[2] * r[2]
    inv_a = 1.0 / max(a, 1e-300)
    s_lo = clamp(-c * inv_a)
    denom = a * e - b * b
    s = clamp((b * f - c * e) / denom) if denom > 1e-16 * a * e + 1e-200 else s_lo
    t = (b * s + f) / max(e, 1e-300)
    if t < 0.0:
        s, t = s_lo, 0.0
    elif t > 1.0:
        s, t = clamp((b - c) * inv_a), 1.0
    g = [r[i] + s * d1[i] - t * d2[i] for i in range(3)]
    return g[0] * g[0] + g[1] * g[1] + g[2] * g[2]


def test_branch_free_segment_distance_is_the_branching_one_bit_for_bit() -> None:
    """The compiled segment distance computes every case and selects one, so that its
    loops vectorise. It must give the very number of the branching algorithm: random
    pairs, parallel and crossing ones, points, and a point on a segment."""
    from spp_service.model import compiled

    rng = np.random.default_rng(12)
    cases = []
    for _ in range(3000):
        p0, d1, q0, d2 = (rng.normal(0.0, 0.3, 3) for _ in range(4))
        cases.append((p0, d1, q0, d2))
        cases.append((p0, d1, q0, 0.7 * d1))  # parallel
        cases.append((p0, d1, p0 + 0.5 * d1 - 0.5 * d2, d2))  # crossing
        cases.append((p0, np.zeros(3), q0, d2))  # a point and a segment
        cases.append((p0, np.zeros(3), q0, np.zeros(3)))  # two points
        cases.append((q0 + 0.3 * d2, np.zeros(3), q0, d2))  # a point on the segment
    for p0, d1, q0, d2 in cases:
        got = compiled._segment_sq(*p0, *d1, *q0, *d2)
        assert got == _segment_sq_branching(list(p0), list(d1), list(q0), list(d2))
