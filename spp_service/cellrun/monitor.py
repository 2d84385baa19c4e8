"""The cell monitor: pairwise capsule clearance and tick timing from published states.

An independent safety and timing observer of the live cell. It reads only
what the services publish (docs/design.md §8 states) and the cell geometry, and
computes with the planning core's own FK and capsule distance
(:func:`spp_service.model.robot.capsules`,
:func:`spp_service.model.geometry.capsule_clearance`), never the services'
opinion of their clearance.

On every state it receives, the clearance between that robot and every other
robot that can reach its workspace (its neighbours, when the runner gives them)
is evaluated at their latest measured configurations ``q``. The
smallest value seen (and the configurations of all robots at that moment, for
the snapshot) is kept; an *overlap* is an episode in which a pair's clearance
is negative (counted once per episode, not per sample; the samples are
counted too). Timing: per robot, the spacing of consecutive state stamps
(``seq`` rising by one) against the tick period gives the tick jitter; the
receive time minus the stamp gives the peer-state latency (publish -> this
receiver on the same host clock). A repeated or decreasing ``seq`` breaks the
contract and is counted.

Pure and single-threaded: the runner calls :meth:`CellMonitor.on_state` on its
event loop (Zenoh callbacks hand states over with
:class:`~spp_service.handover.LoopHandOver`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from spp_service.model.geometry import Capsules, capsule_clearance
from spp_service.model.robot import RobotParams, capsules
from spp_service.wire.messages import RobotState


@dataclass(frozen=True)
class Placement:
    """Where a robot stands: base origin (x, y, z) in metres and yaw in radians."""

    robot: str
    base_m: tuple[float, float, float]
    yaw_rad: float


def percentiles(values: Sequence[float], qs: Sequence[float] = (50.0, 99.0)) -> list[float | None]:
    """Percentiles of ``values`` (linear interpolation); None for an empty sample."""
    if not values:
        return [None for _ in qs]
    arr = np.asarray(values, dtype=np.float64)
    return [float(np.percentile(arr, q)) for q in qs]


@dataclass
class _RobotTrack:
    last: RobotState | None = None
    states: int = 0
    gaps: int = 0
    seq_errors: int = 0
    jitter_s: list[float] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)
    modes: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class MinClearance:
    """The closest approach of two robots: where, when, and every robot's q then."""

    clearance_m: float
    pair: tuple[str, str]
    stamp: float
    q: Mapping[str, tuple[float, ...]]


