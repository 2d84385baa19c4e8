"""R-subspaces: Gram–Schmidt (eqs. 1–7 fixed), the eq. 8 family, Table I's patterns."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spp_service.errors import ConfigError, PlanningError
from spp_service.planner.subspace import (
    STRATEGIES,
    Strategy,
    alpha_subspace,
    make_subspace,
)

joint = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
q5 = arrays(np.float64, (5,), elements=joint)
q3 = arrays(np.float64, (3,), elements=joint)


def test_paper_strategies() -> None:
    assert {k: v.v2 for k, v in STRATEGIES.items()} == {
        "go-up": (0.0, 0.64, 1.0, 1.0, 0.0),
        "go-up-0.67": (0.0, 0.67, 1.0, 1.0, 0.0),
        "fold": (0.0, 1.0, -1.0, -1.0, 0.0),
        "fold-r2": (0.0, 0.51, -1.0, -1.0, 0.0),
        "go-up-hand-down": (0.0, 1.53, 1.53, -2.51, 0.0),
    }
    assert all(s.local_direction == 1 for s in STRATEGIES.values())
    with pytest.raises(TypeError):
        STRATEGIES["mine"] = Strategy("mine", (0, 1, 0, 0, 0))  # type: ignore[index]
    with pytest.raises(ConfigError, match="local_direction"):
        Strategy("x", (0, 1, 0, 0, 0), 0)


@given(q5, q5, arrays(np.float64, (5,), elements=st.floats(-2, 2)))
def test_make_subspace_orthonormal_and_through_ends(qi, qf, v2) -> None:  # type: ignore[no-untyped-def]
    assume(np.linalg.norm(qf - qi) > 1e-3)
    u1 = (qf - qi) / np.linalg.norm(qf - qi)
    w = v2 - (u1 @ v2) * u1
    assume(np.linalg.norm(w) > 1e-2 * max(np.linalg.norm(v2), 1e-9))
    sub = make_subspace(qi, qf, v2)
    assert np.linalg.norm(sub.u1) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.norm(sub.u2) == pytest.approx(1.0, abs=1e-12)
    assert abs(float(sub.u1 @ sub.u2)) < 1e-10
    np.testing.assert_allclose(sub.to_q(np.zeros(2)), qi, atol=1e-12)
    np.testing.assert_allclose(sub.goal, qf, atol=1e-9)
    np.testing.assert_allclose(sub.to_x(qf), sub.goal_x, atol=1e-9)
    # u2 lies in span(u1, v2) on v2's side.
    assert float(sub.u2 @ v2) > 0.0
    resid = sub.u2 - (sub.u2 @ sub.u1) * sub.u1 - (w / np.linalg.norm(w))
    assert np.linalg.norm(resid) < 1e-9


@given(q5, q5, st.floats(-2, 2), st.floats(-2, 2))
def test_to_x_inverts_to_q(qi, qf, a, b) -> None:  # type: ignore[no-untyped-def]
    assume(np.linalg.norm(qf - qi) > 1e-3)
    v2 = np.array(STRATEGIES["fold"].v2)
    u1 = (qf - qi) / np.linalg.norm(qf - qi)
    assume(np.linalg.norm(v2 - (u1 @ v2) * u1) > 1e-2)
    sub = make_subspace(qi, qf, v2)
    x = np.array([a, b])
    np.testing.assert_allclose(sub.to_x(sub.to_q(x)), x, atol=1e-9)


def test_degenerate_strategies_rejected() -> None:
    qi = np.zeros(5)
    qf = np.array([1.0, 0.5, 0.0, 0.0, 0.0])
    with pytest.raises(PlanningError, match="parallel to the M-line"):
        make_subspace(qi, qf, 2.0 * (qf - qi))
    with pytest.raises(PlanningError, match="parallel to the M-line"):
        make_subspace(qi, qf, (qf - qi) + np.array([0, 0, 1e-6, 0, 0]))
    with pytest.raises(PlanningError, match="parallel"):
        make_subspace(qi, qf, np.zeros(5))
    with pytest.raises(PlanningError, match="qi == qf"):
        make_subspace(qf, qf, STRATEGIES["go-up"].v2)
    with pytest.raises(ConfigError, match="v2 must be 5"):
        make_subspace(qi, qf, (0.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match="shapes"):
        make_subspace(np.zeros(3), qf, STRATEGIES["go-up"].v2)


def test_same_task_and_strategy_give_the_same_subspace() -> None:
    qi = np.array([0.1, 0.2, -0.3, 0.4, 0.0])
    qf = np.array([0.5, -0.1, 0.2, 0.1, 0.0])
    v2 = np.array(STRATEGIES["fold"].v2)
    first = make_subspace(qi, qf, v2)
    assert make_subspace(qi.copy(), list(qf), tuple(v2)) is first
    other = make_subspace(qi, qf, np.array(STRATEGIES["go-up"].v2))
    assert other is not first
    assert not np.allclose(other.u2, first.u2)
    with pytest.raises(PlanningError):  # a refusal is not kept: it is refused again
        make_subspace(qi, qi, v2)
    with pytest.raises(PlanningError):
        make_subspace(qi, qi, v2)
    with pytest.raises(ConfigError):  # shapes are checked before anything is kept
        make_subspace(qi[None, :], qf[None, :], v2)


def test_go_up_detours_upward() -> None:
    # A waist-only move: u2 is v2 itself, normalised; +u2 raises shoulder and elbow.
    qi = np.array([1.0, 0.5, -1.4, -0.6, 0.0])
    qf = np.array([-1.0, 0.5, -1.4, -0.6, 0.0])
    sub = make_subspace(qi, qf, STRATEGIES["go-up"].v2)
    v = np.array(STRATEGIES["go-up"].v2)
    np.testing.assert_allclose(sub.u2, v / np.linalg.norm(v), atol=1e-12)


# ---- eq. 8 and Table I ----------------------------------------------------------

# A representative Problem-1 task: a waist move with the shoulder rising a little
# along the M-line (u1 ≈ (0.9998, 0.02, 0)), which Table I's q1 parts (−0.02) imply.
QI = np.array([-1.0, 0.40, -1.40])
QF = np.array([1.0, 0.44, -1.40])

# Table I: alpha, printed u2, strategy pattern (signs and which of q2, q3 dominates).
TABLE_I = [
    (0.10, (-0.03, 0.21, 0.97), "q3"),
    (0.52, (-0.01, 0.49, 0.86), "q3"),
    (1.04, (-0.02, 0.86, 0.50), "q2"),
    (1.57, (-0.02, 0.99, 0.00), "q2"),
    (2.09, (-0.02, 0.86, -0.50), "q2"),
    (2.61, (-0.01, 0.49, -0.86), "q3"),
    (3.03, (-0.00, 0.10, -0.90), "q3"),
]


@pytest.mark.parametrize(("alpha", "printed", "dominant"), TABLE_I)
def test_table_i_patterns(alpha: float, printed: tuple[float, ...], dominant: str) -> None:
    u2 = alpha_subspace(QI, QF, alpha).u2
    # Signs of the shoulder and elbow parts (go up: both up; fold: elbow down).
    assert u2[1] > 0.0
    if abs(printed[2]) >= 0.05:
        assert np.sign(u2[2]) == np.sign(printed[2])
    else:
        assert abs(u2[2]) < 0.01
    # Which joint moves more (Table I's single and double arrows).
    if dominant == "q2":
        assert abs(u2[1]) >= abs(u2[2]) - 1e-9
    else:
        assert abs(u2[2]) > abs(u2[1])
    # The waist part is small and negative or zero, as printed.
    assert -0.05 < u2[0] <= 0.0
    # Rows 2-6 agree with the printed two decimals (which look truncated,
    # e.g. 0.9998 printed 0.99); rows 1 and 7 are misprinted: row 1 fits
    # alpha = 0.21, row 7's vector has norm 0.91.
    if alpha not in (0.10, 3.03):
        np.testing.assert_allclose(u2, printed, atol=0.02)


def test_alpha_1_57_matches_design() -> None:
    np.testing.assert_allclose(alpha_subspace(QI, QF, 1.57).u2, (-0.02, 0.99, 0.00), atol=0.01)


@given(q3, q3, st.floats(-7.0, 7.0))
def test_alpha_subspace_orthonormal(qi, qf, alpha) -> None:  # type: ignore[no-untyped-def]
    assume(np.linalg.norm(qf - qi) > 1e-3)
    u1 = (qf - qi) / np.linalg.norm(qf - qi)
    assume(np.hypot(u1[0], u1[1]) > 1e-2)
    sub = alpha_subspace(qi, qf, alpha)
    assert np.linalg.norm(sub.u2) == pytest.approx(1.0, abs=1e-12)
    assert abs(float(sub.u1 @ sub.u2)) < 1e-12
    # The n1/n2 conditions: at alpha = pi/2 no elbow part, at alpha = 0 normal to that.
    n1 = alpha_subspace(qi, qf, 0.0).u2
    n2 = alpha_subspace(qi, qf, math.pi / 2).u2
    assert abs(n2[2]) < 1e-12 and n2[1] >= -1e-12
    assert abs(float(n1 @ n2)) < 1e-12 and n1[2] > 0.0
    # alpha + pi spans the same plane with the opposite direction.
    np.testing.assert_allclose(alpha_subspace(qi, qf, alpha + math.pi).u2, -sub.u2, atol=1e-12)


def test_alpha_subspace_errors() -> None:
    with pytest.raises(PlanningError, match="elbow only"):
        alpha_subspace(np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0)
    with pytest.raises(ConfigError, match="3-DoF"):
        alpha_subspace(np.zeros(5), np.ones(5), 1.0)
    with pytest.raises(PlanningError, match="qi == qf"):
        alpha_subspace(np.ones(3), np.ones(3), 1.0)
