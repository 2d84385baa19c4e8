"""Recordings: written by the recorder, read back by the mcap library and by our reader."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.recording import schemas as sc
from spp_service.recording.convert import convert_trace, open_cell_recording, record_rows
from spp_service.recording.reader import Scan, read_trace_any, scan
from spp_service.recording.recorder import Recorder
from spp_service.recording.scene import CellScene, frame_transforms, scene_update
from spp_service.recording.sinks import McapSink
from spp_service.sim.simulation import trace_header
from spp_service.sim.trace import read_trace, write_trace
from spp_service.wire import messages as msg

ROBOTS = ("r1", "r2", "r3")
TICK = 0.2
T0 = 1_800_000_000.0


def _state(robot: str, k: int, rng: np.random.Generator) -> msg.RobotState:
    q = tuple(float(x) for x in rng.uniform(-0.5, 0.5, 5))
    q_cmd = tuple(float(x) for x in rng.uniform(-0.5, 0.5, 5))
    moving = (k // 7) % 2 == 1
    return msg.RobotState(
        robot=robot,
        seq=1000 + k,
        stamp=T0 + k * TICK,
        q=q,
        q_cmd=q_cmd,
        mode=msg.Mode.MOVING if moving else msg.Mode.IDLE,
        job=f"{robot}-job{k // 14}" if moving else None,
        problem=msg.Problem.P2 if moving else None,
        strategy="fold" if moving else None,
        clearance=0.3 if k % 3 else None,
    )


def _record_cell(path: Path, ticks: int) -> list[dict[str, msg.RobotState]]:
    """A run of ``ticks`` ticks of three robots, with events, liveliness and serial use."""
    rng = np.random.default_rng(3)
    cell = load_cell("paper-1.1")
    states: list[dict[str, msg.RobotState]] = []
    with open_cell_recording(path, cell, ROBOTS, TICK) as rec:
        for r in ROBOTS:
            rec.write_alive(r, True, T0 - 1.0)
        for k in range(ticks):
            row = {r: _state(r, k, rng) for r in ROBOTS}
            states.append(row)
            for r in ROBOTS:
                rec.write_state(row[r], row[r].stamp + 0.001)
            rec.write_trace_row(k, {r: row[r].q_cmd for r in ROBOTS}, T0 + k * TICK)
            if k % 10 == 0:
                rec.write_serial("r1", T0 + k * TICK, 42, 0.03, TICK)
        rec.write_event(
            msg.JobEvent(robot="r2", job_id="r2-job0", event=msg.EventKind.DONE, stamp=T0 + 1),
        )
        rec.write_event(
            msg.JobEvent(
                robot="r3", job_id=None, event=msg.EventKind.FAULT, stamp=T0 + 2, detail="impact"
            ),
        )
        rec.write_alive("r3", False, T0 + 3)
    return states


def test_a_recording_reads_back_with_the_mcap_library_channel_by_channel(tmp_path: Path) -> None:
    ticks = 60
    path = tmp_path / "run.mcap"
    _record_cell(path, ticks)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) >= 1
        topics = {c.topic: cid for cid, c in summary.channels.items()}
        counts = Counter(ch.topic for _s, ch, _m in reader.iter_messages())
    expected = {
        sc.SCENE_TOPIC,
        sc.TF_TOPIC,
        sc.LOG_TOPIC,
        sc.EVENTS_TOPIC,
        sc.FAULTS_TOPIC,
        sc.LIVELINESS_TOPIC,
        sc.TRACE_TOPIC,
        "/spp/r1/serial",
    }
    for r in ROBOTS:
        expected |= {sc.joint_states_topic(r)}
        expected |= {sc.robot_topic(r, leaf) for leaf in ("mode", "job", "strategy", "clearance")}
    assert expected <= set(topics), expected - set(topics)
    state_channels = [sc.joint_states_topic(r) for r in ROBOTS]
    assert sum(counts[t] for t in state_channels) == ticks * len(ROBOTS)
    for t in state_channels:
        assert counts[t] == ticks
        assert summary.statistics.channel_message_counts[topics[t]] == ticks
    assert counts[sc.TF_TOPIC] == ticks * len(ROBOTS)
    assert counts[sc.TRACE_TOPIC] == ticks
    # modes change every 7 ticks: written on change only
    assert counts["/spp/r1/mode"] == len(range(0, ticks, 7))
    assert counts[sc.FAULTS_TOPIC] == 1
    assert sum(counts.values()) == summary.statistics.message_count


def test_every_message_validates_against_its_schema(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _record_cell(path, 30)
    with open(path, "rb") as f:
        reader = make_reader(f)
        seen: Counter[str] = Counter()
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen[schema.name] += 1
    assert seen["foxglove.SceneUpdate"] >= 1
    assert seen["foxglove.FrameTransforms"] == 90
    assert seen["foxglove.Log"] >= 1


def test_the_scene_holds_the_tables_by_name_and_four_links_per_robot() -> None:
    cell = load_cell("paper-1.1")
    scene = CellScene.from_cell(cell, ROBOTS, TICK)
    update = scene_update(scene, T0)
    schema = sc.foxglove_schema("SceneUpdate").schema
    jsonschema.validate(update, schema)
    ids = [e["id"] for e in update["entities"]]
    for t in cell.tables:
        assert f"table/{t.name}" in ids
        entity = update["entities"][ids.index(f"table/{t.name}")]
        assert entity["texts"][0]["text"] == t.name
        assert entity["cubes"][0]["size"]["z"] == pytest.approx(t.size_m[2])
    links = [e for e in update["entities"] if e["frame_id"].startswith("r2/link")]
    assert len(links) == 4 and all(e["frame_locked"] for e in links)
    broken = json.loads(json.dumps(update))
    broken["entities"][0]["cubes"][0]["size"] = {"x": 1.0}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, schema)


def test_the_link_frames_put_each_capsule_where_the_kinematics_does() -> None:
    scene = CellScene.from_cell(load_cell("paper-1.1"), ROBOTS, TICK)
    q = np.array([0.3, 0.4, -0.7, 0.2, 0.1])
    tf = frame_transforms(scene, "r1", q, T0)
    starts, ends = scene.link_segments("r1", q)
    update = scene_update(scene, T0)
    for link, t in enumerate(tf["transforms"]):
        origin = np.array([t["translation"][a] for a in "xyz"])
        rot = t["rotation"]
        x, y, z, w = rot["x"], rot["y"], rot["z"], rot["w"]
        # the frame's +z axis, rotated into the world
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        entity = next(e for e in update["entities"] if e["frame_id"] == f"r1/link{link}")
        length = entity["cylinders"][0]["size"]["z"]
        np.testing.assert_allclose(origin, starts[link], atol=1e-12)
        np.testing.assert_allclose(origin + length * axis, ends[link], atol=1e-9)


def test_the_recorder_builds_its_scene_without_the_compiled_planner() -> None:
    # the header comes from sim/trace.py, which needs the cell model only
    code = (
        "import sys; from spp_service.recording.scene import CellScene; "
        "from spp_service.sim.trace import header_of_cell; "
        "sys.exit('numba' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_a_trace_converts_to_mcap_and_reads_back_bit_identical(tmp_path: Path) -> None:
    header = trace_header(load_cell("paper-1.1"), ROBOTS, TICK)
    q = np.random.default_rng(5).uniform(-1, 1, (37, 3, 5))
    src, dst = tmp_path / "run.jsonl", tmp_path / "run.mcap"
    write_trace(src, header, q)
    assert convert_trace(src, dst) == 37
    back = read_trace_any(dst)
    plain = read_trace(src)
    assert back.header == plain.header
    assert np.array_equal(back.q, plain.q)
    assert read_trace_any(src).q.tobytes() == plain.q.tobytes()
    counts = Counter(m.topic for m in scan(dst))
    assert counts[sc.joint_states_topic("r2")] == 37


def test_the_trace_of_a_live_recording_comes_from_the_joint_states(tmp_path: Path) -> None:
    """Without /spp/trace the ticks are the states' seq; a missed state holds the last q_cmd."""
    path = tmp_path / "live.mcap"
    cell = load_cell("paper-1.1")
    rng = np.random.default_rng(9)
    sent: dict[tuple[str, int], tuple[float, ...]] = {}
    with Recorder([McapSink(path)], CellScene.from_cell(cell, ROBOTS, TICK)) as rec:
        for k in range(20):
            for r in ROBOTS:
                if (r == "r2" and k in (5, 6)) or (r == "r3" and k < 2):
                    continue  # dropped on the way, or not up yet
                s = _state(r, k, rng)
                sent[(r, k)] = s.q_cmd
                rec.write_state(s)
    trace = read_trace_any(path)
    assert trace.header.robot_ids == ROBOTS
    assert trace.q.shape == (18, 3, 5)  # from k=2 (every robot up) to k=19
    assert np.array_equal(trace.q[0, 2], sent[("r3", 2)])
    assert np.array_equal(trace.q[3, 1], sent[("r2", 4)])  # k = 5 held
    assert np.array_equal(trace.q[4, 1], sent[("r2", 4)])  # k = 6 held
    assert np.array_equal(trace.q[5, 1], sent[("r2", 7)])


