"""The recorder: a cell's states, events and ticks as the channels of a recording.

:class:`Recorder` is fed with what a cell says (states, events, liveliness,
serial use, trace rows) and writes each as JSON messages on the channels of
:mod:`spp_service.recording.schemas` to one or more sinks
(:mod:`spp_service.recording.sinks`). It opens nothing and reads no clock:
every call carries its time (Unix seconds), and the caller owns the sinks'
lifetime only through :meth:`Recorder.close`. Single-threaded: call it from
one thread (the event loop), never from a Zenoh callback.

Every ``flush_every_s`` of message time the sinks are flushed (an MCAP chunk
ends there), and every ``scene_every_s`` the scene is written again, so that
a viewer that seeks into the middle of a recording still draws the cell.

Bounded: it keeps the last mode, job and strategy of each robot and one
channel id per topic; at most ``max_robots`` robots get channels (states of
further robots are counted in :attr:`Recorder.dropped` and dropped).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spp_service.recording import schemas as sc
from spp_service.recording.scene import CellScene, foxglove_time, frame_transforms, scene_update
from spp_service.recording.sinks import Sink
from spp_service.wire import messages as msg

#: Events that are faults (also written on ``/spp/faults``).
FAULT_EVENTS = frozenset(
    {
        msg.EventKind.FAULT,
        msg.EventKind.STRATEGY_FAULT,
        msg.EventKind.PEER_IMPLAUSIBLE,
        msg.EventKind.CERTIFICATE_BREACH,
    }
)

# foxglove.Log levels
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR = 1, 2, 3, 4
_EVENT_LEVEL = {
    msg.EventKind.FAILED: LOG_WARNING,
    msg.EventKind.STRATEGY_FAULT: LOG_WARNING,
    msg.EventKind.PEER_IMPLAUSIBLE: LOG_WARNING,
    msg.EventKind.CERTIFICATE_BREACH: LOG_WARNING,
    msg.EventKind.ESTOP: LOG_ERROR,
    msg.EventKind.FAULT: LOG_ERROR,
}


def _ns(t_s: float) -> int:
    return max(round(t_s * 1e9), 0)


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


class Recorder:
    """Write a cell's messages to ``sinks``; see the module docstring.

    ``scene`` gives the geometry for ``/scene`` and ``/tf`` (None: neither is
    written). ``flush_every_s`` and ``scene_every_s`` are seconds of message
    time (> 0). The trace header and the table names go into the recording's
    metadata when a scene is given.
    """

    def __init__(
        self,
        sinks: Sequence[Sink],
        scene: CellScene | None = None,
        *,
        flush_every_s: float = 2.0,
        scene_every_s: float = 10.0,
        max_robots: int = 64,
    ) -> None:
        if not (flush_every_s > 0 and scene_every_s > 0):
            raise ValueError("flush_every_s and scene_every_s must be positive")
        self._sinks = list(sinks)
        self._scene = scene
        self._flush_every_s = flush_every_s
        self._scene_every_s = scene_every_s
        self._max_robots = max_robots
        self._channels: dict[str, list[int]] = {}
        self._robots: set[str] = set()
        self._last: dict[str, dict[str, Any]] = {}
        self._next_flush_s: float | None = None
        self._next_scene_s: float | None = None
        self._closed = False
        self.dropped = 0
        self.states = 0
        if scene is not None:
            self.add_metadata(sc.HEADER_METADATA, {"json": json.dumps(scene.header.to_json())})
            self.add_metadata(sc.TABLES_METADATA, {"json": json.dumps(list(scene.table_names))})
        self.flush()  # the metadata is on disk before any message

    # --- plumbing ---------------------------------------------------------------------

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        for sink in self._sinks:
            sink.add_metadata(name, data)

    def _write(
        self,
        topic: str,
        schema: sc.ChannelSchema,
        t_s: float,
        body: Any,
        pub_s: float | None = None,
    ) -> None:
        ids = self._channels.get(topic)
        if ids is None:
            ids = [sink.add_channel(topic, schema) for sink in self._sinks]
            self._channels[topic] = ids
        data = _dumps(body)
        log_ns = _ns(t_s)
        pub_ns = _ns(pub_s) if pub_s is not None else log_ns
        for sink, channel in zip(self._sinks, ids, strict=True):
            sink.write(channel, log_ns, pub_ns, data)
        self._after_write(t_s)

    def _after_write(self, t_s: float) -> None:
        if self._next_scene_s is None or t_s >= self._next_scene_s:
            self._next_scene_s = t_s + self._scene_every_s
            if self._scene is not None:
                self._write(
                    sc.SCENE_TOPIC,
                    sc.foxglove_schema("SceneUpdate"),
                    t_s,
                    scene_update(self._scene, t_s),
                )
        if self._next_flush_s is None:
            self._next_flush_s = t_s + self._flush_every_s
        elif t_s >= self._next_flush_s:
            self._next_flush_s = t_s + self._flush_every_s
            self.flush()

    def _robot_ok(self, robot: str) -> bool:
        if robot in self._robots:
            return True
        if len(self._robots) >= self._max_robots:
            self.dropped += 1
            return False
        self._robots.add(robot)
        return True

    def flush(self) -> None:
        """Flush every sink (an MCAP chunk ends)."""
        for sink in self._sinks:
            sink.flush()

    # --- what a cell says ------------------------------------------------------------------

    def write_joints(
        self,
        robot: str,
        seq: int,
        q: Sequence[float] | NDArray[np.float64],
        q_cmd: Sequence[float] | NDArray[np.float64],
        stamp_s: float,
        t_s: float | None = None,
    ) -> None:
        """One robot's joints at tick ``seq``: ``joint_states`` and its link frames on ``/tf``.

        ``q`` measured, ``q_cmd`` commanded (5 rad each); ``stamp_s`` the
        publish time, ``t_s`` the log time (default ``stamp_s``), Unix s.
        """
        if self._closed or not self._robot_ok(robot):
            return
        t = stamp_s if t_s is None else t_s
        self.states += 1
        self._write(
            sc.joint_states_topic(robot),
            sc.JOINT_STATE,
            t,
            {
                "header": {"stamp": _ros_time(stamp_s), "frame_id": robot},
                "name": list(sc.JOINT_NAMES),
                "position": [float(v) for v in q],
                "velocity": [],
                "effort": [],
                "position_cmd": [float(v) for v in q_cmd],
                "seq": int(seq),
                "robot": robot,
            },
            stamp_s,
        )
        if self._scene is not None and self._scene.knows(robot):
            self._write(
                sc.TF_TOPIC,
                sc.foxglove_schema("FrameTransforms"),
                t,
                frame_transforms(self._scene, robot, q, stamp_s),
                stamp_s,
            )

    def write_state(self, state: msg.RobotState, received_s: float | None = None) -> None:
        """One robot state: joint states, clearance, link frames; mode, job, strategy on change.

        ``received_s`` (Unix s) is the log time; default the state's stamp,
        which is always the publish time.
        """
        if self._closed or not self._robot_ok(state.robot):
            return
        t = state.stamp if received_s is None else received_s
        self.write_joints(state.robot, state.seq, state.q, state.q_cmd, state.stamp, t)
        self.write_clearance(state, t)
        self.write_changes(state, t)

    def write_clearance(self, state: msg.RobotState, t_s: float | None = None) -> None:
        """The state's clearance on ``/spp/<robot>/clearance`` (log time ``t_s``, default
        the stamp)."""
        if self._closed or not self._robot_ok(state.robot):
            return
        t = state.stamp if t_s is None else t_s
        r = state.robot
        self._write(
            sc.robot_topic(r, "clearance"),
            sc.CLEARANCE,
            t,
            {
                "stamp": state.stamp,
                "robot": r,
                "seq": state.seq,
                "clearance_m": _finite_or_none(state.clearance),
            },
            state.stamp,
        )

    def write_changes(self, state: msg.RobotState, t_s: float | None = None) -> None:
        """Mode, job and strategy of the state, each only when it differs from the last
        one written for the robot (a mode ``faulted`` also on ``/spp/faults``)."""
        if self._closed or not self._robot_ok(state.robot):
            return
        t = state.stamp if t_s is None else t_s
        r = state.robot
        base = {"stamp": state.stamp, "robot": r, "seq": state.seq}
        last = self._last.setdefault(r, {})
        mode = state.mode.value
        problem = state.problem.value if state.problem is not None else None
        if last.get("mode", "") != mode:
            self._write(sc.robot_topic(r, "mode"), sc.MODE, t, {**base, "mode": mode}, state.stamp)
            if mode == msg.Mode.FAULTED.value:
                self._write(
                    sc.FAULTS_TOPIC,
                    sc.FAULT,
                    t,
                    {"stamp": state.stamp, "robot": r, "kind": "mode_faulted", "detail": None},
                    state.stamp,
                )
            last["mode"] = mode
        if last.get("job", "") != (state.job, problem):
            self._write(
                sc.robot_topic(r, "job"),
                sc.JOB,
                t,
                {**base, "job": state.job, "problem": problem},
                state.stamp,
            )
            last["job"] = (state.job, problem)
        if last.get("strategy", "") != (problem, state.strategy):
            self._write(
                sc.robot_topic(r, "strategy"),
                sc.STRATEGY,
                t,
                {**base, "problem": problem, "strategy": state.strategy},
                state.stamp,
            )
            last["strategy"] = (problem, state.strategy)

    def write_event(self, event: msg.JobEvent, received_s: float | None = None) -> None:
        """One job or robot event: ``/spp/events``, ``/log``, and ``/spp/faults`` for a fault."""
        if self._closed or not self._robot_ok(event.robot):
            return
        t = event.stamp if received_s is None else received_s
        body = {
            "stamp": event.stamp,
            "robot": event.robot,
            "job_id": event.job_id,
            "event": event.event.value,
            "detail": event.detail,
        }
        self._write(sc.EVENTS_TOPIC, sc.EVENT, t, body, event.stamp)
        if event.event in FAULT_EVENTS:
            self._write(
                sc.FAULTS_TOPIC,
                sc.FAULT,
                t,
                {
                    "stamp": event.stamp,
                    "robot": event.robot,
                    "kind": event.event.value,
                    "detail": event.detail,
                },
                event.stamp,
            )
        text = f"{event.event.value}" + (f" {event.job_id}" if event.job_id else "")
        text += f": {event.detail}" if event.detail else ""
        self.write_log(_EVENT_LEVEL.get(event.event, LOG_INFO), text, event.robot, t)

    def write_alive(self, robot: str, alive: bool, t_s: float) -> None:
        """A robot's liveliness token appeared (``alive``) or went away."""
        if self._closed or not self._robot_ok(robot):
            return
        self._write(
            sc.LIVELINESS_TOPIC, sc.LIVELINESS, t_s, {"stamp": t_s, "robot": robot, "alive": alive}
        )
        self.write_log(
            LOG_INFO if alive else LOG_WARNING, "alive" if alive else "liveliness lost", robot, t_s
        )

    def write_serial(
        self, robot: str, t_s: float, nbytes: int, line_s: float, period_s: float
    ) -> None:
        """What one tick of ``robot`` used of its serial line: bytes, seconds, period share."""
        if self._closed or not self._robot_ok(robot):
            return
        share = line_s / period_s if period_s > 0 else 0.0
        self._write(
            sc.robot_topic(robot, "serial"),
            sc.SERIAL_USE,
            t_s,
            {
                "stamp": t_s,
                "robot": robot,
                "bytes": int(nbytes),
                "line_s": float(line_s),
                "line_share": share,
            },
        )

    def write_trace_row(
        self,
        k: int,
        q: Mapping[str, Sequence[float] | NDArray[np.float64]],
        t_s: float,
        topic: str = sc.TRACE_TOPIC,
    ) -> None:
        """One trace line (docs/design.md §10): tick ``k`` and every robot's commanded q."""
        if self._closed:
            return
        body = {"k": int(k), "q": {r: [float(v) for v in qs] for r, qs in q.items()}}
        self._write(topic, sc.TRACE_ROW, t_s, body)

    def write_log(self, level: int, message: str, name: str, t_s: float) -> None:
        """A ``foxglove.Log`` line (levels 1 debug … 5 fatal)."""
        if self._closed:
            return
        self._write(
            sc.LOG_TOPIC,
            sc.foxglove_schema("Log"),
            t_s,
            {
                "timestamp": foxglove_time(t_s),
                "level": level,
                "message": message,
                "name": name,
                "file": "",
                "line": 0,
            },
        )

    def close(self) -> None:
        """Close every sink (idempotent); the first error is raised once all are closed."""
        if self._closed:
            return
        self._closed = True
        errors: list[BaseException] = []
        for sink in self._sinks:
            try:
                sink.close()
            except Exception as exc:  # close them all, then raise
                errors.append(exc)
        if errors:
            raise errors[0]

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _ros_time(t_s: float) -> dict[str, int]:
    t = foxglove_time(t_s)
    return {"sec": t["sec"], "nanosec": t["nsec"]}
