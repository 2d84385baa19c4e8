"""The continuous safety audit: catches overlaps between samples, passes clean motion."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from spp_service.model.robot import RobotParams, joint_points
from spp_service.sim.audit import (
    audit_trace,
    forward_points,
    segment_box_distance,
    segment_distance,
)
from spp_service.sim.trace import Trace, TraceBox, TraceHeader

FOLDED = [0.0, 1.5, -2.6, -0.4, 0.0]  # arm folded in: every point within 0.25 m of its base
STRETCHED = [0.0, 0.0, 0.0, 0.0, 0.0]  # arm level, pointing at the peer


def test_overlap_between_ticks_is_caught(facing_pair: TraceHeader) -> None:
    # a swings its level arm from -90° to +90° (pointing sideways at both ends) while b
    # points at a: both ends are clear, the middle of the interval is not.
    q = np.array([[[-math.pi / 2, 0, 0, 0, 0], STRETCHED], [[math.pi / 2, 0, 0, 0, 0], STRETCHED]])
    ends_only = audit_trace(Trace(facing_pair, q[:1]))
    assert ends_only.overlaps == 0
    assert audit_trace(Trace(facing_pair, q[1:])).overlaps == 0
    report = audit_trace(Trace(facing_pair, q))
    assert report.overlaps == 1
    assert report.min_distance_m < 0
    assert report.events[0].a == "a" and report.events[0].b == "b"


def test_clean_motion_is_certified(facing_pair: TraceHeader) -> None:
    # the same swing with a's arm raised 0.6 rad, and b folded in out of the way
    q = np.array([[[-math.pi / 2, 0.6, 0, 0, 0], FOLDED], [[math.pi / 2, 0.6, 0, 0, 0], FOLDED]])
    report = audit_trace(Trace(facing_pair, q))
    assert report.clean
    assert report.min_lower_bound_m > 0
    assert report.min_distance_m >= report.min_lower_bound_m


def test_robot_against_box(facing_pair: TraceHeader) -> None:
    # a box 0.8 m from a at 60°: a's level arm swung towards it reaches it, folded it does not
    box = TraceBox(center_m=(0.4, 0.7, 0.3), size_m=(0.3, 0.3, 0.6), yaw_rad=0.3)
    header = TraceHeader(tick_s=0.2, robots=facing_pair.robots, boxes=(box,))
    heading = math.atan2(0.7, 0.4)
    q = np.array([[[0, *FOLDED[1:]], FOLDED], [[heading, 0, 0, 0, 0], FOLDED]])
    folded = np.array([[[0, *FOLDED[1:]], FOLDED], [[heading, *FOLDED[1:]], FOLDED]])
    assert audit_trace(Trace(header, folded)).clean
    report = audit_trace(Trace(header, q))
    assert report.overlaps == 1
    assert report.events[0].b == "box0"
    assert audit_trace(Trace(header, q), check_boxes=False).overlaps == 0


def test_forward_kinematics_agrees_with_the_core(facing_pair: TraceHeader) -> None:
    rng = np.random.default_rng(5)
    q = rng.uniform(-2, 2, size=(50, 5))
    robot = facing_pair.robots[1]
    ours = forward_points(robot, q)
    core = joint_points(RobotParams(), np.asarray(robot.base_m), robot.yaw_rad, q)
    assert np.allclose(ours, core, atol=1e-12)


_coord = st.floats(-1.0, 1.0, allow_nan=False)
_point = st.tuples(_coord, _coord, _coord)


@settings(max_examples=200, deadline=None)
@given(_point, _point, _point, _point)
def test_segment_distance_is_the_minimum_over_samples(
    p0: tuple[float, ...], p1: tuple[float, ...], q0: tuple[float, ...], q1: tuple[float, ...]
) -> None:
    a0, a1, b0, b1 = (np.asarray(x) for x in (p0, p1, q0, q1))
    d = float(segment_distance(a0, a1, b0, b1))
    s = np.linspace(0, 1, 201)
    pa = a0 + s[:, None] * (a1 - a0)
    pb = b0 + s[:, None] * (b1 - b0)
    sampled = float(np.linalg.norm(pa[:, None] - pb[None], axis=-1).min())
    # exact distance is never above any sample, and samples 1/200 apart come close to it
    assert d <= sampled + 1e-12
    step = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1 - b0)) / 200
    assert sampled - d <= step + 1e-9


@settings(max_examples=100, deadline=None)
@given(_point, _point, st.floats(0.0, math.pi))
def test_segment_box_distance_matches_samples(
    p0: tuple[float, ...], p1: tuple[float, ...], yaw: float
) -> None:
    box = TraceBox(center_m=(0.1, -0.2, 0.05), size_m=(0.5, 0.3, 0.2), yaw_rad=yaw)
    a0, a1 = np.asarray(p0), np.asarray(p1)
    d = float(segment_box_distance(a0, a1, box))
    s = np.linspace(0, 1, 2001)
    pts = a0 + s[:, None] * (a1 - a0) - np.asarray(box.center_m)
    c, sn = math.cos(yaw), math.sin(yaw)
    local = np.stack(
        [c * pts[:, 0] + sn * pts[:, 1], -sn * pts[:, 0] + c * pts[:, 1], pts[:, 2]], 1
    )
    outside = np.maximum(np.abs(local) - np.asarray(box.size_m) / 2, 0)
    sampled = float(np.linalg.norm(outside, axis=1).min())
    assert d <= sampled + 1e-9
    assert sampled - d <= np.linalg.norm(a1 - a0) / 2000 + 1e-9