def test_the_rows_of_a_table_go_one_channel_each(tmp_path: Path) -> None:
    cell = load_cell("paper-1.1")
    rng = np.random.default_rng(2)
    rows = [
        ("go-up vs go-up", trace_header(cell, ("r1", "r2"), TICK), rng.uniform(-1, 1, (12, 2, 5))),
        ("fold x 3", trace_header(cell, ROBOTS, TICK), rng.uniform(-1, 1, (8, 3, 5))),
    ]
    path = tmp_path / "table.mcap"
    record_rows(path, rows)
    with open(path, "rb") as f:
        counts = Counter(ch.topic for _s, ch, _m in make_reader(f).iter_messages())
    assert counts == {sc.row_topic(0): 12, sc.row_topic(1): 8}
    for i, (_name, header, q) in enumerate(rows):
        trace = read_trace_any(path, row=i)
        assert trace.header == header
        assert np.array_equal(trace.q, q)
    with pytest.raises(ConfigError, match="no row 2"):
        read_trace_any(path, row=2)


def test_a_file_cut_short_reads_up_to_its_last_whole_chunk(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _record_cell(path, 200)
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    assert len(chunks) >= 3
    cut = chunks[2].chunk_start_offset + chunks[2].chunk_length // 2  # inside the third chunk
    short = tmp_path / "short.mcap"
    short.write_bytes(data[:cut])
    result = Scan()
    got: list[Any] = [m for m in scan(short, result) if m.topic == sc.TRACE_TOPIC]
    assert result.truncated
    assert [m.data["k"] for m in got] == list(range(len(got)))
    assert 0 < len(got) < 200
    trace = read_trace_any(short)
    assert len(trace.q) == len(got)


def test_not_an_mcap_file_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 3)
    result = Scan()
    assert list(scan(bad, result)) == [] and result.truncated
    with pytest.raises(ConfigError, match="no trace header"):
        read_trace_any(bad)
    other = tmp_path / "y.bin"
    other.write_bytes(b"hello")
    with pytest.raises(ConfigError):
        list(scan(other))


