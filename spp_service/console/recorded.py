"""An MCAP recording (docs/recording.md) read for the replay: motion, timeline, table names.

Needs the ``record`` extra (the ``mcap`` package), imported only when an
MCAP file is replayed. The motion is the recording's trace
(:func:`spp_service.recording.reader.read_trace_mcap`); the rest is read in
one more pass over the file and put on the replay's time axis (seconds from
the first tick line, :mod:`.replay`).
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path
from typing import Any

from spp_service.console.replay import Timeline
from spp_service.errors import ConfigError
from spp_service.recording import schemas as sc
from spp_service.recording.reader import RecordedMessage, Scan, read_trace_mcap, scan
from spp_service.sim.trace import Trace

_LEAVES = ("mode", "job", "strategy", "clearance")


class _Clock:
    """Log times (ns) to replay seconds: tick ``k`` is at ``k * tick_s``, a message
    between two tick lines is placed after the earlier one by its log-time offset."""

    def __init__(self, row_ns: list[int], tick_s: float) -> None:
        self.rows = row_ns
        self.tick_s = tick_s
        self.end_s = max(len(row_ns) - 1, 0) * tick_s

    def t_s(self, log_ns: int) -> float:
        k = bisect.bisect_right(self.rows, log_ns) - 1
        if k < 0:
            return 0.0
        offset = min((log_ns - self.rows[k]) / 1e9, self.tick_s)
        return round(min(k * self.tick_s + offset, self.end_s), 3)


def _row_times(messages: list[RecordedMessage], n_ticks: int, tick_s: float) -> list[int]:
    """Log time (ns) of each tick line: ``/spp/trace``'s, else the first joint state of
    each ``seq`` from the first tick at which every robot had published."""
    rows = [m.log_time_ns for m in messages if m.topic == sc.TRACE_TOPIC]
    if len(rows) == n_ticks:
        return rows
    first_seq: dict[str, int] = {}
    at_seq: dict[int, int] = {}
    for m in messages:
        if m.schema == sc.JOINT_STATE.name:
            seq = int(m.data["seq"])
            robot = str(m.data["robot"])
            first_seq[robot] = min(first_seq.get(robot, seq), seq)
            at_seq[seq] = min(at_seq.get(seq, m.log_time_ns), m.log_time_ns)
    start = max(first_seq.values(), default=0)
    out: list[int] = []
    for k in range(n_ticks):
        t = at_seq.get(start + k)
        if t is None or (out and t < out[-1]):
            t = out[-1] + round(tick_s * 1e9) if out else 0
        out.append(t)
    return out


def load_recording(path: Path) -> tuple[Trace, Timeline, list[str]]:
    """The trace, the timeline and the table names of the recording at ``path``.

    Raises ConfigError as :func:`~spp_service.recording.reader.read_trace_mcap`
    does (not a recording, no header, rows out of sequence).
    """
    trace = read_trace_mcap(path)
    ids = trace.header.robot_ids
    wanted = {sc.TRACE_TOPIC, sc.EVENTS_TOPIC, sc.LIVELINESS_TOPIC}
    for rid in ids:
        wanted.add(sc.joint_states_topic(rid))
        wanted.update(sc.robot_topic(rid, leaf) for leaf in _LEAVES)
    result = Scan()
    # joint states only for their log times: keep those small
    messages = [
        m if m.schema != sc.JOINT_STATE.name else _stamp_only(m) for m in scan(path, result, wanted)
    ]
    clock = _Clock(_row_times(messages, trace.q.shape[0], trace.header.tick_s), trace.header.tick_s)
    timeline = Timeline()
    by_topic = {sc.robot_topic(rid, leaf): (rid, leaf) for rid in ids for leaf in _LEAVES}
    for m in messages:
        d = m.data
        where = by_topic.get(m.topic)
        if where is not None:
            rid, leaf = where
            t = clock.t_s(m.log_time_ns)
            if leaf == "mode":
                timeline.series(rid, "mode").add(t, d.get("mode"))
            elif leaf == "job":
                timeline.series(rid, "job").add(t, (d.get("job"), d.get("problem")))
            elif leaf == "strategy":
                timeline.series(rid, "strategy").add(t, (d.get("strategy"), d.get("problem")))
            else:
                timeline.series(rid, "clearance").add(t, (d.get("seq"), d.get("clearance_m")))
        elif m.topic == sc.EVENTS_TOPIC:
            timeline.events.append(
                {
                    "t_s": clock.t_s(m.log_time_ns),
                    "robot": d.get("robot"),
                    "event": d.get("event"),
                    "job_id": d.get("job_id"),
                    "detail": d.get("detail"),
                }
            )
        elif m.topic == sc.LIVELINESS_TOPIC and d.get("alive") is False:
            timeline.events.append(
                {
                    "t_s": clock.t_s(m.log_time_ns),
                    "robot": d.get("robot"),
                    "event": "down",
                    "job_id": None,
                    "detail": "liveliness lost",
                }
            )
    timeline.sort()
    return trace, timeline, _tables(result.metadata, len(trace.header.boxes), path)


def _stamp_only(m: RecordedMessage) -> RecordedMessage:
    return RecordedMessage(
        m.topic,
        m.schema,
        m.log_time_ns,
        m.publish_time_ns,
        {"seq": m.data.get("seq"), "robot": m.data.get("robot")},
    )


def _tables(meta: dict[str, dict[str, str]], boxes: int, path: Path) -> list[str]:
    """The tables' names from the metadata (empty when absent or not one per box)."""
    entry = meta.get(sc.TABLES_METADATA)
    if entry is None or "json" not in entry:
        return []
    try:
        names: Any = json.loads(entry["json"])
    except json.JSONDecodeError as exc:
        raise ConfigError(f"recording {str(path)!r}: the table names are not JSON") from exc
    if not isinstance(names, list) or len(names) != boxes:
        return []
    return [str(n) for n in names]
