"""A PNG of the cell at one moment: every arm's capsules and the static boxes, in 3-D.

Drawn with matplotlib's Agg backend (no display needed). Capsules are thick
lines whose width follows the capsule radius; boxes (tables) are wireframes.
The two closest points of any two robots (surface to surface, the planner's
capsules: :func:`spp_service.console.closest.closest_approach`) are marked in
red, joined, and labelled with the distance; a legend names each robot, the
tables and that mark. Used for the moment of minimum clearance of a
``spp cell`` run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from spp_service.cellrun.monitor import Placement
from spp_service.console.closest import Approach, ArmPose, closest_approach
from spp_service.errors import ConfigError
from spp_service.model.geometry import Box
from spp_service.model.robot import RobotParams, capsules

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
# Line width in points per metre of capsule radius, chosen so that a 0.05 m
# forearm looks about as thick as it is at the figure's usual scale.
_POINTS_PER_M = 160.0


def _box_edges(box: Box) -> list[tuple[np.ndarray, np.ndarray]]:
    c = np.asarray(box.center, dtype=float)
    half = np.asarray(box.size, dtype=float) / 2.0
    cy, sy = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    rot = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    corners = {}
    for ix in (-1, 1):
        for iy in (-1, 1):
            for iz in (-1, 1):
                corners[(ix, iy, iz)] = c + rot @ (half * np.array([ix, iy, iz]))
    edges = []
    for (ix, iy, iz), p in corners.items():
        for axis in range(3):
            key = [ix, iy, iz]
            if key[axis] == -1:
                key[axis] = 1
                edges.append((p, corners[(key[0], key[1], key[2])]))
    return edges


def draw_cell(
    path: str | Path,
    params: RobotParams,
    placements: Sequence[Placement],
    q: Mapping[str, Sequence[float]],
    boxes: Sequence[Box] = (),
    title: str = "",
) -> Approach | None:
    """Write a PNG of the robots at configurations ``q`` (radians, by robot id).

    Robots without a configuration in ``q`` are left out. Returns the closest
    approach marked (None with fewer than two robots). Raises ConfigError if
    the file cannot be written.
    """
    arms = [ArmPose(p.robot, params, p.base_m, p.yaw_rad) for p in placements]
    closest = closest_approach(arms, {r: np.asarray(v) for r, v in q.items()})
    fig = plt.figure(figsize=(8.0, 6.6), dpi=110)
    try:
        ax = fig.add_subplot(projection="3d")
        handles: list[Line2D] = []
        if boxes:
            handles.append(Line2D([], [], color="0.6", linewidth=0.8, label="tables"))
        for box in boxes:
            for a, b in _box_edges(box):
                ax.plot(
                    *zip(a, b, strict=True),
                    color="0.6",
                    linewidth=0.8,
                )
        for i, place in enumerate(placements):
            if place.robot not in q:
                continue
            colour = _COLOURS[i % len(_COLOURS)]
            starts, ends = capsules(
                params, np.asarray(place.base_m), place.yaw_rad, np.asarray(q[place.robot])
            )
            for s, e, radius in zip(starts, ends, params.radii_m, strict=True):
                ax.plot(
                    *zip(s, e, strict=True),
                    color=colour,
                    linewidth=radius * _POINTS_PER_M,
                    solid_capstyle="round",
                    alpha=0.8,
                )
            handles.append(Line2D([], [], color=colour, linewidth=6, alpha=0.8, label=place.robot))
            ax.text(
                place.base_m[0],
                place.base_m[1],
                0.0,
                place.robot,
                color=colour,
                fontsize=11,
                fontweight="bold",
            )
        if closest is not None:
            pa, pb = np.asarray(closest.point_a), np.asarray(closest.point_b)
            label = (
                f"closest points {closest.a}–{closest.b}: {closest.distance_m * 1000:.0f} mm"
                if closest.distance_m >= 0
                else f"overlap {closest.a}–{closest.b}: {-closest.distance_m * 1000:.0f} mm"
            )
            ax.plot(
                *zip(pa, pb, strict=True),
                color="red",
                linewidth=1.5,
                linestyle="--",
                marker="o",
                markersize=5,
            )
            handles.append(
                Line2D([], [], color="red", linewidth=1.5, linestyle="--", marker="o", label=label)
            )
            mid = (pa + pb) / 2
            ax.text(
                mid[0],
                mid[1],
                mid[2] + 0.08,
                f"{closest.distance_m * 1000:.0f} mm",
                color="red",
                fontsize=10,
                fontweight="bold",
                ha="center",
            )
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        xs = [p.base_m[0] for p in placements]
        ys = [p.base_m[1] for p in placements]
        mid_x, mid_y = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
        span = max(max(xs) - min(xs), max(ys) - min(ys), 0.5) / 2 + 0.5
        top = 1.2
        ax.set_xlim(mid_x - span, mid_x + span)
        ax.set_ylim(mid_y - span, mid_y + span)
        ax.set_zlim(0.0, top)
        ax.set_box_aspect((2 * span, 2 * span, top))  # metres look like metres
        fig.legend(
            handles=handles,
            loc="upper right",
            bbox_to_anchor=(0.98, 0.86),
            fontsize=9,
            framealpha=0.9,
        )
        if title:
            ax.set_title(title, fontsize=11)
        try:
            fig.savefig(path)
        except OSError as exc:
            raise ConfigError(f"--snapshot {str(path)!r}: cannot write: {exc}") from exc
    finally:
        plt.close(fig)
    return closest
