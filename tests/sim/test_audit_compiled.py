"""The audit's compiled distances (segment-box, robot pair) against its numpy routines,
bit for bit."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.sim import audit
from spp_service.sim.audit import _compiled_box_distance, _local_box_distance, _sort6
from spp_service.sim.simulation import run_batch, trace_header
from spp_service.sim.tables import table3_rows


def audit_header(cell: object) -> audit.TraceHeader:
    return trace_header(cell, ("r1", "r2", "r3"))  # type: ignore[arg-type]


def test_the_compiled_box_distance_is_the_numpy_routines_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    half = np.array([0.3, 0.2, 0.4])
    for _ in range(20):
        a = rng.normal(0.0, 0.6, (2048, 3))
        b = rng.normal(0.0, 0.3, (2048, 3))
        b[rng.random((2048, 3)) < 0.05] = 0.0  # segments that do not move along an axis
        a[rng.random((2048, 3)) < 0.02] = 0.3  # starts on a face plane
        want = _local_box_distance(a, b, half)
        got = np.empty(2048)
        _compiled_box_distance(a, b, half, got)
        assert (want == 0.0).any() and (want > 0.0).any()
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_the_knots_sorting_network_sorts_every_order() -> None:
    for perm in itertools.permutations([0.1, 0.25, 0.5, 0.5, 0.75, 0.9]):
        assert list(_sort6(*perm)) == sorted(perm)
    for bits in itertools.product([0.0, 1.0], repeat=6):  # the 0-1 principle
        assert list(_sort6(*bits)) == sorted(bits)


def test_segments_through_the_box_in_every_knot_order_are_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    half = np.array([0.3, 0.2, 0.4])
    n = 20_000
    sign = rng.choice([-1.0, 1.0], (n, 3))
    a = -sign * (half + rng.uniform(0.0, 0.5, (n, 3)))  # outside, beyond one face per axis
    b = sign * (2.0 * half + rng.uniform(0.5, 1.5, (n, 3)))  # through both faces of each axis
    a[::5] += rng.normal(0.0, 0.3, (len(a[::5]), 3))  # some that miss the box
    knots = np.concatenate([(-half - a) / b, (half - a) / b], axis=1)
    orders = {tuple(np.argsort(row)) for row in knots}
    assert len(orders) > 60  # the six crossings come in many orders
    want = _local_box_distance(a, b, half)
    got = np.empty(n)
    _compiled_box_distance(a, b, half, got)
    assert (want == 0.0).any() and (want > 0.0).any()
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


@pytest.mark.parametrize("row", [0, 1], ids=["strategy", "central"])
def test_a_rows_audit_is_the_same_with_the_compiled_distance(
    row: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = dataclasses.replace(table3_rows(load_cell("paper-1.1"), 8)[row].spec)
    fast = run_batch(spec, 3).audit
    monkeypatch.setattr(audit, "COMPILED_BOX_DISTANCE", False)
    slow = run_batch(spec, 3).audit
    assert fast is not None and slow is not None
    assert fast == slow
    assert float(fast.min_box_distance_m).hex() == float(slow.min_box_distance_m).hex()
    assert float(fast.min_lower_bound_m).hex() == float(slow.min_lower_bound_m).hex()


@pytest.mark.parametrize("n", [1, 7, 63, 4000])
def test_the_compiled_robot_pair_distance_is_numpys_bit_for_bit(
    n: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = load_cell("paper-1.1")
    header = audit_header(cell)
    rng = np.random.default_rng(n)
    lower, upper = np.asarray(cell.robot.lower_rad), np.asarray(cell.robot.upper_rad)
    qa = rng.uniform(lower, upper, (n, 5))
    qb = rng.uniform(lower, upper, (n, 5))
    pair = audit._Pair(0, 1, None, "r1", "r2")
    got = audit._pair_distance(header, pair, qa, qb)
    monkeypatch.setattr(audit, "COMPILED_BOX_DISTANCE", False)
    want = audit._pair_distance(header, pair, qa, qb)
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def _line6_trace(seed: int) -> audit.Trace:
    from spp_service.planner.subspace import STRATEGIES
    from spp_service.sim.simulation import RobotSpec, SimSpec

    cell = load_cell("line-6")
    robots = tuple(
        RobotSpec(p.id, STRATEGIES["fold" if p.id == "r1" else "fold-r2"]) for p in cell.robots
    )
    spec = SimSpec(
        cell=cell, robots=robots, tasks_per_robot=3, keep_trajectory=True, audit=False, park=True
    )
    result = run_batch(spec, seed)
    assert result.trajectory is not None
    return audit.Trace(header=trace_header(cell, result.robot_ids), q=result.trajectory)


@pytest.mark.parametrize("seed", [1, 2])
def test_leaving_out_the_far_pairs_changes_no_field_of_the_report(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    trace = _line6_trace(seed)
    measured: list[audit._Pair] = []
    audit_pair = audit._audit_pair

    def counted(*args: object) -> object:
        measured.append(args[2])  # type: ignore[arg-type]
        return audit_pair(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(audit, "_audit_pair", counted)
    fast = audit.audit_trace(trace)
    left_out = len(measured)
    monkeypatch.setattr(audit, "SKIP_FAR_PAIRS", False)
    measured.clear()
    every = audit.audit_trace(trace)
    assert left_out < len(measured) - 20  # six arms in a row: many pairs never meet
    assert fast == every
    for name in ("min_distance_m", "min_lower_bound_m", "min_tool_box_distance_m"):
        assert float(getattr(fast, name)).hex() == float(getattr(every, name)).hex()


def test_the_far_bound_holds_for_every_posture() -> None:
    trace = _line6_trace(3)
    header = trace.header
    balls = [audit._reach_ball(r) for r in header.robots]
    for ia in range(len(header.robots)):
        for j, box in enumerate(header.boxes):
            pair = audit._Pair(ia, None, box, header.robot_ids[ia], f"box{j}")
            got = audit._pair_distance(header, pair, trace.q[:, ia], None)
            assert got.min() >= audit._far_bound(pair, balls)
        rng = np.random.default_rng(ia)
        robot = header.robots[ia]
        center, radius = balls[ia]
        q = rng.uniform(-3.2, 3.2, (2000, 5))  # every posture, joint limits or not
        points = audit.forward_points(robot, q)
        assert (np.linalg.norm(points - center, axis=-1) <= radius - max(robot.radii_m)).all()


def test_the_box_pairs_compiled_in_the_box_frame_are_numpys_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    trace = _line6_trace(4)
    header = trace.header
    rng = np.random.default_rng(4)
    q = trace.q[:, 0] + rng.normal(0.0, 0.3, trace.q[:, 0].shape)
    for j, box in enumerate(header.boxes):
        for links in ((0, 1, 2), (3,)):
            pair = audit._Pair(0, None, box, "r1", f"box{j}", links=links)
            got = audit._pair_distance(header, pair, q, None)
            with monkeypatch.context() as m:
                m.setattr(audit, "COMPILED_BOX_DISTANCE", False)
                want = audit._pair_distance(header, pair, q, None)
            np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_leaving_out_the_tools_changes_nothing_but_the_tools_fields() -> None:
    trace = _line6_trace(2)
    full = audit.audit_trace(trace)
    lean = audit.audit_trace(trace, check_tool_contacts=False)
    assert full.tool_contacts is not None and full.tool_contacts > 0  # picking touches tables
    assert lean.tool_contacts is None and lean.min_tool_box_distance_m == float("inf")
    assert lean.samples < full.samples
    skip = {"tool_contacts", "min_tool_box_distance_m", "samples"}
    for f in dataclasses.fields(full):
        if f.name not in skip:
            assert getattr(lean, f.name) == getattr(full, f.name), f.name
