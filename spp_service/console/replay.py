"""A recorded run played back for the page, with a time slider, its events and its
closest approach.

Two kinds of file (told by their first bytes): a JSON Lines trace
(docs/design.md §10), which holds every robot's commanded configuration once
per tick and nothing else, and an MCAP recording (docs/recording.md), which
also holds each robot's mode, job, problem, strategy and clearance, the
events, and the tables' names. Between two tick lines the motion is linear in
joints (as the trace format says), so the player interpolates at whatever
time the slider or the clock asks for. One play position is shared by every
page open on this console; it starts paused at the beginning (t = 0).

Times on the page are seconds from the first tick line. A recording's
messages are placed on that axis by their log time against the tick lines'
own log times (``/spp/trace``; without it, the first joint state of each
tick's ``seq``); anything logged before the first tick line is at 0.

The closest approach is the smallest robot-robot surface distance over the
tick lines (the planner's capsules, :mod:`.closest`), with the two surface
points that realise it: the page marks it on the timeline and in 3-D.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spp_service.console.closest import Approach, ArmPose, closest_approach
from spp_service.console.live import ActionError
from spp_service.console.scene import Scene
from spp_service.errors import ConfigError
from spp_service.sim.trace import Trace, read_trace

#: Playback speeds the page may ask for (times real time).
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: Events listed on the page at most (the first ones; the count says how many more).
MAX_EVENTS = 2000
#: Job outcomes of each robot kept in a frame (the latest first).
HISTORY = 20


@dataclass
class Series:
    """Values over replay time: ``times`` (s, non-decreasing) and the value from each on."""

    times: list[float] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)

    def add(self, t_s: float, value: Any) -> None:
        self.times.append(t_s)
        self.values.append(value)

    def sort(self) -> None:
        order = sorted(range(len(self.times)), key=lambda i: self.times[i])  # stable
        self.times = [self.times[i] for i in order]
        self.values = [self.values[i] for i in order]

    def at(self, t_s: float, lead_s: float = 0.0) -> Any:
        """The last value at or before ``t_s``; before the first, the first when it comes
        within ``lead_s`` (a state lags its tick line), else None."""
        i = bisect.bisect_right(self.times, t_s)
        if i:
            return self.values[i - 1]
        return self.values[0] if self.times and self.times[0] <= t_s + lead_s else None


@dataclass
class Timeline:
    """What a recording says besides the motion, on the replay's time axis (s).

    ``robots[id][kind]`` with kind ``mode`` (str), ``job`` ((job, problem)),
    ``strategy`` ((strategy, problem)), ``clearance`` ((seq, metres or None));
    ``events``: dicts ``{"t_s", "robot", "event", "job_id", "detail"}`` in
    time order.
    """

    robots: dict[str, dict[str, Series]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)

    def series(self, robot: str, kind: str) -> Series:
        return self.robots.setdefault(robot, {}).setdefault(kind, Series())

    def sort(self) -> None:
        for kinds in self.robots.values():
            for series in kinds.values():
                series.sort()
        self.events.sort(key=lambda e: float(e["t_s"]))


def _arm_poses(scene: Scene) -> list[ArmPose]:
    return [ArmPose(a.id, a.params, a.base_m, a.yaw_rad) for a in scene.arms]


class TracePlayer:
    """Plays ``trace`` at a chosen speed; :meth:`control` takes play, pause, seek and speed.

    ``timeline`` (a recording's modes, jobs, strategies, clearances and
    events; None for a bare trace) and ``table_names`` (the header's boxes in
    order; empty: unnamed) come from an MCAP recording (:meth:`load`). The
    player starts paused at t = 0. Raises ConfigError when the trace has no
    tick line.
    """

    mode = "replay"
    read_only = True  # a recording takes no jobs and has no e-stop

    def __init__(
        self,
        trace: Trace,
        name: str,
        timeline: Timeline | None = None,
        table_names: Sequence[str] = (),
    ) -> None:
        if trace.q.shape[0] == 0:
            raise ConfigError(f"trace {name!r} has a header but no tick line")
        self.trace = trace
        self.scene = Scene.from_trace(trace.header, name, table_names)
        self.tick_s = trace.header.tick_s
        self.duration_s = float((trace.q.shape[0] - 1) * self.tick_s)
        self.timeline = timeline
        self.speed = 1.0
        self._t0 = 0.0  # play position (s into the trace) at loop time _anchor
        self._anchor: float | None = None  # loop time playing started; None = paused
        ids = trace.header.robot_ids
        self.closest: Approach | None = closest_approach(
            _arm_poses(self.scene), {rid: trace.q[:, i] for i, rid in enumerate(ids)}
        )

    @staticmethod
    def load(path: Path) -> TracePlayer:
        """Read a JSON Lines trace or an MCAP recording (told by the first bytes).

        ConfigError naming the file (and the line) when it is neither, or an
        MCAP file when the ``record`` extra (the ``mcap`` package) is missing.
        """
        try:
            with open(path, "rb") as f:
                magic = f.read(8)
        except OSError as exc:
            raise ConfigError(f"cannot read {str(path)!r}: {exc}") from exc
        if magic != b"\x89MCAP0\r\n":
            return TracePlayer(read_trace(path), path.name)
        try:
            from spp_service.console.recorded import load_recording
        except ImportError as exc:  # the mcap package is the record extra's
            raise ConfigError(
                f"{str(path)!r} is an MCAP recording: replaying it needs the extra 'record' ({exc})"
            ) from exc
        trace, timeline, tables = load_recording(path)
        return TracePlayer(trace, path.name, timeline, tables)

    async def start(self) -> None:
        """Nothing to start: the replay waits, paused at t = 0, for the page's play."""

    async def close(self) -> None:
        """Nothing to release."""

    @property
    def playing(self) -> bool:
        return self._anchor is not None

    def position_s(self) -> float:
        """The play position in seconds into the trace; playing stops at the end."""
        if self._anchor is None:
            return self._t0
        t = self._t0 + (asyncio.get_running_loop().time() - self._anchor) * self.speed
        if t >= self.duration_s:
            self._t0, self._anchor = self.duration_s, None
            return self.duration_s
        return t

    def q_at(self, t_s: float) -> dict[str, list[float]]:
        """Every robot's configuration at ``t_s`` (radians), linear between tick lines."""
        q_all = self.trace.q
        n = q_all.shape[0]
        x = min(max(t_s / self.tick_s, 0.0), n - 1.0)
        k = min(math.floor(x), max(n - 2, 0))
        frac = x - k
        q = q_all[k] if n == 1 else (1.0 - frac) * q_all[k] + frac * q_all[k + 1]
        return {rid: np.asarray(q[i]).tolist() for i, rid in enumerate(self.trace.header.robot_ids)}

    def connection(self) -> tuple[bool, str | None]:
        return True, None

    def replay_info(self) -> dict[str, Any]:
        """What the page gets once, in its hello: the duration, the events (the first
        :data:`MAX_EVENTS`, with their count) and the closest approach (or None)."""
        events = self.timeline.events if self.timeline is not None else []
        c = self.closest
        closest = None
        if c is not None:
            closest = {
                "t_s": round(c.index * self.tick_s, 3),
                "a": c.a,
                "b": c.b,
                "distance_m": round(c.distance_m, 4),
                "points": [[round(v, 4) for v in c.point_a], [round(v, 4) for v in c.point_b]],
            }
        return {
            "duration_s": self.duration_s,
            "tick_s": self.tick_s,
            "recorded": self.timeline is not None,
            "events": events[:MAX_EVENTS],
            "events_total": len(events),
            "closest": closest,
        }

    def _robot_at(self, rid: str, t: float) -> dict[str, Any]:
        """A recorded robot's mode, job, strategy, clearance and outcomes at ``t``."""
        assert self.timeline is not None
        kinds = self.timeline.robots.get(rid, {})

        def at(kind: str) -> Any:
            series = kinds.get(kind)
            return None if series is None else series.at(t, self.tick_s)

        job = at("job") or (None, None)
        strategy = at("strategy") or (None, None)
        clearance = at("clearance")
        history = [
            e
            for e in self.timeline.events
            if e["robot"] == rid and e["t_s"] <= t and e["job_id"] is not None
        ][-HISTORY:]
        return {
            "mode": at("mode"),
            "job": job[0],
            "problem": job[1] if job[1] is not None else strategy[1],
            "strategy": strategy[0],
            "seq": None if clearance is None else clearance[0],
            "clearance": None if clearance is None else clearance[1],
            "history": [
                {"event": e["event"], "job_id": e["job_id"], "detail": e["detail"]}
                for e in reversed(history)
            ],
        }

    def frame(self) -> dict[str, Any]:
        """The page's frame at the play position (no jobs, no e-stop in a recording)."""
        t = self.position_s()
        q = self.q_at(t)
        caps = self.scene.capsules(q)
        distances = self.scene.robot_distances(q)
        nearest: dict[str, float] = {}
        for row in distances:
            for rid in (row["a"], row["b"]):
                nearest[rid] = min(nearest.get(rid, math.inf), row["distance_m"])
        robots: dict[str, Any] = {}
        for a in self.scene.arms:
            robot: dict[str, Any] = {"mode": "replay", "queue": [], "history": []}
            if self.timeline is not None:
                robot.update(self._robot_at(a.id, t))
            robot["capsules"] = caps.get(a.id)
            robot["robot_clearance"] = nearest.get(a.id)
            robots[a.id] = robot
        modes = [r["mode"] for r in robots.values()]
        return {
            "type": "frame",
            "stamp": time.time(),
            "connected": True,
            "note": None,
            "estop": "estopped" in modes,
            "robots": robots,
            "robot_distances": distances,
            "replay": {
                "t_s": round(t, 3),
                "duration_s": self.duration_s,
                "tick_s": self.tick_s,
                "playing": self.playing,
                "speed": self.speed,
            },
        }

    async def control(self, command: dict[str, Any]) -> None:
        """``{"type": "play" | "pause"}``, ``{"type": "seek", "t_s": s}``, ``{"type": "speed",
        "value": x}`` with x one of :data:`SPEEDS`; ActionError on anything else."""
        kind = command.get("type")
        t = self.position_s()
        if kind == "play":
            self._t0 = 0.0 if t >= self.duration_s else t
            self._anchor = asyncio.get_running_loop().time()
        elif kind == "pause":
            self._t0, self._anchor = t, None
        elif kind == "seek":
            value = command.get("t_s")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ActionError(400, "bad_seek", f"t_s must be a number, got {value!r}")
            target = float(value)
            if not math.isfinite(target):
                raise ActionError(400, "bad_seek", f"t_s must be finite, got {value!r}")
            self._t0 = min(max(target, 0.0), self.duration_s)
            if self._anchor is not None:
                self._anchor = asyncio.get_running_loop().time()
        elif kind == "speed":
            value = command.get("value")
            if value not in SPEEDS:
                raise ActionError(400, "bad_speed", f"speed must be one of {SPEEDS}, got {value!r}")
            self._t0 = t
            if self._anchor is not None:
                self._anchor = asyncio.get_running_loop().time()
            self.speed = float(value)
        else:
            raise ActionError(400, "bad_control", f"unknown replay control {kind!r}")

    async def dispatch(self, robot: str, pick: str, place: str) -> dict[str, Any]:
        raise ActionError(400, "replay", "a replayed trace takes no jobs")

    async def estop(self, engage: bool, reason: str) -> dict[str, Any]:
        raise ActionError(400, "replay", "a replayed trace has no e-stop")
