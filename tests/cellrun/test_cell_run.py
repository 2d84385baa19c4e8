"""``spp cell`` end to end: real processes, ptys and Zenoh on loopback (the slowest tests).

Each test runs a cell as an operator would: separate ``spp sim-controller``
and ``spp service`` processes under ``spp cell``. One secured three-robot run
of one job each, with a JSON Lines trace, a snapshot and a recording
(``--record FILE.mcap``), serves the tests that read what it left: its
``--json`` document, its trace, and its recording read back by the mcap
library (the recording's trace rows are the trace's ticks, its joint states
one per robot and tick, whatever number of states the runner took, and every
message validates against its channel's schema, the vendored Foxglove ones
for the scene).
"""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader

from spp_service.cellrun.layout import free_tcp_ports
from spp_service.cellrun.process import CellProcess, alive, run_folder
from spp_service.console.replay import TracePlayer
from spp_service.recording import schemas as sc
from spp_service.recording.reader import read_trace_any
from spp_service.sim.trace import read_trace

pytestmark = pytest.mark.timeout(240)

CONTRACT_KEYS = ("seed", "wall_s", "jobs", "overlaps", "min_clearance_m", "tick_compute_us")
ROBOTS = ("r1", "r2", "r3")


def _assert_no_leftovers(family: dict[int, str], folder: Path | None) -> None:
    left = {pid: cmd for pid, cmd in family.items() if alive(pid)}
    assert not left, f"processes left behind: {left}"
    assert folder is not None and not folder.exists(), f"run folder {folder} left behind"


@dataclass(frozen=True)
class SmallRun:
    """What the module's run left: exit status, ``--json`` document, files, its processes."""

    status: int
    doc: dict[str, Any]
    stderr: list[str]
    family: dict[int, str]
    folder: Path | None
    trace: Path
    snapshot: Path
    recording: Path


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> SmallRun:
    """``spp cell --jobs 1`` (secured, the default) with a trace, a snapshot, a recording."""
    folder = tmp_path_factory.mktemp("small-run")
    trace, png, mcap = folder / "run.jsonl", folder / "closest.png", folder / "run.mcap"
    tls = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
    with CellProcess(
        ["--jobs", "1", "--json", "--seed", "3", "--name", "e2e1", "--listen", tls,
         "--trace", str(trace), "--snapshot", str(png), "--record", str(mcap)]
    ) as cell:  # fmt: skip
        cell.wait_ready()
        family = cell.children()
        status, out = cell.finish(200)
        return SmallRun(
            status, json.loads(out), cell.stderr_lines[-20:], family, run_folder(family),
            trace, png, mcap,
        )  # fmt: skip


def test_small_run_completes_with_contract_keys(small_run: SmallRun) -> None:
    family, doc = small_run.family, small_run.doc
    assert sum("sim-controller" in c for c in family.values()) == 3
    assert sum(" service --config " in c for c in family.values()) == 3
    assert small_run.status == 0, (doc, small_run.stderr)
    for key in CONTRACT_KEYS:
        assert key in doc
    assert doc["seed"] == 3 and doc["jobs"]["done"] == 3 and doc["jobs"]["failed"] == 0
    assert doc["overlaps"] == 0
    assert doc["min_clearance_m"] is not None and doc["min_clearance_m"] > 0
    assert (
        doc["tick_compute_us"]["p50"] > 0
        and doc["tick_compute_us"]["p99"] >= doc["tick_compute_us"]["p50"]
    )
    assert doc["wall_s"] > 0
    # The trace is the §10 format with every robot on every line.
    t = read_trace(small_run.trace)
    assert [r.id for r in t.header.robots] == ["r1", "r2", "r3"]
    assert t.q.shape[0] > 10 and t.q.shape[1:] == (3, 5)
    # the recording of the secured run holds the same trace rows
    assert doc["recording"] == str(small_run.recording)
    assert read_trace_any(small_run.recording).q.shape == t.q.shape
    assert small_run.snapshot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _assert_no_leftovers(family, small_run.folder)


def _validator(made: dict[int, Any], key: int, schema: bytes) -> Any:
    """A JSON Schema validator of ``schema`` (kept in ``made`` under ``key``), the schema
    checked once: what ``jsonschema.validate`` does on every call."""
    if key not in made:
        document = json.loads(schema)
        kind = jsonschema.validators.validator_for(document)
        kind.check_schema(document)
        made[key] = kind(document)
    return made[key]


def test_cell_record_writes_every_channel_of_the_run(small_run: SmallRun) -> None:
    doc, trace, recording = small_run.doc, small_run.trace, small_run.recording
    assert small_run.status == 0, (doc, small_run.stderr)
    assert doc["recording"] == str(recording)
    assert doc["trace_audit"] is not None and doc["trace_audit"]["overlaps"] == 0

    topics: Counter[str] = Counter()
    schemas: Counter[str] = Counter()
    rows: list[dict[str, object]] = []
    scene = sc.foxglove_schema("SceneUpdate").schema
    validators: dict[int, Any] = {}
    with open(recording, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            data = json.loads(message.data)
            _validator(validators, schema.id, schema.data).validate(data)
            topics[channel.topic] += 1
            schemas[schema.name] += 1
            if schema.name == "foxglove.SceneUpdate":
                _validator(validators, -1, json.dumps(scene).encode()).validate(
                    data
                )  # the vendored one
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


def test_ctrl_c_stops_every_child(start_cell: Callable[..., CellProcess], endpoint: str) -> None:
    """SIGINT, as a terminal's Ctrl-C sends it (SIGTERM: the cell of the Zenoh contract test)."""
    signum = signal.SIGINT
    cell = start_cell(
        "--jobs", "0", "--duration", "120", "--name", f"e2e{signum}", "--listen", endpoint,
        "--insecure", "--robots", "1",
    )  # fmt: skip
    cell.wait_ready()
    family = cell.children()
    # every kind of child: the robot's emulated controller and its service
    assert len([c for c in family.values() if "sim-controller" in c]) == 1
    assert len([c for c in family.values() if " service --config " in c]) == 1
    folder = run_folder(family)
    assert folder is not None and (folder / "r1" / "tty").is_symlink()
    cell.signal(signum)
    status, _ = cell.finish(60)
    assert status == 128 + signum
    _assert_no_leftovers(family, folder)


def test_children_follow_a_killed_runner(
    start_cell: Callable[..., CellProcess], endpoint: str
) -> None:
    """Even SIGKILL of ``spp cell`` (no clean-up possible) leaves no process and no link."""
    cell = start_cell(
        "--jobs", "0", "--duration", "120", "--name", "e2ek", "--listen", endpoint,
        "--insecure", "--robots", "1",
    )  # fmt: skip
    cell.wait_ready()
    family = cell.children()
    folder = run_folder(family)
    assert folder is not None
    cell.signal(signal.SIGKILL)
    cell.proc.wait()
    # The children get SIGTERM from the kernel (PR_SET_PDEATHSIG) and stop in order.
    deadline = time.monotonic() + 180  # a hang guard: they stop in seconds, unloaded
    while any(alive(pid) for pid in family) and time.monotonic() < deadline:
        time.sleep(0.1)  # nothing to wait on: the children are no longer ours
    left = {pid: cmd for pid, cmd in family.items() if alive(pid)}
    assert not left, f"processes left behind: {left}"
    assert not list(folder.glob("*/tty"))
    shutil.rmtree(folder)  # the logs a killed runner could not remove