def test_a_cut_short_file_is_repaired_into_a_whole_one(tmp_path: Path) -> None:
    from spp_service.recording.repair import repair

    path = tmp_path / "run.mcap"
    _record_cell(path, 120)
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    short = tmp_path / "short.mcap"
    short.write_bytes(data[: chunks[3].chunk_start_offset + 10])
    fixed = tmp_path / "fixed.mcap"
    result = repair(short, fixed)
    assert result.truncated and result.messages > 0
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == result.messages
        assert sum(1 for _ in reader.iter_messages()) == result.messages
    assert np.array_equal(read_trace_any(fixed).q, read_trace_any(short).q)
    whole = repair(path, tmp_path / "again.mcap")
    assert not whole.truncated
    with open(path, "rb") as f:
        assert whole.messages == make_reader(f).get_summary().statistics.message_count  # type: ignore[union-attr]


def test_the_recorders_memory_does_not_grow_with_the_recording(tmp_path: Path) -> None:
    """Minutes 2 to 10 of an idle three-robot cell: no per-message object is kept.

    What may grow is one chunk index per chunk (a chunk every 2 s: 240 of
    them here, a few objects each); 7200 states kept would be far more.
    """
    import gc

    rng = np.random.default_rng(4)
    cell = load_cell("paper-1.1")
    per_min = int(60 / TICK)
    states = [[_state(r, k, rng) for r in ROBOTS] for k in range(per_min)]
    with open_cell_recording(tmp_path / "long.mcap", cell, ROBOTS, TICK) as rec:
        for k in range(10 * per_min):
            if k == 2 * per_min:
                gc.collect()
                at_two = len(gc.get_objects())
            for s in states[k % per_min]:
                rec.write_state(s.model_copy(update={"seq": 1000 + k, "stamp": T0 + k * TICK}))
        gc.collect()
        at_ten = len(gc.get_objects())
    assert at_ten - at_two < 2000, (at_two, at_ten)


