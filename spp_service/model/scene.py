"""What one robot must keep clear of during one tick (docs/design.md §4 "Clearance").

A :class:`Scene` holds the robot (geometry, base, yaw), the obstacle
capsules (peers at their current and commanded configurations, stopped
robots) and the cell's static boxes (tables). It answers two batched
questions about candidate configurations:

- ``clearance(q)``: the smallest surface distance, metres, from the robot to
  every obstacle: all four of its capsules against the obstacle capsules,
  and the upper arm and forearm against the boxes. The tool is not checked
  against the boxes: it has to come down to the table to pick, and
  ``valid`` keeps it above the tables instead. The base does not move, so
  its distance to the boxes is the cell validator's business.
- ``valid(q)``: joint limits, and tool tip ``T`` and wrist ``W`` above the
  working surface — above ``table_top_z_m`` everywhere, and above a table's
  own top wherever they are over its footprint.

``q`` may be 5-DoF, or 3-DoF (Problem 1), which is expanded with
``q4 = q5 = 0`` (:func:`spp_service.model.robot.expand`).

Three backends answer the same questions on the same scene:

- ``"numba"`` (the default of :meth:`Scene.in_cell`): the compiled hot path of
  :mod:`spp_service.model.compiled`, kinematics, distances and validity in
  one call; agrees with the numpy reference to rounding and takes the same
  decisions (tests/planner/test_compiled.py);
- ``"numpy"``: the batched numpy reference;
- ``"fcl"``: ``clearance`` from python-fcl (same result within fcl's
  tolerances; slower), a cross-check.

A robot's scene in a cell is built with :meth:`Scene.in_cell`: the one
constructor the planner, the simulator, the service and the tests use. A tick
that only has new obstacles takes :meth:`Scene.with_obstacles` of that scene.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spp_service.errors import ConfigError
from spp_service.model import compiled
from spp_service.model.geometry import (
    Box,
    BoxSet,
    Capsules,
    FclScene,
    box_set,
    capsule_clearances,
)
from spp_service.model.robot import RobotParams, expand, joint_points, within_limits

if TYPE_CHECKING:
    from spp_service.model.cell import Cell

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "Backend", "Scene", "robot_obstacles"]

Backend = Literal["numpy", "numba", "fcl"]
BACKENDS: tuple[Backend, ...] = ("numpy", "numba", "fcl")
FloatArray = NDArray[np.float64]

BACKEND_ENV = "SPP_SCENE_BACKEND"
"""Environment variable that picks :data:`DEFAULT_BACKEND` for a process (read at import)."""


def _default_backend() -> Backend:
    name = os.environ.get(BACKEND_ENV, "numba")
    for backend in BACKENDS:
        if name == backend:
            return backend
    raise ConfigError(f"{BACKEND_ENV}={name!r}: must be one of {list(BACKENDS)}")


DEFAULT_BACKEND: Backend = _default_backend()
"""The backend of :meth:`Scene.in_cell` and :func:`robot_obstacles`: the compiled hot path,
unless ``SPP_SCENE_BACKEND`` names another (``numpy`` runs a whole simulation or service on
the reference, e.g. to compare results and speed in benchmarks/bench_backends.py)."""


# Capsule indices (spp_service.model.robot.capsules): base, upper arm, forearm, tool.
_MOVING = slice(1, 4)
_BOX_CHECKED = slice(1, 3)


@functools.lru_cache(maxsize=16)
def _packed_robot(robot: RobotParams) -> tuple[FloatArray, bool]:
    """The compiled kernels' constants of ``robot`` (:func:`compiled.pack_robot`) and whether
    the compiled kinematics covers it (:func:`compiled.kinematics_supported`), once."""
    packed = compiled.pack_robot(robot)
    packed.setflags(write=False)
    return packed, compiled.kinematics_supported(robot)


@dataclass(frozen=True)
class Scene:
    """One robot's obstacles for one tick; see the module docstring.

    ``base_m`` (3,) metres, ``yaw_rad`` radians, ``table_top_z_m`` metres
    (``-inf``: no working surface). Raises ConfigError for a bad backend or
    base. In a cell, build it with :meth:`in_cell`.
    """

    robot: RobotParams
    base_m: FloatArray
    yaw_rad: float
    obstacles: Capsules
    boxes: tuple[Box, ...] = ()
    table_top_z_m: float = -math.inf
    backend: Backend = "numpy"
    _radii: FloatArray = field(init=False, repr=False, compare=False)
    _base_seg: FloatArray = field(init=False, repr=False, compare=False)
    _box_set: BoxSet = field(init=False, repr=False, compare=False)
    _fcl: FclScene | None = field(init=False, repr=False, compare=False)
    _site: FloatArray = field(init=False, repr=False, compare=False)
    _packed: FloatArray | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        base = np.asarray(self.base_m, dtype=np.float64)
        if base.shape != (3,) or not np.isfinite(base).all():
            raise ConfigError(f"Scene.base_m must be 3 finite numbers, got {base.tolist()}")
        if self.backend not in BACKENDS:
            raise ConfigError(
                f"Scene.backend must be one of {list(BACKENDS)}, got {self.backend!r}"
            )
        object.__setattr__(self, "base_m", base)
        object.__setattr__(self, "boxes", tuple(self.boxes))
        radii = np.asarray(self.robot.radii_m, dtype=np.float64)
        object.__setattr__(self, "_radii", radii)
        # The base capsule b -> B never moves.
        base_seg = np.array([base, base])
        base_seg[1, 2] += self.robot.d1_m
        object.__setattr__(self, "_base_seg", base_seg)
        object.__setattr__(self, "_box_set", box_set(self.boxes))
        fcl_scene = FclScene(self.obstacles, self.boxes) if self.backend == "fcl" else None
        object.__setattr__(self, "_fcl", fcl_scene)
        if self.backend == "numba":
            site = compiled.pack_site(
                base, float(self.yaw_rad), float(self.table_top_z_m), base_seg
            )
            object.__setattr__(self, "_site", site)
        # the robot's constants for the compiled entry points; None: the numpy kinematics
        packed, compiled_kinematics = _packed_robot(self.robot)
        object.__setattr__(
            self, "_packed", packed if self.backend == "numba" and compiled_kinematics else None
        )

    @classmethod
    def in_cell(
        cls,
        cell: Cell,
        robot_id: str,
        obstacles: Capsules | None = None,
        *,
        boxes: Sequence[Box] | None = None,
        backend: Backend = DEFAULT_BACKEND,
    ) -> Scene:
        """What robot ``robot_id`` of ``cell`` must keep clear of: ``obstacles`` (default
        none), the cell's tables as boxes (or just ``boxes``, e.g. a pruned subset) and the
        cell's working surface. Raises ConfigError for a robot not in the cell."""
        place = cell.placement(robot_id)
        return cls(
            robot=cell.robot,
            base_m=np.asarray(place.base_m, dtype=np.float64),
            yaw_rad=float(place.yaw_rad),
            obstacles=obstacles if obstacles is not None else Capsules.empty(),
            boxes=tuple(cell.boxes() if boxes is None else boxes),
            table_top_z_m=cell.table_top_z_m(robot_id),
            backend=backend,
        )

    def with_obstacles(self, obstacles: Capsules) -> Scene:
        """This scene with other ``obstacles``: the per-tick scene of a robot whose place and
        boxes stay (the constants are shared with this one, not built and checked again)."""
        scene = object.__new__(Scene)
        scene.__dict__.update(self.__dict__)
        object.__setattr__(scene, "obstacles", obstacles)
        if self.backend == "fcl":
            object.__setattr__(scene, "_fcl", FclScene(obstacles, self.boxes))
        return scene

    @property
    def compiled(self) -> bool:
        """Whether the compiled entry points take this scene (:meth:`kernel_inputs`)."""
        return self._packed is not None

    def kernel_inputs(self) -> tuple[FloatArray, ...]:
        """The scene as the compiled entry points take it (:func:`compiled.evaluate`):
        ``(robot, site, obstacle starts, ends, radii, boxes)``, packed. Raises ConfigError
        unless the backend is numba and the compiled kinematics covers the robot."""
        robot = self._packed
        if robot is None:
            raise ConfigError(
                f"Scene.kernel_inputs needs the numba backend and relative joint angles, "
                f"got backend {self.backend!r}"
            )
        obs = self.obstacles
        return robot, self._site, obs.starts, obs.ends, obs.radii, self._box_set.packed

    def _compiled_evaluate(
        self, q5: FloatArray, pts: FloatArray | None = None
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """The numba backend: clearance and validity of q5 (k, 5) in one compiled call
        (kinematics too, unless the joint points ``pts`` are given)."""
        robot, compiled_kinematics = _packed_robot(self.robot)
        obs = self.obstacles
        q = np.ascontiguousarray(q5)
        boxes = self._box_set.packed
        if pts is None and compiled_kinematics:
            result: tuple[FloatArray, NDArray[np.bool_]] = compiled.evaluate(
                q, robot, self._site, obs.starts, obs.ends, obs.radii, boxes
            )
            return result
        if pts is None:
            pts = joint_points(self.robot, self.base_m, self.yaw_rad, q)
        result = compiled.evaluate_points(
            np.ascontiguousarray(pts), q, robot, self._site, obs.starts, obs.ends, obs.radii, boxes
        )
        return result

    def _full(self, q: ArrayLike) -> FloatArray:
        arr = np.asarray(q, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] not in (3, 5):
            raise ConfigError(f"Scene: q must have shape (k, 5) or (k, 3), got shape {arr.shape}")
        return expand(arr) if arr.shape[1] == 3 else arr

    def _clearance_of_points(self, pts: FloatArray) -> FloatArray:
        """Clearance (k,) of the arm given its joint points (k, 6, 3)."""
        if self.backend == "numba":
            q_unused = np.zeros((pts.shape[0], 0))  # limits are not part of clearance
            return self._compiled_evaluate(q_unused, pts)[0]
        k = pts.shape[0]
        starts = pts[:, 2:5]  # S, E, W: upper arm, forearm, tool
        ends = pts[:, 3:6]  # E, W, T
        if self._fcl is not None:
            base = float(
                self._fcl.capsule_clearance(
                    self._base_seg[None, :1], self._base_seg[None, 1:], self._radii[:1]
                )[0]
            )
            fcl_obs = self._fcl.capsule_clearance(starts, ends, self._radii[_MOVING])
            box = self._fcl.box_clearance(starts[:, :2], ends[:, :2], self._radii[_BOX_CHECKED])
            fcl_result: FloatArray = np.minimum(np.minimum(fcl_obs, box), base)
            return fcl_result
        # One batched call for the moving capsules of every candidate and the base.
        seg_s = np.concatenate([starts.reshape(-1, 3), self._base_seg[:1]])
        seg_e = np.concatenate([ends.reshape(-1, 3), self._base_seg[1:]])
        per = capsule_clearances(seg_s, seg_e, 0.0, self.obstacles)  # radii subtracted below
        moving = (per[:-1].reshape(k, 3) - self._radii[_MOVING]).min(axis=1)
        obs: FloatArray = np.minimum(moving, per[-1] - self._radii[0])
        if not self.boxes:
            return obs
        return self._box_set.clearance_below(
            starts[:, :2], ends[:, :2], self._radii[_BOX_CHECKED], obs
        )

    def _valid_points(self, q5: FloatArray, points: FloatArray) -> NDArray[np.bool_]:
        ok = within_limits(self.robot, q5)
        tip_wrist = points[:, [5, 4], :]  # (k, 2, 3)
        heights = tip_wrist[..., 2]
        if self._box_set.tops.size and self._box_set.tops.max() > self.table_top_z_m:
            # Some table stands above the working surface: look up what is below.
            floor = np.maximum(self.table_top_z_m, self._box_set.top_below(tip_wrist))
            result: NDArray[np.bool_] = ok & (heights >= floor).all(axis=-1)
        else:
            result = ok & (heights >= self.table_top_z_m).all(axis=-1)
        return result

    def evaluate(self, q: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_]]:
        """``(clearance(q), valid(q))`` from one forward-kinematics pass.

        q (k, 5) or (k, 3) -> clearance (k,) metres, valid (k,) bools.
        """
        q5 = self._full(q)
        if self.backend == "numba":
            return self._compiled_evaluate(q5)
        pts = joint_points(self.robot, self.base_m, self.yaw_rad, q5)
        return self._clearance_of_points(pts), self._valid_points(q5, pts)

    def clearance(self, q: ArrayLike) -> FloatArray:
        """Smallest distance (k,) from the robot at each q (k, 5|3) to the obstacles, metres.

        ``inf`` when there is nothing at all; negative means overlap.
        """
        q5 = self._full(q)
        if self.backend == "numba":
            return self._compiled_evaluate(q5)[0]
        return self._clearance_of_points(joint_points(self.robot, self.base_m, self.yaw_rad, q5))

    def valid(self, q: ArrayLike) -> NDArray[np.bool_]:
        """Whether each q (k, 5|3) is within the joint limits with tool tip and wrist above
        the working surface (module docstring)."""
        q5 = self._full(q)
        if self.backend == "numba":
            return self._compiled_evaluate(q5)[1]
        return self._valid_points(q5, joint_points(self.robot, self.base_m, self.yaw_rad, q5))


