"""``spp cell --record FILE.mcap``: the run's recording, read back by the mcap library.

One real (insecure) cell run of three robots, one job each, with both a JSON
Lines trace and a recording; the recording's trace rows are the trace's
ticks, its joint states one per robot and tick (ticks x robots, whatever
number of states the runner took), and every message
validates against its channel's schema (the vendored Foxglove ones for the
scene).
"""

from __future__ import annotations

import asyncio
import json
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from spp_service.cellrun.process import CellProcess
from spp_service.console.replay import TracePlayer
from spp_service.recording import schemas as sc
from spp_service.recording.reader import read_trace_any
from spp_service.sim.trace import read_trace

pytestmark = pytest.mark.timeout(240)

ROBOTS = ("r1", "r2", "r3")


def test_cell_record_writes_every_channel_of_the_run(
    start_cell: Callable[..., CellProcess], endpoint: str, tmp_path: Path
) -> None:
    trace, recording = tmp_path / "run.jsonl", tmp_path / "run.mcap"
    cell = start_cell(
        "--insecure", "--jobs", "1", "--json", "--seed", "5", "--name", "rec1",
        "--listen", endpoint, "--trace", str(trace), "--record", str(recording),
    )  # fmt: skip
    status, out = cell.finish(200)
    doc = json.loads(out)
    assert status == 0, (doc, cell.stderr_lines[-20:])
    assert doc["recording"] == str(recording)
    assert doc["trace_audit"] is not None and doc["trace_audit"]["overlaps"] == 0

    topics: Counter[str] = Counter()
    schemas: Counter[str] = Counter()
    rows: list[dict[str, object]] = []
    scene = sc.foxglove_schema("SceneUpdate").schema
    with open(recording, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            data = json.loads(message.data)
            jsonschema.validate(data, json.loads(schema.data))
            topics[channel.topic] += 1
            schemas[schema.name] += 1
            if schema.name == "foxglove.SceneUpdate":
                jsonschema.validate(data, scene)  # the vendored schema itself
            if channel.topic == sc.TRACE_TOPIC:
                rows.append(data)
    assert schemas["foxglove.SceneUpdate"] >= 1
    assert schemas["foxglove.FrameTransforms"] >= 1

    # the trace rows are the trace's ticks, every robot in each
    ticks = read_trace(trace).q.shape[0]
    assert ticks > 10
    assert topics[sc.TRACE_TOPIC] == ticks
    assert [row["k"] for row in rows] == list(range(ticks))
    assert sum(len(row["q"]) for row in rows) == ticks * len(ROBOTS)  # type: ignore[arg-type]
    assert read_trace_any(recording).q.shape == (ticks, len(ROBOTS), 5)
    # one joint state per robot and tick: ticks x robots in all
    assert sum(topics[sc.joint_states_topic(r)] for r in ROBOTS) == ticks * len(ROBOTS)
    for robot in ROBOTS:
        assert doc["states"][robot]["states"] > 0
        assert topics[sc.joint_states_topic(robot)] == ticks
        assert topics[sc.robot_topic(robot, "clearance")] == ticks
        assert topics[sc.robot_topic(robot, "mode")] >= 2  # idle, moving, ...
        assert topics[sc.robot_topic(robot, "serial")] >= 1  # from the status polls
    assert topics[sc.EVENTS_TOPIC] >= 3 * len(ROBOTS)  # accepted, started, done each
    assert topics[sc.LIVELINESS_TOPIC] >= len(ROBOTS)  # each token appeared

    # the console's replay of it: paused at 0 with every robot's mode; each robot on its
    # job halfway between the job's start and end; the tables named; a closest approach
    player = TracePlayer.load(recording)
    first = player.frame()
    assert first["replay"]["t_s"] == 0.0 and not first["replay"]["playing"]
    assert all(first["robots"][r]["mode"] is not None for r in ROBOTS), first["robots"]
    info = player.replay_info()
    assert info["recorded"] and info["closest"] is not None
    assert [t["name"] for t in player.scene.to_json()["tables"]] == ["L1", "L2", "L3", "C"]
    for robot in ROBOTS:
        mine = [e for e in info["events"] if e["robot"] == robot]
        started = next(e for e in mine if e["event"] == "started")
        done = next(e for e in mine if e["event"] == "done" and e["job_id"] == started["job_id"])
        asyncio.run(player.control({"type": "seek", "t_s": (started["t_s"] + done["t_s"]) / 2}))
        shown = player.frame()["robots"][robot]
        assert (shown["mode"], shown["job"]) == ("moving", started["job_id"]), shown
        assert shown["seq"] is not None
