"""The channels of a recording: topics, schema names and JSON schemas (docs/recording.md).

Every channel is JSON-encoded (MCAP message encoding ``json``) with a JSON
Schema (schema encoding ``jsonschema``), so that the ``mcap`` library reads a
recording without any decoder and Foxglove shows every field. Three channels
use Foxglove's own schemas, vendored unchanged in ``spp_service/recording/foxglove_schemas/``
(MIT, see its ``__init__``): ``foxglove.SceneUpdate`` (the capsules and the
tables), ``foxglove.FrameTransforms`` (the link frames) and ``foxglove.Log``.
The others are spp's own, defined here; the joint states are shaped like ROS's
``sensor_msgs/JointState`` (``header``, ``name``, ``position``, ``velocity``,
``effort``) with the commanded configuration beside the measured one.

Topics (``<robot>`` a robot id)::

    /spp/<robot>/joint_states   spp.JointState   every state (live); per runner tick (a cell run)
    /spp/<robot>/mode           spp.Mode         on a change of mode
    /spp/<robot>/job            spp.Job          on a change of job or problem
    /spp/<robot>/strategy       spp.Strategy     on a change of strategy or problem
    /spp/<robot>/clearance      spp.Clearance    with every joint state
    /spp/<robot>/serial         spp.SerialUse    when a tick's serial use is known
    /spp/events                 spp.Event        every job or robot event
    /spp/faults                 spp.Fault        faults: events of a fault kind, mode faulted
    /spp/liveliness             spp.Liveliness   a robot's token appeared or went away
    /spp/trace                  spp.TraceRow     one trace line (docs/design.md §10) per tick
    /scene                      foxglove.SceneUpdate
    /tf                         foxglove.FrameTransforms
    /log                        foxglove.Log

A recording of ``spp reproduce`` has one ``/rows/<n>/trace`` channel
(``spp.TraceRow``) per row of the table instead of ``/spp/trace``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

#: MCAP profile of a recording: none of the ROS profiles apply.
PROFILE = ""
#: Message and schema encodings of every channel.
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
#: MCAP metadata record holding the trace header (docs/design.md §10) of the cell.
HEADER_METADATA = "spp.trace_header"
#: MCAP metadata record naming the cell's tables (``{"tables": JSON list}``).
TABLES_METADATA = "spp.tables"
#: MCAP metadata record of a recording of several rows (``spp reproduce --record``).
ROWS_METADATA = "spp.rows"

JOINT_NAMES = ("waist", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
"""The five joints of a Scorbot-ER IX, in the order of ``q`` (docs/design.md §2)."""


def joint_states_topic(robot: str) -> str:
    return f"/spp/{robot}/joint_states"


def robot_topic(robot: str, leaf: str) -> str:
    return f"/spp/{robot}/{leaf}"


def row_topic(index: int) -> str:
    return f"/rows/{index}/trace"


TRACE_TOPIC = "/spp/trace"
EVENTS_TOPIC = "/spp/events"
FAULTS_TOPIC = "/spp/faults"
LIVELINESS_TOPIC = "/spp/liveliness"
SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"


@dataclass(frozen=True)
class ChannelSchema:
    """A schema as a recording stores it: its name and its JSON Schema."""

    name: str
    schema: dict[str, Any]

    @property
    def data(self) -> bytes:
        return json.dumps(self.schema, separators=(",", ":")).encode()


@cache
def foxglove_schema(name: str) -> ChannelSchema:
    """One of the vendored Foxglove schemas: ``SceneUpdate``, ``FrameTransforms`` or ``Log``.

    Raises FileNotFoundError for another name.
    """
    text = (resources.files("spp_service.recording.foxglove_schemas") / f"{name}.json").read_text(
        encoding="utf-8"
    )
    return ChannelSchema(name=f"foxglove.{name}", schema=json.loads(text))


_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nanosec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nanosec"],
}
_JOINTS = {"type": "array", "items": {"type": "number"}, "minItems": 5, "maxItems": 5}
_NAME = {"type": "string", "minLength": 1, "maxLength": 64}
_OPT_STR = {"type": ["string", "null"]}


def _own(name: str, description: str, props: dict[str, Any], required: list[str]) -> ChannelSchema:
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "description": description,
        "type": "object",
        "properties": props,
        "required": required,
    }
    return ChannelSchema(name=name, schema=schema)


_STAMPED = {"stamp": {"type": "number", "description": "Unix time, s"}, "robot": _NAME}

JOINT_STATE = _own(
    "spp.JointState",
    "One robot's joints at one tick, shaped like sensor_msgs/JointState: position is the "
    "measured q, position_cmd the commanded next q (rad); velocity and effort are empty.",
    {
        "header": {
            "type": "object",
            "properties": {"stamp": _TIME, "frame_id": {"type": "string"}},
            "required": ["stamp", "frame_id"],
        },
        "name": {"type": "array", "items": {"type": "string"}, "minItems": 5, "maxItems": 5},
        "position": _JOINTS,
        "velocity": {"type": "array", "items": {"type": "number"}},
        "effort": {"type": "array", "items": {"type": "number"}},
        "position_cmd": _JOINTS,
        "seq": {"type": "integer", "minimum": 0, "description": "the state's tick number"},
        "robot": _NAME,
    },
    ["header", "name", "position", "velocity", "effort", "position_cmd", "seq", "robot"],
)
MODE = _own(
    "spp.Mode",
    "A robot's mode, written when it changes.",
    {
        **_STAMPED,
        "seq": {"type": "integer"},
        "mode": {"enum": ["idle", "moving", "holding", "faulted", "estopped"]},
    },
    ["stamp", "robot", "seq", "mode"],
)
JOB = _own(
    "spp.Job",
    "A robot's active job and motion problem, written when either changes.",
    {
        **_STAMPED,
        "seq": {"type": "integer"},
        "job": _OPT_STR,
        "problem": {"enum": ["p1", "p2", "p3", None]},
    },
    ["stamp", "robot", "seq", "job", "problem"],
)
STRATEGY = _own(
    "spp.Strategy",
    "The strategy a robot chose for its problem, written when it changes.",
    {
        **_STAMPED,
        "seq": {"type": "integer"},
        "problem": {"enum": ["p1", "p2", "p3", None]},
        "strategy": _OPT_STR,
    },
    ["stamp", "robot", "seq", "problem", "strategy"],
)
CLEARANCE = _own(
    "spp.Clearance",
    "A robot's own smallest capsule clearance, m (null: nothing in range).",
    {**_STAMPED, "seq": {"type": "integer"}, "clearance_m": {"type": ["number", "null"]}},
    ["stamp", "robot", "seq", "clearance_m"],
)
SERIAL_USE = _own(
    "spp.SerialUse",
    "What one tick used of the RS-232 line: bytes both ways, seconds, and the share of "
    "the tick period.",
    {
        **_STAMPED,
        "bytes": {"type": "integer", "minimum": 0},
        "line_s": {"type": "number", "minimum": 0},
        "line_share": {"type": "number", "minimum": 0},
    },
    ["stamp", "robot", "bytes", "line_s", "line_share"],
)
EVENT = _own(
    "spp.Event",
    "A job or robot event as the robot put it (docs/design.md §8).",
    {**_STAMPED, "job_id": _OPT_STR, "event": {"type": "string"}, "detail": _OPT_STR},
    ["stamp", "robot", "job_id", "event", "detail"],
)
FAULT = _own(
    "spp.Fault",
    "A fault: an event of a fault kind, or a robot entering mode faulted.",
    {**_STAMPED, "kind": {"type": "string"}, "detail": _OPT_STR},
    ["stamp", "robot", "kind", "detail"],
)
LIVELINESS = _own(
    "spp.Liveliness",
    "A robot's liveliness token appeared (alive) or went away.",
    {**_STAMPED, "alive": {"type": "boolean"}},
    ["stamp", "robot", "alive"],
)
TRACE_ROW = _own(
    "spp.TraceRow",
    "One line of a trace (docs/design.md §10): tick k and every robot's commanded q, rad.",
    {
        "k": {"type": "integer", "minimum": 0},
        "q": {"type": "object", "additionalProperties": _JOINTS},
    },
    ["k", "q"],
)

OWN_SCHEMAS = (
    JOINT_STATE,
    MODE,
    JOB,
    STRATEGY,
    CLEARANCE,
    SERIAL_USE,
    EVENT,
    FAULT,
    LIVELINESS,
    TRACE_ROW,
)
