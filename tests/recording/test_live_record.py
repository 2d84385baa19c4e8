"""``spp record`` as a real process against a Zenoh peer that publishes like a cell.

The peer in the test puts robot states on ``spp/lab/robots/<r>/state`` and
holds liveliness tokens, as services do (docs/design.md §8); the recorder
joins it over loopback TCP. Killed with SIGKILL its file reads up to the last
chunk; stopped with SIGTERM or SIGINT it closes the file with its summary.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from spp_service.recording import schemas as sc
from spp_service.recording.reader import Scan, read_trace_any, scan
from spp_service.wire import messages as msg
from spp_service.wire.zenoh_config import session_config

ROBOTS = ("r1", "r2", "r3")
ROOT = Path(__file__).resolve().parents[2]


def _peer_conf(endpoint: str) -> zenoh.Config:
    return session_config("peer", listen=[endpoint])


class FakeCell:
    """A Zenoh peer (``conf``) that publishes the states of ``robots`` and holds their tokens."""

    def __init__(self, conf: zenoh.Config, robots: tuple[str, ...] = ROBOTS) -> None:
        self.session = zenoh.open(conf)
        self.tokens = [
            self.session.liveliness().declare_token(msg.alive_key("lab", r)) for r in robots
        ]
        self.seq = 1000

    def tick(self) -> None:
        for r in ROBOTS:
            self._put_state(r)
        self.seq += 1

    def tick_one(self, robot: str) -> None:
        self._put_state(robot)
        self.seq += 1

    def _put_state(self, robot: str) -> None:
        i = ROBOTS.index(robot)
        state = msg.RobotState(
            robot=robot,
            seq=self.seq,
            stamp=time.time(),
            q=(0.01 * i, 0.1, -0.2, 0.0, 0.0),
            q_cmd=(0.01 * i, 0.1, -0.2, 0.0, 0.0),
            mode=msg.Mode.IDLE,
        )
        self.session.put(
            msg.state_key("lab", robot), msg.encode(state), encoding=zenoh.Encoding(msg.ENCODING)
        )

    def event(self) -> None:
        event = msg.JobEvent(
            robot="r2", job_id="r2-1", event=msg.EventKind.DONE, stamp=time.time(), detail=None
        )
        self.session.put(
            msg.events_key("lab", "r2"), msg.encode(event), encoding=zenoh.Encoding(msg.ENCODING)
        )

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def cell(endpoint: str) -> Iterator[FakeCell]:
    fake = FakeCell(_peer_conf(endpoint))
    yield fake
    fake.close()


def _start_recorder(
    endpoint: str, out: Path, *extra: str, said: list[str] | None = None
) -> subprocess.Popen[str]:
    """``spp record`` on ``endpoint``, once it says it records; its stderr lines go to ``said``."""
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'drivers'}"}
    argv = [sys.executable, "-m", "spp_service.cli.main", "record", "--cell", "lab"]
    argv += ["--connect", endpoint, "--json", *extra, str(out)]
    proc = subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert proc.stderr is not None
    for line in proc.stderr:  # the pytest timeout ends a recorder that never says so
        if said is not None:
            said.append(line)
        if "recording to" in line:
            return proc
    proc.wait()
    raise AssertionError(f"spp record ended with status {proc.returncode} before recording")


def _states_on_disk(path: Path) -> int:
    return sum(1 for m in scan(path, Scan()) if m.schema == sc.JOINT_STATE.name)


def _publish_until(cell: FakeCell, out: Path, states: int) -> int:
    """Publish ticks until the file holds at least ``states`` joint states (flushed chunks)."""
    n = 0
    while True:
        for _ in range(20):
            cell.tick()
            time.sleep(0.005)  # paces the publisher; nothing is timed by it
        cell.event()
        n = _states_on_disk(out)
        if n >= states:
            return n


def test_a_recorder_killed_mid_run_leaves_a_file_read_up_to_its_last_chunk(
    cell: FakeCell, endpoint: str, tmp_path: Path
) -> None:
    out = tmp_path / "run.mcap"
    proc = _start_recorder(endpoint, out)
    try:
        seen = _publish_until(cell, out, 300)
        _publish_until(cell, out, seen + 30)  # a second flushed chunk at least
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    result = Scan()
    by_robot: dict[str, list[int]] = {r: [] for r in ROBOTS}
    topics: set[str] = set()
    for m in scan(out, result):
        topics.add(m.topic)
        if m.schema == sc.JOINT_STATE.name:
            by_robot[m.data["robot"]].append(m.data["seq"])
    assert result.truncated  # no summary, no footer: the writer never closed it
    assert sum(len(s) for s in by_robot.values()) >= seen + 30
    for seqs in by_robot.values():
        assert seqs == sorted(set(seqs))  # in order, none twice
    assert {sc.SCENE_TOPIC, sc.TF_TOPIC, sc.LIVELINESS_TOPIC, sc.EVENTS_TOPIC} <= topics
    trace = read_trace_any(out)
    assert trace.header.robot_ids == ROBOTS and len(trace.q) > 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_a_recorder_stopped_by_a_signal_closes_a_whole_file(
    cell: FakeCell, endpoint: str, tmp_path: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "run.mcap"
    proc = _start_recorder(endpoint, out)
    try:
        _publish_until(cell, out, 150)
    finally:
        proc.send_signal(sig)
        stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["stopped_by"] == sig.name
    assert summary["dropped"] == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary()
        assert stats is not None and stats.statistics is not None
        topics = {c.topic: cid for cid, c in stats.channels.items()}
        counts = stats.statistics.channel_message_counts
        states = sum(counts[topics[sc.joint_states_topic(r)]] for r in ROBOTS)
        read = sum(1 for _ in reader.iter_messages(topics=[sc.joint_states_topic("r1")]))
    assert states == summary["states"] >= 150
    assert read == counts[topics[sc.joint_states_topic("r1")]]
    result = Scan()
    assert sum(1 for _ in scan(out, result)) == stats.statistics.message_count
    assert not result.truncated


def test_record_serve_streams_the_channels_to_a_foxglove_client(
    cell: FakeCell, endpoint: str, tmp_path: Path
) -> None:
    pytest.importorskip("foxglove")
    from websockets.sync.client import connect

    said: list[str] = []
    out = tmp_path / "run.mcap"
    proc = _start_recorder(endpoint, out, "--serve", "0", said=said)
    try:
        url = next(line.split(" at ", 1)[1].strip() for line in said if "foxglove at" in line)
        assert url.startswith("ws://127.0.0.1:") and not url.endswith(":0")
        _publish_until(cell, out, 30)  # the channels exist once states were recorded
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=60) as ws:
            info = json.loads(ws.recv(timeout=60))
            assert info["op"] == "serverInfo"
            channels: dict[str, dict[str, object]] = {}
            while sc.joint_states_topic("r3") not in channels or sc.SCENE_TOPIC not in channels:
                message = json.loads(ws.recv(timeout=60))
                if message["op"] == "advertise":
                    channels.update({c["topic"]: c for c in message["channels"]})
            joint = channels[sc.joint_states_topic("r1")]
            assert joint["encoding"] == "json" and joint["schemaEncoding"] == "jsonschema"
            assert joint["schemaName"] == "spp.JointState"
            assert channels[sc.SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
            ws.send(
                json.dumps(
                    {"op": "subscribe", "subscriptions": [{"id": 5, "channelId": joint["id"]}]}
                )
            )
            while True:  # a state recorded after the subscription took effect comes through
                cell.tick()
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, bytes) and frame[0] == 1:
                    break
            assert int.from_bytes(frame[1:5], "little") == 5
            body = json.loads(frame[13:])
            assert body["robot"] == "r1" and len(body["position"]) == 5
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)  # a recorder that ignores it fails here
    assert proc.returncode == 0, stderr


def test_record_joins_a_secured_cell_as_an_observer(tmp_path: Path) -> None:
    """Mutual TLS and the cell's access control: an observer's recorder gets the states."""
    from spp_service.cellrun.layout import free_tcp_ports
    from spp_service.security.pki import Pki, Role
    from spp_service.security.zenoh_security import ZenohSecurity

    pki = Pki.init(tmp_path / "pki", "lab", [("r1", Role.ROBOT), ("screen", Role.OBSERVER)])
    endpoint = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
    conf = _peer_conf(endpoint)
    ZenohSecurity(pki.folder, "r1", "lab").apply(conf)
    robot = FakeCell(conf, ("r1",))
    out = tmp_path / "secured.mcap"
    try:
        proc = _start_recorder(endpoint, out, "--pki", str(pki.folder), "--as", "screen")
        try:
            n = 0
            while n < 20:
                for _ in range(10):
                    robot.tick_one("r1")
                    time.sleep(0.005)  # paces the publisher; nothing is timed by it
                n = _states_on_disk(out)
        finally:
            proc.send_signal(signal.SIGTERM)
            stdout, stderr = proc.communicate()
    finally:
        robot.close()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["robots"] == ["r1"] and summary["states"] >= 20


async def test_the_hand_over_keeps_the_newest_and_counts_what_it_dropped() -> None:
    import asyncio

    from spp_service.recording.live import _Inbox

    inbox = _Inbox(asyncio.get_running_loop(), maxlen=3)
    seen: list[int] = []
    for i in range(5):
        inbox.put(lambda _rec, _sum, i=i: seen.append(i))  # type: ignore[misc]
    await inbox.wake.wait()
    for item in inbox.drain():
        item(None, None)  # type: ignore[arg-type]
    assert seen == [2, 3, 4] and inbox.dropped == 2


async def test_the_hand_over_has_one_wake_up_on_its_way_however_many_messages() -> None:
    # each wake-up is a byte in the loop's self-pipe, where signals go too: one per
    # message would fill it behind a busy loop and a SIGTERM would be lost
    import asyncio
    import threading

    from spp_service.recording.live import _Inbox

    loop = asyncio.get_running_loop()
    calls: list[object] = []
    real = loop.call_soon_threadsafe

    def counting(callback: object, *args: object) -> object:
        calls.append(callback)
        return real(callback, *args)  # type: ignore[arg-type]

    inbox = _Inbox(loop, maxlen=100)
    loop.call_soon_threadsafe = counting  # type: ignore[method-assign]
    try:

        def flood() -> None:
            for _ in range(5000):
                inbox.put(lambda _rec, _sum: None)

        producer = threading.Thread(target=flood)
        producer.start()
        producer.join()  # the loop ran nothing meanwhile: one wake-up is pending
        assert len(calls) == 1
        await inbox.wake.wait()
        assert len(inbox.drain()) == 100 and inbox.dropped == 4900
        inbox.put(lambda _rec, _sum: None)  # after the wake-up ran: the next one
        assert len(calls) == 2
    finally:
        loop.call_soon_threadsafe = real  # type: ignore[method-assign]
