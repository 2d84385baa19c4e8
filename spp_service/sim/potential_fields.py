"""The potential-field baseline of the paper's Table III (Khatib 1986; DESIGN.md §6).

Per robot and tick, the joint-space step is the negative gradient of

    U(q) = ½ k_att |q − q_f|²  +  Σ_points Σ_obstacles ½ η (1/ρ − 1/ρ0)²   (ρ < ρ0)

the attractive well in joint space plus Khatib's FIRAS repulsion, evaluated at
seven points on the links (shoulder S, elbow E, wrist W, tool tip T and the
middle of each link), where ρ is the surface distance from the point's sphere
(radius of its link capsule) to an obstacle capsule's surface. The repulsive
force on a point, ``F = η (1/ρ − 1/ρ0) / ρ² · n`` (n the unit normal away from
the obstacle), is mapped to joints with the transposed Jacobian of that
point, obtained by forward differences of the forward kinematics.

The step is then held to the same limits as the strategy planner: at most Δ
(rad, Euclidean norm) per 0.2 s tick, joint limits enforced by clipping, and
a step that would put the tool below the table top is not taken (the robot
holds). When the goal is within Δ the robot steps onto it. The obstacles are
exactly the strategy planner's: peers at their current and commanded next
configuration (:class:`spp_service.model.scene.Scene`).

The paper ran potential fields as one 15-DoF manipulator in a commercial
package (Section 3.2); we run it per robot with the same ordered update as
our planner, so the comparison differs only in the planner. Tuning: the gains
are swept by :func:`spp_service.sim.tables.pf_sweep` (``spp reproduce
table3 --pf-sweep``); :data:`DEFAULT_PF` is the best setting that sweep found
(docs/reproduction.md gives the sweep table and the command).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from spp_service.errors import ConfigError
from spp_service.model.robot import joint_points
from spp_service.model.scene import Scene

Array = NDArray[np.float64]

_RHO_MIN_M = 1e-3  # ρ is clamped here: the FIRAS force is unbounded at contact
_JAC_EPS = 1e-6


@dataclass(frozen=True)
class PotentialFieldParams:
    """Gains of the potential field.

    Attributes:
        eta: repulsion gain η (rad·m² per tick: the force η(1/ρ−1/ρ0)/ρ² in
            1/m², through the Jacobian in m/rad, gives a joint step in rad).
        rho0_m: influence distance ρ0 (m); no repulsion beyond it.
        k_att: attractive gain per tick (dimensionless): the unclipped
            attractive step is ``k_att (q_f − q)``.
    """

    eta: float
    rho0_m: float
    k_att: float

    def __post_init__(self) -> None:
        for name in ("eta", "rho0_m", "k_att"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(
                    f"potential field: {name} must be a positive number, got {value!r}"
                )


DEFAULT_PF = PotentialFieldParams(eta=1e-4, rho0_m=0.2, k_att=0.3)
"""Best setting of the 36-point sweep in docs/reproduction.md (``spp reproduce table3
--pf-sweep --sweep-tasks 60 --seed 1``: 179 of 180 robot tasks, no overlap)."""


@dataclass(frozen=True)
class FieldStep:
    """One potential-field step: next configuration, clearance there (m), arrived, held.

    ``blocked``: the straight step towards the goal (the strategy planner's
    "go to goal" candidate) would have come within h of an obstacle, i.e. the
    strategy planner would have had to go around here; measured the same way
    for both planners so that their ``met_fraction`` compare.
    """

    q_next: Array
    clearance_m: float
    arrived: bool
    held: bool
    blocked: bool = False


def _link_points(p: NDArray[np.float64]) -> Array:
    """Seven points on the links from joint points b,B,S,E,W,T (..., 6, 3) -> (..., 7, 3)."""
    s, e, w, t = p[..., 2, :], p[..., 3, :], p[..., 4, :], p[..., 5, :]
    out: Array = np.stack([s, 0.5 * (s + e), e, 0.5 * (e + w), w, 0.5 * (w + t), t], axis=-2)
    return out


def _point_radii(radii: tuple[float, float, float, float]) -> Array:
    _, r1, r2, r3 = radii
    return np.array([r1, r1, max(r1, r2), r2, max(r2, r3), r3, r3])


def repulsive_step(scene: Scene, q: Array, params: PotentialFieldParams) -> tuple[Array, float]:
    """Joint-space repulsion J^T F summed over link points and obstacles, and the smallest ρ (m).

    ``q`` is (5,). Returns the step (5,) in radians per tick (unclipped) and
    the smallest point-to-obstacle surface distance (inf without obstacles).
    """
    obs = scene.obstacles
    starts = np.asarray(obs.starts, dtype=np.float64)
    if starts.shape[0] == 0:
        return np.zeros_like(q), float("inf")
    ends = np.asarray(obs.ends, dtype=np.float64)
    radii = np.asarray(obs.radii, dtype=np.float64)
    n = q.shape[0]
    perturbed = np.repeat(q[None, :], n + 1, axis=0)
    perturbed[1:] += _JAC_EPS * np.eye(n)
    pts = _link_points(
        joint_points(scene.robot, scene.base_m, scene.yaw_rad, perturbed)
    )  # (n+1, 7, 3)
    p0 = pts[0]
    jac = (pts[1:] - p0[None]) / _JAC_EPS  # (n, 7, 3): d point / d q_j
    # Closest points on the obstacle axes.
    seg = ends - starts  # (m, 3)
    seg_len2 = np.einsum("mi,mi->m", seg, seg)
    rel = p0[:, None, :] - starts[None, :, :]  # (7, m, 3)
    t = np.einsum("pmi,mi->pm", rel, seg) / np.where(seg_len2 > 0, seg_len2, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = starts[None] + t[..., None] * seg[None]
    diff = p0[:, None, :] - closest
    dist = np.sqrt(np.einsum("pmi,pmi->pm", diff, diff))
    rho = dist - radii[None, :] - _point_radii(scene.robot.radii_m)[:, None]
    normal = diff / np.where(dist > 0, dist, 1.0)[..., None]
    rho_c = np.maximum(rho, _RHO_MIN_M)
    magnitude = np.where(
        rho < params.rho0_m, params.eta * (1.0 / rho_c - 1.0 / params.rho0_m) / rho_c**2, 0.0
    )
    force = np.einsum("pm,pmi->pi", magnitude, normal)  # (7, 3)
    step: Array = np.einsum("jpi,pi->j", jac, force)
    return step, float(rho.min())


def field_step(
    scene: Scene,
    q: Array,
    goal: Array,
    params: PotentialFieldParams,
    delta_rad: float,
    h_m: float = 0.0,
) -> FieldStep:
    """One tick of the potential-field planner for the robot of ``scene``.

    Args:
        scene: the robot and what it must keep clear of this tick.
        q: current configuration (5,), rad.
        goal: task end (5,), rad.
        params: the field's gains.
        delta_rad: the step limit Δ (rad, Euclidean norm in joint space), > 0.
        h_m: threshold for :attr:`FieldStep.blocked` (m); the field itself ignores it.

    Raises:
        ConfigError: on a non-positive ``delta_rad``.
    """
    if not delta_rad > 0:
        raise ConfigError(f"potential field: delta_rad must be > 0, got {delta_rad!r}")
    p = scene.robot
    to_goal = goal - q
    dist = float(np.linalg.norm(to_goal))
    if dist <= delta_rad:
        clearance, valid = scene.evaluate(goal[None])
        if bool(valid[0]):
            return FieldStep(goal.copy(), float(clearance[0]), True, False, clearance[0] <= h_m)
        straight = goal
    else:
        straight = q + to_goal * (delta_rad / dist)
    rep, _ = repulsive_step(scene, q, params)
    step = params.k_att * to_goal + rep
    norm = float(np.linalg.norm(step))
    if norm > delta_rad:
        step *= delta_rad / norm
    q_next = np.clip(q + step, np.asarray(p.lower_rad), np.asarray(p.upper_rad))
    clearance, valid = scene.evaluate(np.stack([q_next, q, straight]))
    blocked = bool(clearance[2] <= h_m)
    if not bool(valid[0]):
        return FieldStep(q.copy(), float(clearance[1]), False, True, blocked)
    return FieldStep(q_next, float(clearance[0]), False, False, blocked)
