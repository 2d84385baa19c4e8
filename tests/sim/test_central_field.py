"""The centralised potential field: its gradient, its bounded step, its faults."""

from __future__ import annotations

import dataclasses

import numpy as np

from spp_service.model import compiled
from spp_service.model.cell import load_cell
from spp_service.model.geometry import Capsules, box_set
from spp_service.model.robot import capsules, joint_points
from spp_service.model.scene import Scene, robot_obstacles
from spp_service.sim import potential_fields as pfm


def _scene(with_peer: bool) -> tuple[Scene, np.ndarray, np.ndarray]:
    cell = load_cell("paper-1.1")
    me, peer = cell.placement("r1"), cell.placement("r2")
    obstacles = Capsules.empty()
    if with_peer:
        s, e = capsules(cell.robot, np.array(peer.base_m), peer.yaw_rad, cell.spot("r2", "L2"))
        obstacles = Capsules(s, e, np.asarray(cell.robot.radii_m))
    scene = Scene(
        robot=cell.robot,
        base_m=np.array(me.base_m),
        yaw_rad=me.yaw_rad,
        obstacles=obstacles,
        boxes=tuple(cell.boxes()),
        table_top_z_m=cell.table_top_z_m("r1"),
    )
    return scene, cell.spot("r1", "L1"), cell.spot("r1", "L2")


def _potential(scene: Scene, q: np.ndarray, goal: np.ndarray, p: pfm.PotentialFieldParams) -> float:
    """The centralised potential of one robot's terms, written out independently."""
    pts = joint_points(scene.robot, scene.base_m, scene.yaw_rad, np.stack([q, goal]))
    u = (
        0.5
        * p.k_op
        * sum(float(((pts[0, k] - pts[1, k]) ** 2).sum()) for k in pfm.WELL_POINTS[p.well])
    )
    u += 0.5 * p.k_att * (q[4] - goal[4]) ** 2
    radii = scene.robot.radii_m
    obs = scene.obstacles
    # dense sampling of our moving capsules against the obstacle capsules
    for c, (i0, i1) in enumerate(((2, 3), (3, 4), (4, 5))):
        s = np.linspace(0, 1, 801)[:, None]
        ours = pts[0, i0] + s * (pts[0, i1] - pts[0, i0])
        for m in range(len(obs)):
            t = np.linspace(0, 1, 801)[:, None]
            theirs = obs.starts[m] + t * (obs.ends[m] - obs.starts[m])
            d = np.linalg.norm(ours[:, None] - theirs[None], axis=-1).min()
            rho = d - radii[c + 1] - obs.radii[m]
            if rho < p.rho0_m:
                u += 0.5 * p.eta * (1 / max(rho, 1e-3) - 1 / p.rho0_m) ** 2
    return float(u)


def test_gradient_is_that_of_the_potential() -> None:
    scene, q, goal = _scene(with_peer=True)
    q = q + np.array([-0.4, 0.1, 0.1, 0.0, 0.2])  # on the way, near r2's parked arm
    params = dataclasses.replace(pfm.DEFAULT_CENTRAL_PF, rho0_m=0.5)
    grad = pfm._central_gradient(scene, q, goal, params, ())
    eps = 1e-5

    def u(x: np.ndarray) -> float:
        return _potential(scene, x, goal, params)

    numeric = np.array([(u(q + eps * e) - u(q - eps * e)) / (2 * eps) for e in np.eye(5)])
    np.testing.assert_allclose(grad, numeric, rtol=2e-2, atol=2e-5)


def test_free_motion_arrives_with_steps_bounded_by_delta() -> None:
    scene, q, goal = _scene(with_peer=False)
    for attraction in ("operational", "joint"):
        params = dataclasses.replace(pfm.DEFAULT_CENTRAL_PF, attraction=attraction)
        x = q.copy()
        for _ in range(1000):
            fs = pfm.central_step(scene, x, goal, params, 0.05, 0.1, ())
            assert np.linalg.norm(fs.q_next - x) <= 0.05 + 1e-12
            x = fs.q_next
            if fs.arrived:
                break
        assert fs.arrived and np.array_equal(x, goal)


def test_compiled_gradient_is_the_reference_to_rounding() -> None:
    """The compiled gradient (a compiled scene's) against the numpy reference, both wells.

    Not bit for bit: the Jacobians are forward differences (step 1e-6 rad), which
    turn the kinematics' rounding (1e-16 m, summed in another order) into 1e-10.
    """
    cell = load_cell("paper-1.1")
    peers = [r for r in cell.robots if r.id != "r1"]
    bases = np.array([r.base_m for r in peers])
    yaws = np.array([r.yaw_rad for r in peers])
    tables = tuple(cell.boxes())
    rng = np.random.default_rng(5)
    wells = (pfm.DEFAULT_CENTRAL_PF, dataclasses.replace(pfm.DEFAULT_PF, attraction="joint"))
    for i in range(300):
        q = rng.uniform(-1.0, 1.0, 5) * np.array([1.5, 0.8, 1.2, 1.2, 2.0])
        goal = q + 0.3 * rng.normal(size=5)
        obstacles = robot_obstacles(cell.robot, bases, yaws, rng.uniform(-0.8, 0.8, (2, 1, 5)))
        params = wells[i % 2]
        reference = Scene.in_cell(cell, "r1", obstacles, backend="numpy")
        fast = Scene.in_cell(cell, "r1", obstacles, backend="numba")
        ref = pfm._central_gradient(reference, q, goal, params, tables)
        robot, site, obs_s, obs_e, obs_r, _ = fast.kernel_inputs()
        got = compiled.central_gradient(
            q,
            goal,
            robot,
            site,
            obs_s,
            obs_e,
            obs_r,
            box_set(tables).packed,
            pfm._field_constants(params),
            params.attraction == "operational",
        )
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6 * float(np.abs(ref).max()))