def robot_obstacles(
    robot: RobotParams,
    bases_m: ArrayLike,
    yaws_rad: ArrayLike,
    qs: ArrayLike,
    backend: Backend = DEFAULT_BACKEND,
) -> Capsules:
    """The capsules of P robots, each at k configurations (e.g. its q and q_cmd).

    ``bases_m`` (P, 3) metres, ``yaws_rad`` (P,), ``qs`` (P, k, 5) radians.
    Each robot's base capsule is included once (it does not move), then its
    upper arm, forearm and tool at every configuration: P + 3 P k capsules,
    from one forward-kinematics call (compiled for ``backend="numba"``, the
    same capsules to rounding). Raises ConfigError on wrong shapes.
    """
    q = np.asarray(qs, dtype=np.float64)
    bases = np.asarray(bases_m, dtype=np.float64)
    yaws = np.asarray(yaws_rad, dtype=np.float64)
    if q.ndim != 3 or bases.shape != (q.shape[0], 3) or yaws.shape != (q.shape[0],):
        raise ConfigError(
            f"robot_obstacles: bases_m {bases.shape}, yaws_rad {yaws.shape} and qs {q.shape} "
            "must be (P, 3), (P,), (P, k, 5)"
        )
    n_robots, k = q.shape[0], q.shape[1]
    packed, compiled_kinematics = _packed_robot(robot) if backend == "numba" else (None, False)
    if packed is not None and compiled_kinematics:
        try:
            starts_c, ends_c, rad_c = compiled.robot_capsules(
                np.ascontiguousarray(bases),
                np.ascontiguousarray(yaws),
                np.ascontiguousarray(q),
                packed,
            )
        except ValueError as exc:  # a NaN or inf in the inputs
            raise ConfigError(str(exc)) from None
        return Capsules.of_kernel(starts_c, ends_c, rad_c)
    pts = joint_points(robot, bases[:, None, :], yaws[:, None], q)  # (P, k, 6, 3)
    radii = np.asarray(robot.radii_m, dtype=np.float64)
    starts = np.concatenate([pts[:, 0, 0], pts[:, :, 2:5].reshape(-1, 3)])
    ends = np.concatenate([pts[:, 0, 1], pts[:, :, 3:6].reshape(-1, 3)])
    rad = np.concatenate([np.full(n_robots, radii[0]), np.tile(radii[1:], n_robots * k)])
    return Capsules(starts, ends, rad)
