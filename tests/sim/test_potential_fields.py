"""The potential-field baseline: reaches a goal in free space, gets stuck in a local minimum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.cell import load_cell
from spp_service.model.geometry import Capsules
from spp_service.model.robot import RobotParams
from spp_service.model.scene import Scene, robot_obstacles
from spp_service.planner.params import default_step_params
from spp_service.planner.step import Behaviour, StepParams, plan_step
from spp_service.planner.subspace import STRATEGIES, make_subspace
from spp_service.sim.potential_fields import (
    DEFAULT_PF,
    PotentialFieldParams,
    _field_constants,
    _point_radii,
    field_step,
    repulsive_step,
)

DELTA = 0.1
POSE = [0.3, -1.0, -0.8, 0.0]  # shoulder, elbow, wrist, roll: tool low, 0.53 m out
Q_START = np.array([-0.7, *POSE])
Q_GOAL = np.array([0.7, *POSE])
# A pole 0.45 m in front of the base, 0.7 m tall, straight across the waist sweep.
POLE = Capsules(
    starts=np.array([[0.45, 0.0, 0.0]]), ends=np.array([[0.45, 0.0, 0.7]]), radii=np.array([0.05])
)


def _scene(obstacles: Capsules) -> Scene:
    return Scene(
        robot=RobotParams(),
        base_m=np.zeros(3),
        yaw_rad=0.0,
        obstacles=obstacles,
        boxes=(),
        table_top_z_m=0.0,
    )


def _run(scene: Scene, params: PotentialFieldParams, ticks: int) -> tuple[np.ndarray, bool]:
    q = Q_START.copy()
    path = [q]
    for _ in range(ticks):
        step = field_step(scene, q, Q_GOAL, params, DELTA)
        q = step.q_next
        path.append(q)
        if step.arrived:
            return np.array(path), True
    return np.array(path), False


@pytest.mark.parametrize("params", [DEFAULT_PF, PotentialFieldParams(1e-3, 0.15, 1.0)])
def test_free_space_goes_straight_to_the_goal(params: PotentialFieldParams) -> None:
    path, arrived = _run(_scene(Capsules.empty()), params, 100)
    assert arrived
    assert np.array_equal(path[-1], Q_GOAL)
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= DELTA + 1e-12
    # straight along the M-line, always closer
    dist = np.linalg.norm(path - Q_GOAL, axis=1)
    assert np.all(np.diff(dist) < 0)
    direction = (Q_GOAL - Q_START) / np.linalg.norm(Q_GOAL - Q_START)
    off_line = (path - Q_START) - np.outer((path - Q_START) @ direction, direction)
    assert np.abs(off_line).max() < 1e-12
    # the direct M-line time ceil(|qf - qi| / Δ) when the well saturates the step
    # (k_att >= 1); a weaker well slows down near the goal
    direct = math.ceil(np.linalg.norm(Q_GOAL - Q_START) / DELTA)
    if params.k_att >= 1.0:
        assert len(path) - 1 == direct
    else:
        assert len(path) - 1 > direct


@pytest.mark.parametrize(
    "params",
    [DEFAULT_PF, PotentialFieldParams(1e-2, 0.25, 0.3), PotentialFieldParams(1e-4, 0.08, 1.0)],
)
def test_pole_across_the_sweep_is_a_local_minimum(params: PotentialFieldParams) -> None:
    path, arrived = _run(_scene(POLE), params, 300)
    assert not arrived
    # it never gets past the pole (waist 0 points at it) and stays far from the goal
    assert path[:, 0].max() < 0.0
    assert np.linalg.norm(path[-100:] - Q_GOAL, axis=1).min() > 0.5


def test_repulsion_pushes_away_from_the_obstacle() -> None:
    scene = _scene(POLE)
    q = np.array([-0.25, *POSE])
    rep, rho = repulsive_step(scene, q, DEFAULT_PF)
    assert 0 < rho < DEFAULT_PF.rho0_m
    assert rep[0] < 0  # the pole is at waist 0: repulsion turns the waist back
    before = float(scene.clearance(q[None])[0])
    after = float(scene.clearance((q + 1e-3 * rep / np.linalg.norm(rep))[None])[0])
    assert after > before


def test_bad_gains_are_refused() -> None:
    with pytest.raises(ConfigError, match="rho0_m"):
        PotentialFieldParams(eta=1e-3, rho0_m=0.0, k_att=1.0)
    with pytest.raises(ConfigError, match="delta_rad"):
        field_step(_scene(POLE), Q_START, Q_GOAL, DEFAULT_PF, 0.0)


def test_the_go_up_strategy_passes_the_pole_that_stops_the_field() -> None:
    # The pole's local minimum is not a dead end: going up inside the R-subspace
    # (eq. 12) gets over it, without ever changing the local direction.
    strategy = STRATEGIES["go-up"]
    subspace = make_subspace(Q_START, Q_GOAL, strategy.v2)
    params = StepParams(delta_rad=DELTA, h_m=default_step_params().h_m)
    scene = _scene(POLE)
    q = Q_START.copy()
    behaviours = set()
    for _ in range(300):
        step = plan_step(q, subspace, strategy.local_direction, scene, params)
        behaviours.add(step.behaviour)
        q = step.q_next
        if step.arrived:
            break
    assert step.arrived
    assert Behaviour.AROUND in behaviours
    assert Behaviour.DIRECTION_CHANGED not in behaviours


def test_compiled_repulsion_is_the_reference_to_rounding() -> None:
    """A compiled scene's repulsion against the numpy reference on random arms and peers.

    Not bit for bit: the Jacobians are forward differences (1e-6 rad), which turn
    the kinematics' rounding (1e-16 m) into 1e-10.
    """
    cell = load_cell("paper-1.1")
    peers = [r for r in cell.robots if r.id != "r1"]
    bases = np.array([r.base_m for r in peers])
    yaws = np.array([r.yaw_rad for r in peers])
    params = PotentialFieldParams(eta=1e-4, rho0_m=0.4, k_att=0.3)
    rng = np.random.default_rng(8)
    pushed = 0
    for _ in range(300):
        q = rng.uniform(-1.0, 1.0, 5) * np.array([1.5, 0.8, 1.2, 1.2, 2.0])
        obstacles = robot_obstacles(cell.robot, bases, yaws, rng.uniform(-0.8, 0.8, (2, 2, 5)))
        ref, ref_rho = repulsive_step(
            Scene.in_cell(cell, "r1", obstacles, backend="numpy"), q, params
        )
        fast = Scene.in_cell(cell, "r1", obstacles, backend="numba")
        robot, site, obs_s, obs_e, obs_r, _ = fast.kernel_inputs()
        got, rho = compiled.point_repulsion(
            q,
            robot,
            site,
            obs_s,
            obs_e,
            obs_r,
            _point_radii(cell.robot.radii_m),
            _field_constants(params),
        )
        assert rho == pytest.approx(ref_rho, abs=1e-12)
        scale = max(float(np.abs(ref).max()), 1e-12)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6 * scale)
        pushed += bool(np.abs(ref).max() > 0)
    assert pushed > 30  # many of the arms were within reach of a peer
