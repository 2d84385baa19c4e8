"""Checked readings and waypoints that never jump, over random fault sequences."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from spp_service.model.robot import RobotParams
from spp_service.service.readings import (
    LATCH_AFTER,
    TOLERANCE_RAD,
    Confirmation,
    ReadingCheck,
    Waypoints,
    target_refusal,
)

PERIOD_S = 0.2
DELTA = 0.05
ROBOT = RobotParams()
HOME = np.array([0.0, 0.5, -1.444, -0.6, 0.0])


def _check() -> ReadingCheck:
    check = ReadingCheck(
        lower=np.asarray(ROBOT.lower_rad),
        upper=np.asarray(ROBOT.upper_rad),
        top_speed=np.asarray(ROBOT.max_speed_rad_s),
        period_s=PERIOD_S,
        delta_rad=DELTA,
    )
    check.seed(HOME, 0.0)
    return check


def test_the_corrupt_reading_seen_on_a_garbled_line_is_refused_then_latches() -> None:
    check = _check()
    corrupt = HOME.copy()
    corrupt[2] = 0.0  # q3 = 0.0 where the arm is at -1.444
    faults = []
    for k in range(1, LATCH_AFTER + 1):
        verdict = check.check(corrupt, k * PERIOD_S, k * PERIOD_S + 0.01, HOME)
        assert not verdict.use and verdict.fault is not None
        faults.append(verdict.fault)
    assert "q3 moved" in faults[0] and check.latched
    # a good reading clears the count (the latch itself is the service's)
    assert check.check(HOME, 10.0, 10.01, HOME).use and check.faults_in_a_row == 0


def test_after_a_reset_one_bad_reading_does_not_latch_again() -> None:
    check = _check()
    corrupt = HOME.copy()
    corrupt[2] = 0.0
    for k in range(1, LATCH_AFTER + 1):
        check.check(corrupt, k * PERIOD_S, k * PERIOD_S + 0.01, HOME)
    assert check.latched
    check.restart_count()  # what an operator's reset does
    assert not check.check(corrupt, 5.0, 5.01, HOME).use
    assert check.faults_in_a_row == 1 and not check.latched


def test_limits_command_and_age() -> None:
    check = _check()
    outside = HOME.copy()
    outside[1] = math.radians(140.0)
    verdict = check.check(outside, 0.2, 0.21, HOME)
    assert verdict.fault is not None and "joint limits" in verdict.fault
    check.resync()
    far = HOME + np.array([0.5, 0, 0, 0, 0])
    verdict = check.check(far, 0.4, 0.41, HOME)
    assert verdict.fault is not None and "from the last command" in verdict.fault
    check.seed(HOME, 0.5)
    late = check.check(HOME, 0.6, 0.6 + 2 * PERIOD_S, HOME)
    assert (late.use, late.fault) == (False, None)  # late, not wrong: not a fault
    again = check.check(HOME, 0.0, 0.01, HOME)
    assert (again.use, again.fault) == (False, None)  # not a new reading (older stamp)
    nan = HOME.copy()
    nan[0] = math.nan
    verdict = check.check(nan, 0.8, 0.81, HOME)
    assert verdict.fault is not None and "finite" in verdict.fault


# One tick of the line: what the reading is (or whether there is one).
_fault = st.sampled_from(["ok", "ok", "ok", "garbled", "zeroed", "dropped", "stale", "paused"])
_wanted = st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=5)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_fault, _wanted, st.integers(0, 4)), min_size=1, max_size=80))
def test_no_waypoint_lies_more_than_delta_from_the_last_command(
    ticks: list[tuple[str, list[float], int]],
) -> None:
    """Whatever the line and the planner do, consecutive commands differ by at most Δ,
    and every reading used is plausible (limits, speed, near the command)."""
    check = _check()
    waypoints = Waypoints(DELTA, HOME.copy())
    arm = HOME.copy()
    used = HOME.copy()
    now = 0.0
    rng = np.random.default_rng(len(ticks))
    for fault, wanted_raw, joint in ticks:
        now += PERIOD_S * (25.0 if fault == "paused" else 1.0)
        if fault == "paused":
            check.resync()  # the service's resync after a pause
        # the planner plans from the last used reading; it may ask for anything
        plan_from = used if rng.random() < 0.5 else waypoints.last
        wanted = plan_from + np.asarray(wanted_raw)
        previous = waypoints.last.copy()
        command = waypoints.hold() if check.faults_in_a_row else waypoints.next(wanted)
        assert float(np.linalg.norm(command - previous)) <= DELTA + 1e-12
        # the arm follows the command at its top speed at most
        arm = arm + np.clip(command - arm, -DELTA, DELTA)
        reading, stamp = arm.copy(), now
        if fault == "garbled":
            reading = reading + rng.normal(0.0, 1.0, 5)
        elif fault == "zeroed":
            reading[joint] = 0.0
        elif fault == "stale":
            stamp = now - 3 * PERIOD_S
        if fault == "dropped":
            continue
        verdict = check.check(reading, stamp, now + 0.01, waypoints.last)
        if verdict.use:
            assert np.all(reading >= np.asarray(ROBOT.lower_rad) - 0.01)
            assert np.all(reading <= np.asarray(ROBOT.upper_rad) + 0.01)
            assert float(np.linalg.norm(reading - waypoints.last)) <= 6 * DELTA + 0.01
            used = reading
    assert waypoints.largest_step <= DELTA + 1e-12


# --- the confirmed position and the one rule for a target ---------------------------------

_LOWER = np.asarray(ROBOT.lower_rad)
_UPPER = np.asarray(ROBOT.upper_rad)
_SPEED = np.asarray(ROBOT.max_speed_rad_s)


@settings(max_examples=100, deadline=None)
@given(
    kinds=st.lists(st.sampled_from(["ok", "drop", "repeat", "garble"]), min_size=1, max_size=30),
    joints=st.lists(st.integers(0, 4), min_size=30, max_size=30),
    signs=st.lists(st.sampled_from([-1.0, 1.0]), min_size=30, max_size=30),
)
def test_a_standing_arm_is_confirmed_only_where_it_stands(
    kinds: list[str], joints: list[int], signs: list[float]
) -> None:
    """Dropped, repeated and garbled readings (each garble its own) can delay the
    confirmation, never confirm a position the arm is not at."""
    confirmation = Confirmation(_LOWER, _UPPER, _SPEED)
    confirmation.restart()
    last: tuple[np.ndarray, float] | None = None
    for k, kind in enumerate(kinds):
        stamp = 0.2 * (k + 1)
        if kind == "drop":
            continue
        if kind == "repeat" and last is not None:
            q, at = last
        else:
            q, at = HOME.copy(), stamp
            if kind == "garble":
                q[joints[k]] += signs[k] * (0.05 + 0.1 * k)  # a digit lost: its own error
            last = (q, at)
        confirmed = confirmation.observe(q, at)
        if confirmed is not None:
            assert np.all(np.abs(confirmed - HOME) <= TOLERANCE_RAD)


def test_three_readings_that_must_agree_all_agree_with_the_first() -> None:
    """A creeping arm (each reading within the tolerance of the one before) is not
    standing: three readings asked for must all agree with the first."""
    creeping = Confirmation(_LOWER, _UPPER, _SPEED)
    creeping.restart()
    step = np.array([0.8 * TOLERANCE_RAD, 0.0, 0.0, 0.0, 0.0])
    for k in range(6):
        assert creeping.observe(HOME + k * step, 0.2 * (k + 1), needed=3) is None
    standing = Confirmation(_LOWER, _UPPER, _SPEED)
    standing.restart()
    assert standing.observe(HOME, 0.2, needed=3) is None
    assert standing.observe(HOME + step, 0.4, needed=3) is None
    confirmed = standing.observe(HOME, 0.6, needed=3)
    assert confirmed is not None and np.allclose(confirmed, HOME)


@settings(max_examples=100, deadline=None)
@given(
    step=st.lists(st.floats(-0.2, 0.2), min_size=5, max_size=5),
    confirmed_off=st.floats(0.0, 3.0),
    elapsed=st.floats(0.0, 2.0),
)
def test_a_target_is_refused_unless_within_delta_limits_and_reach(
    step: list[float], confirmed_off: float, elapsed: float
) -> None:
    last = HOME.copy()
    target = last + np.asarray(step)
    confirmed = HOME + np.array([confirmed_off, 0.0, 0.0, 0.0, 0.0])
    refusal = target_refusal(
        target,
        last_command=last,
        confirmed=confirmed,
        confirmed_at=0.0,
        now=elapsed,
        period_s=PERIOD_S,
        delta_rad=DELTA,
        lower=_LOWER,
        upper=_UPPER,
        top_speed=_SPEED,
    )
    if refusal is None:
        assert np.linalg.norm(target - last) <= DELTA + 1e-9
        assert np.all(target >= _LOWER - TOLERANCE_RAD) and np.all(target <= _UPPER + TOLERANCE_RAD)
        reach = _SPEED * (elapsed + PERIOD_S) * 1.5 + 7 * DELTA + TOLERANCE_RAD
        assert np.all(np.abs(target - confirmed) <= reach)
    none = target_refusal(
        last,
        last_command=last,
        confirmed=None,
        confirmed_at=None,
        now=elapsed,
        period_s=PERIOD_S,
        delta_rad=DELTA,
        lower=_LOWER,
        upper=_UPPER,
        top_speed=_SPEED,
    )
    assert none == "no confirmed position"