def test_the_cell_runners_hooks_make_a_recording_the_audit_reads(tmp_path: Path) -> None:
    from spp_service.recording.cell import CellRecording

    rng = np.random.default_rng(8)
    path = tmp_path / "cell.mcap"
    rows = []
    tick = msg.TickStats(
        period_s=TICK,
        ticks=10,
        overruns=0,
        compute_us_last=1.0,
        compute_us_p50=1.0,
        compute_us_p99=1.0,
        compute_us_max=1.0,
        serial_bytes_last=30,
        serial_s_last=0.04,
    )
    with CellRecording(path, load_cell("paper-1.1"), ROBOTS, TICK) as rec:
        for r in ROBOTS:
            rec.on_alive(r, True, T0)
        for k in range(15):
            states = {r: _state(r, k, rng) for r in ROBOTS}
            for s in states.values():
                rec.on_state(s, s.stamp)
            rec.on_status("r2", tick, T0 + k * TICK)
            commanded = {r: s.q_cmd for r, s in states.items()}
            rows.append([commanded[r] for r in ROBOTS])
            assert rec.on_tick(commanded, T0 + k * TICK) == k
        rec.on_event(msg.JobEvent(robot="r1", job_id="j", event=msg.EventKind.STARTED, stamp=T0))
    trace = read_trace_any(path)
    assert np.array_equal(trace.q, np.array(rows))
    serial = [m.data for m in scan(path) if m.topic == "/spp/r2/serial"]
    assert len(serial) == 15 and serial[0]["line_share"] == pytest.approx(0.2)


def test_the_cell_recording_holds_one_joint_state_per_robot_and_tick(tmp_path: Path) -> None:
    """States delivered unevenly (two in one tick, none in another, a robot late to start)
    still give exactly ticks x robots joint states, sampled at each tick from the latest."""
    from spp_service.recording.cell import CellRecording

    rng = np.random.default_rng(9)
    path = tmp_path / "cell.mcap"
    ticks, taken = 40, Counter[str]()
    sampled: dict[str, list[int]] = {r: [] for r in ROBOTS}
    latest: dict[str, msg.RobotState] = {}
    with CellRecording(path, load_cell("paper-1.1"), ROBOTS, TICK) as rec:
        for k in range(ticks):
            for r in ROBOTS:
                # r1 twice on even ticks, r2 never on multiples of 3, r3 from tick 5 on
                repeats = {"r1": 2 if k % 2 == 0 else 1, "r2": 0 if k % 3 == 0 else 1}
                for n in range(repeats.get(r, 1 if k >= 5 else 0)):
                    s = _state(r, 2 * k + n, rng)
                    rec.on_state(s, s.stamp)
                    latest[r] = s
                    taken[r] += 1
            commanded = {r: latest[r].q_cmd if r in latest else (0.0,) * 5 for r in ROBOTS}
            for r in ROBOTS:
                sampled[r].append(latest[r].seq if r in latest else 0)
            rec.on_tick(commanded, T0 + k * TICK)
        assert rec.ticks == ticks
    counts: Counter[str] = Counter()
    seqs: dict[str, list[int]] = {r: [] for r in ROBOTS}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        by_id = {c.id: c.topic for c in summary.channels.values()}
        for cid, n in summary.statistics.channel_message_counts.items():
            counts[by_id[cid]] = n
    for m in scan(path, topics={sc.joint_states_topic(r) for r in ROBOTS}):
        seqs[m.data["robot"]].append(m.data["seq"])
    assert sum(counts[sc.joint_states_topic(r)] for r in ROBOTS) == ticks * len(ROBOTS)
    for r in ROBOTS:
        assert counts[sc.joint_states_topic(r)] == ticks
        assert seqs[r] == sampled[r]  # the latest state at each tick, in order
    assert taken["r1"] > ticks > taken["r2"]  # the states taken differ from the ticks
    assert counts[sc.TF_TOPIC] == ticks * len(ROBOTS)
    assert counts[sc.TRACE_TOPIC] == ticks