class CellMonitor:
    """Clearance, overlaps and timing of a running cell, fed state by state.

    ``params`` is the arm model shared by all robots, ``placements`` every
    robot's base; ``period_s`` the services' tick period (for the jitter).
    ``neighbours`` (robot -> peers, :func:`spp_service.planner.neighbours.neighbours`):
    the pairs to evaluate; a pair that is not neighbours can never come within the
    margin the relation was computed with, so it can neither overlap nor be the
    cell's closest pair once a neighbour pair is within that margin. A state then
    costs in proportion to its robot's neighbours, not to the cell's size. Default:
    every pair.
    """

    def __init__(
        self,
        params: RobotParams,
        placements: Sequence[Placement],
        period_s: float,
        neighbours: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        self._params = params
        self._placements = {p.robot: p for p in placements}
        robots = list(self._placements)
        self._peers: dict[str, tuple[str, ...]] = {
            r: tuple(
                o for o in robots if o != r and (neighbours is None or o in neighbours.get(r, ()))
            )
            for r in robots
        }
        self._radii = np.asarray(params.radii_m, dtype=np.float64)
        self._period_s = period_s
        self._tracks: dict[str, _RobotTrack] = {p.robot: _RobotTrack() for p in placements}
        self._capsules: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        self._pair_clearance: dict[tuple[str, str], float] = {}
        self._overlapping: set[tuple[str, str]] = set()
        self.overlaps = 0
        self.overlap_samples = 0
        self.evaluations = 0
        self.minimum: MinClearance | None = None
        self.unknown_robots: set[str] = set()

    @property
    def robots(self) -> list[str]:
        return sorted(self._placements)

    def latest(self, robot: str) -> RobotState | None:
        """The latest state received from ``robot`` (None before the first)."""
        return self._tracks[robot].last

    def have_all(self) -> bool:
        """True once every robot has published at least one state."""
        return all(t.last is not None for t in self._tracks.values())

    def on_state(self, state: RobotState, received_s: float) -> None:
        """Take one published state (``received_s``: Unix time it arrived)."""
        track = self._tracks.get(state.robot)
        if track is None:
            self.unknown_robots.add(state.robot)
            return
        prev = track.last
        if prev is not None:
            if state.seq <= prev.seq:
                # A restarted service starts its seq again; anything else is a
                # contract breach. Either way the older state is not newer.
                if state.stamp <= prev.stamp:
                    track.seq_errors += 1
                    return
            elif state.seq == prev.seq + 1:
                track.jitter_s.append(abs((state.stamp - prev.stamp) - self._period_s))
            else:
                track.gaps += state.seq - prev.seq - 1
        track.last = state
        track.states += 1
        track.latency_s.append(received_s - state.stamp)
        track.modes[state.mode.value] = track.modes.get(state.mode.value, 0) + 1
        place = self._placements[state.robot]
        self._capsules[state.robot] = capsules(
            self._params, np.asarray(place.base_m), place.yaw_rad, np.asarray(state.q)
        )
        for other in self._peers[state.robot]:
            if other in self._capsules:
                self._evaluate(state.robot, other, state.stamp)

    def _evaluate(self, a: str, b: str, stamp: float) -> None:
        sa, ea = self._capsules[a]
        sb, eb = self._capsules[b]
        obstacles = Capsules(starts=sb, ends=eb, radii=self._radii)
        d = float(capsule_clearance(sa, ea, self._radii, obstacles))
        pair = (min(a, b), max(a, b))
        self.evaluations += 1
        self._pair_clearance[pair] = d
        if d < 0.0:
            self.overlap_samples += 1
            if pair not in self._overlapping:
                self._overlapping.add(pair)
                self.overlaps += 1
        else:
            self._overlapping.discard(pair)
        if self.minimum is None or d < self.minimum.clearance_m:
            q = {r: t.last.q for r, t in self._tracks.items() if t.last is not None}
            self.minimum = MinClearance(clearance_m=d, pair=pair, stamp=stamp, q=q)

    def pair_clearance(self) -> dict[tuple[str, str], float]:
        """The latest clearance of every evaluated pair, metres."""
        return dict(self._pair_clearance)

    def commanded(self) -> dict[str, tuple[float, ...]] | None:
        """Every robot's latest ``q_cmd`` (for a trace line); None until all have published."""
        if not self.have_all():
            return None
        return {r: t.last.q_cmd for r, t in self._tracks.items() if t.last is not None}

    # --- results -------------------------------------------------------------------

    def jitter_ms(self) -> dict[str, float | None]:
        """Tick jitter over all robots: |stamp spacing - period|, ms (p50, p99, max)."""
        values = [j for t in self._tracks.values() for j in t.jitter_s]
        p50, p99 = percentiles(values)
        return {
            "p50": None if p50 is None else p50 * 1e3,
            "p99": None if p99 is None else p99 * 1e3,
            "max": max(values) * 1e3 if values else None,
            "samples": len(values),
        }

    def latency_ms(self) -> dict[str, float | None]:
        """Peer-state latency, stamp to receipt here, ms (p50, p99, max)."""
        values = [x for t in self._tracks.values() for x in t.latency_s]
        p50, p99 = percentiles(values)
        return {
            "p50": None if p50 is None else p50 * 1e3,
            "p99": None if p99 is None else p99 * 1e3,
            "max": max(values) * 1e3 if values else None,
            "samples": len(values),
        }

    def per_robot(self) -> dict[str, dict[str, object]]:
        """States received, seq gaps and errors, and the mode histogram per robot."""
        return {
            r: {
                "states": t.states,
                "seq_gaps": t.gaps,
                "seq_errors": t.seq_errors,
                "modes": dict(sorted(t.modes.items())),
            }
            for r, t in sorted(self._tracks.items())
        }

    def min_clearance_m(self) -> float | None:
        """The smallest pairwise clearance seen, metres (None before two robots published)."""
        if self.minimum is None or not math.isfinite(self.minimum.clearance_m):
            return None
        return self.minimum.clearance_m
