"""What the page draws: the cell's static parts and each frame's arm capsules.

The capsules are computed here, on the server, with the planner's forward
kinematics (:func:`spp_service.model.robot.capsules`), so the page shows
exactly the geometry the planner and the clearance monitor reason about; the
page itself knows no kinematics. Lengths in metres, rounded to 0.1 mm on the
wire (far below what a screen shows, and it keeps frames small).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from spp_service.model.cell import Cell
from spp_service.model.geometry import Capsules, capsule_clearance
from spp_service.model.robot import RobotParams, capsules
from spp_service.sim.trace import TraceHeader

#: Decimals of the coordinates sent to the page (metres): 0.1 mm.
_DECIMALS = 4


@dataclass(frozen=True)
class Arm:
    """One robot as drawn: its geometry, where it stands, and the tables it serves."""

    id: str
    params: RobotParams
    base_m: tuple[float, float, float]
    yaw_rad: float
    tables: tuple[str, ...]


@dataclass(frozen=True)
class Scene:
    """The static cell: arms and tables (boxes with a name when known).

    ``tables``: dicts ``{"name", "center", "size", "yaw"}`` (metres, radians);
    a replayed JSON Lines trace has boxes without names (``name`` None), a
    recording names them.
    """

    name: str
    arms: tuple[Arm, ...]
    tables: tuple[dict[str, Any], ...]

    @staticmethod
    def from_cell(cell: Cell, name: str | None = None) -> Scene:
        """The scene of a cell file, titled ``name`` (default: the cell file's own name)."""
        arms = tuple(
            Arm(
                id=r.id,
                params=cell.robot,
                base_m=(float(r.base_m[0]), float(r.base_m[1]), float(r.base_m[2])),
                yaw_rad=float(r.yaw_rad),
                tables=tuple(r.tables),
            )
            for r in cell.robots
        )
        tables = tuple(
            {
                "name": t.name,
                "center": list(t.center_m),
                "size": list(t.size_m),
                "yaw": t.yaw_rad,
            }
            for t in cell.tables
        )
        return Scene(name=name or cell.name, arms=arms, tables=tables)

    @staticmethod
    def from_trace(header: TraceHeader, name: str, table_names: Sequence[str] = ()) -> Scene:
        """The scene a trace header describes (each robot's own geometry).

        ``table_names`` names the header's boxes in order; empty (or not one
        per box): the boxes are unnamed.
        """
        names: Sequence[str | None] = (
            table_names if len(table_names) == len(header.boxes) else [None] * len(header.boxes)
        )
        arms = tuple(
            Arm(
                id=r.id,
                params=RobotParams(
                    d1_m=r.d1_m,
                    a1_m=r.a1_m,
                    a2_m=r.a2_m,
                    a3_m=r.a3_m,
                    lt_m=r.lt_m,
                    radii_m=r.radii_m,
                ),
                base_m=r.base_m,
                yaw_rad=r.yaw_rad,
                tables=(),
            )
            for r in header.robots
        )
        tables = tuple(
            {"name": n, "center": list(b.center_m), "size": list(b.size_m), "yaw": b.yaw_rad}
            for n, b in zip(names, header.boxes, strict=True)
        )
        return Scene(name=name, arms=arms, tables=tables)

    def arm(self, robot: str) -> Arm | None:
        """The arm called ``robot``, or None."""
        return next((a for a in self.arms if a.id == robot), None)

    def to_json(self) -> dict[str, Any]:
        """The description the page gets once, when its WebSocket opens."""
        return {
            "name": self.name,
            "robots": [
                {
                    "id": a.id,
                    "base": list(a.base_m),
                    "yaw": a.yaw_rad,
                    "radii": list(a.params.radii_m),
                    "tables": list(a.tables),
                }
                for a in self.arms
            ],
            "tables": list(self.tables),
        }

    def capsules(self, q: Mapping[str, Sequence[float]]) -> dict[str, list[list[float]]]:
        """Each arm's four capsules at ``q`` (radians, by robot id) as ``[x0,y0,z0,x1,y1,z1]``.

        Arms missing from ``q`` are left out (no state yet). Order: base,
        upper arm, forearm, tool (radii as in :meth:`to_json`).
        """
        out: dict[str, list[list[float]]] = {}
        for arm in self.arms:
            joints = q.get(arm.id)
            if joints is None:
                continue
            starts, ends = capsules(arm.params, np.asarray(arm.base_m), arm.yaw_rad, joints)
            segs = np.round(np.concatenate([starts, ends], axis=-1), _DECIMALS)
            out[arm.id] = segs.tolist()
        return out

    def robot_distances(self, q: Mapping[str, Sequence[float]]) -> list[dict[str, Any]]:
        """The surface distance between every two arms at ``q`` (metres; negative = overlap).

        Robot–robot only (no table or box), from the same capsules as
        :meth:`capsules`; arms missing from ``q`` are left out. Rows
        ``{"a", "b", "distance_m"}`` with ``a < b``, rounded to 0.1 mm.
        """
        shapes: dict[str, Capsules] = {}
        for arm in self.arms:
            joints = q.get(arm.id)
            if joints is None:
                continue
            starts, ends = capsules(arm.params, np.asarray(arm.base_m), arm.yaw_rad, joints)
            shapes[arm.id] = Capsules(
                np.asarray(starts), np.asarray(ends), np.asarray(arm.params.radii_m, dtype=float)
            )
        ids = sorted(shapes)
        rows = []
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                d = float(
                    capsule_clearance(shapes[a].starts, shapes[a].ends, shapes[a].radii, shapes[b])
                )
                rows.append({"a": a, "b": b, "distance_m": round(d, _DECIMALS)})
        return rows
