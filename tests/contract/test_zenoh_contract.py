"""docs/design.md §8 (the Zenoh contract) checked by an independent client.

The system under test is a real idle ``spp cell --jobs 0`` (three services on
emulated controllers, real Zenoh on loopback). The client here uses nothing
of ``spp_service`` but :class:`~spp_service.cellrun.process.CellProcess` to
start the cell: raw zenoh-python 1.x sessions (client mode, multicast
scouting off, connected to the cell's ``--listen`` endpoint) and ``json``.
Every payload is read as strict JSON and checked field by field against the
contract text, not against the service's own message models.

The operator commands (``spp status``, ``dispatch``, ``estop``, ``watch``)
are checked against the same cell, as the command line runs them (``main(argv)``
of :mod:`spp_service.cli.main`, in this process, their output captured: what
is checked is what they print and exit with); ``spp watch`` until Ctrl-C runs
as its own process, since what it checks is the process's answer to SIGINT.

One cell is shared by the module; tests that dispatch jobs use different
robots (r3 intake, r1 events, r2 e-stop) so that they do not depend on each
other's leftovers; the operator commands run while the cell is still idle,
and leave r1 at the pick of its events test. Waits are on messages with
deadlines, never fixed sleeps.
The test that may crash services (a deeply nested e-stop payload) runs last.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import zenoh

from spp_service.cellrun.layout import free_tcp_ports
from spp_service.cellrun.process import CellProcess, alive
from spp_service.wire.zenoh_config import session_config

pytestmark = pytest.mark.timeout(240)

ROBOTS = ("r1", "r2", "r3")
#: The side tables of each robot in the paper's cell (docs/design.md §3).
TABLES = {"r1": ("L1", "L2"), "r2": ("L2", "L3"), "r3": ("L3", "L1")}
MODES = {"idle", "moving", "holding", "faulted", "estopped"}
PROBLEMS = {"p1", "p2", "p3", None}
EVENTS = {"accepted", "started", "done", "failed", "strategy_fault", "estop"}
JSON = "application/json"
JOB_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")
TICK_S = 0.2
CELL = f"zc{os.getpid()}"
#: How many times its written timeout a wait for a message allows: a hang guard, not a
#: measurement (the timeouts are what an unloaded machine needs; the suite's is loaded).
LOADED_FACTOR = 4
#: Attachment of the malformed states this client puts itself (its recorders skip them).
GARBAGE = b"malformed-by-the-test"


# --- strict reading --------------------------------------------------------------------


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not strict JSON")


def strict_json(raw: bytes) -> Any:
    """json.loads refusing NaN/Infinity literals and numbers out of a double's range."""

    def finite(text: str) -> float:
        value = float(text)
        if not math.isfinite(value):
            raise ValueError(f"number {text} is not finite")
        return value

    return json.loads(raw.decode("utf-8"), parse_constant=_no_constant, parse_float=finite)


def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_state(doc: Any, robot: str, now: float) -> list[str]:
    """Contract violations of one state message (empty when it is right)."""
    bad: list[str] = []
    if not isinstance(doc, dict):
        return [f"state is {type(doc).__name__}, not an object"]
    keys = {"robot", "seq", "stamp", "q", "q_cmd", "mode", "job", "problem", "strategy"}
    keys.add("clearance")
    missing = keys - set(doc)
    if missing:
        bad.append(f"missing {sorted(missing)}")
    if doc.get("robot") != robot:
        bad.append(f"robot={doc.get('robot')!r} on {robot}'s key")
    if not is_int(doc.get("seq")):
        bad.append(f"seq={doc.get('seq')!r} not an int")
    stamp = doc.get("stamp")
    if not isinstance(stamp, float) or not math.isfinite(stamp):
        bad.append(f"stamp={stamp!r} not a float")
    elif abs(stamp - now) > 5.0:  # same machine, same clock: Unix time, seconds
        bad.append(f"stamp={stamp} is {stamp - now:+.1f} s from now")
    for name in ("q", "q_cmd"):
        q = doc.get(name)
        if not (isinstance(q, list) and len(q) == 5 and all(is_number(v) for v in q)):
            bad.append(f"{name}={q!r} not five finite numbers")
    if doc.get("mode") not in MODES:
        bad.append(f"mode={doc.get('mode')!r}")
    if not (doc.get("job") is None or isinstance(doc.get("job"), str)):
        bad.append(f"job={doc.get('job')!r}")
    if doc.get("problem") not in PROBLEMS:
        bad.append(f"problem={doc.get('problem')!r}")
    if not (doc.get("strategy") is None or isinstance(doc.get("strategy"), str)):
        bad.append(f"strategy={doc.get('strategy')!r}")
    clearance = doc.get("clearance")
    if not (clearance is None or is_number(clearance)):
        bad.append(f"clearance={clearance!r}")
    return bad


# --- the client ------------------------------------------------------------------------


@dataclass(frozen=True)
class Msg:
    """One received sample: receipt time (Unix s), key, encoding, payload."""

    received: float
    key: str
    encoding: str
    payload: bytes
    kind: str = "PUT"

    def doc(self) -> Any:
        return strict_json(self.payload)

    @property
    def robot(self) -> str:
        return self.key.split("/")[3]


@dataclass
class Recorder:
    """Collects samples delivered on Zenoh's threads; waits on them with deadlines."""

    items: list[Msg] = field(default_factory=list)
    cv: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment
        if attachment is not None and attachment.to_bytes() == GARBAGE:
            return  # our own malformed puts (test_malformed_peer_states_...)
        item = Msg(
            time.time(),
            str(sample.key_expr),
            str(sample.encoding),
            sample.payload.to_bytes(),
            "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE",
        )
        with self.cv:
            self.items.append(item)
            self.cv.notify_all()

    def mark(self) -> int:
        with self.cv:
            return len(self.items)

    def since(self, start: int) -> list[Msg]:
        with self.cv:
            return list(self.items[start:])

    def wait(self, pred: Callable[[Msg], bool], timeout: float, start: int = 0) -> Msg:
        """The first item from index ``start`` with ``pred``; AssertionError at the deadline
        (:data:`LOADED_FACTOR` times ``timeout`` s)."""
        timeout *= LOADED_FACTOR
        deadline = time.monotonic() + timeout
        seen = start
        with self.cv:
            while True:
                for item in self.items[seen:]:
                    if pred(item):
                        return item
                seen = len(self.items)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    tail = [(m.key, m.payload[:200]) for m in self.items[-5:]]
                    raise AssertionError(f"no matching message within {timeout} s; last: {tail}")
                self.cv.wait(remaining)


def state_of(robot: str, pred: Callable[[dict[str, Any]], bool]) -> Callable[[Msg], bool]:
    def match(m: Msg) -> bool:
        return m.robot == robot and pred(strict_json(m.payload))

    return match


def event_of(robot: str, kind: str, job_id: str | None = None) -> Callable[[Msg], bool]:
    """Matches an event of ``robot`` of kind ``kind`` (and of ``job_id`` when given)."""

    def match(m: Msg) -> bool:
        if m.robot != robot:
            return False
        doc = strict_json(m.payload)
        return bool(doc.get("event") == kind and (job_id is None or doc.get("job_id") == job_id))

    return match


@dataclass
class Reply:
    ok: bool
    key: str | None
    encoding: str
    payload: bytes

    def doc(self) -> Any:
        return strict_json(self.payload)


@dataclass
class Client:
    """A raw zenoh session on the cell plus recorders of states and events."""

    session: zenoh.Session
    cell: str
    states: Recorder
    events: Recorder
    alive: Recorder

    def key(self, robot: str, leaf: str) -> str:
        return f"spp/{self.cell}/robots/{robot}/{leaf}"

    def get(self, robot: str, leaf: str, payload: bytes | None = None) -> list[Reply]:
        out = []
        for r in self.session.get(self.key(robot, leaf), payload=payload, timeout=10.0):
            if r.ok is not None:
                s = r.ok
                out.append(Reply(True, str(s.key_expr), str(s.encoding), s.payload.to_bytes()))
            else:
                e = r.err
                assert e is not None
                out.append(Reply(False, None, str(e.encoding), e.payload.to_bytes()))
        return out

    def one(self, robot: str, leaf: str, payload: bytes | None = None) -> Reply:
        replies = self.get(robot, leaf, payload)
        assert len(replies) == 1, f"{robot}/{leaf}: expected one reply, got {replies}"
        assert replies[0].encoding == JSON, replies[0]
        return replies[0]

    def job(self, robot: str, request: Any) -> Reply:
        raw = request if isinstance(request, bytes) else json.dumps(request).encode()
        return self.one(robot, "jobs", raw)

    def status(self, robot: str) -> dict[str, Any]:
        reply = self.one(robot, "status")
        assert reply.ok, reply
        doc = reply.doc()
        assert isinstance(doc, dict)
        return doc

    def put_estop(self, payload: bytes) -> float:
        self.session.put(f"spp/{self.cell}/estop", payload, encoding=JSON)
        return time.time()

    def latest_seq(self, robot: str) -> int:
        last = self.states.wait(lambda m: m.robot == robot, 10.0)
        for m in self.states.since(0):
            if m.robot == robot:
                last = m
        seq = last.doc()["seq"]
        assert is_int(seq)
        return int(seq)

    def wait_ticks(
        self, robot: str, n: int, timeout: float = 15.0, start: int | None = None
    ) -> list[dict[str, Any]]:
        """The next ``n`` states of ``robot`` from now, or from the mark ``start``.

        Waiting for several robots, take one mark first: their ticks then count
        at the same time instead of one robot after the other.
        """
        start = self.states.mark() if start is None else start
        got: list[dict[str, Any]] = []

        def count(m: Msg) -> bool:
            if m.robot == robot:
                got.append(m.doc())
            return len(got) >= n

        self.states.wait(count, timeout, start)
        return got


def zenoh_config(mode: str, endpoint: str) -> zenoh.Config:
    return session_config(mode, connect=[endpoint])


@dataclass(frozen=True)
class Cell:
    process: CellProcess
    endpoint: str
    name: str

    def flags(self) -> list[str]:
        """The operator commands' flags that reach this cell."""
        return ["--cell", self.name, "--connect", self.endpoint]


@pytest.fixture(scope="module")
def cell() -> Iterator[Cell]:
    """An idle three-robot cell for the module; every process of it gone at the end."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_ports(1)[0]}"
    # the run outlasts the module on a loaded machine (the end here is the SIGTERM below)
    args = ["--jobs", "0", "--duration", "900", "--name", CELL, "--listen", endpoint]
    # plain sessions read the payloads here; the secured cell: tests/security
    with CellProcess([*args, "--quiet", "--insecure"]) as proc:
        proc.wait_ready(90)
        family = proc.children()
        yield Cell(proc, endpoint, CELL)
        proc.signal(signal.SIGTERM)
        status, _ = proc.finish(60)
        assert status == 128 + signal.SIGTERM
        assert not [pid for pid in family if alive(pid)]


@pytest.fixture(scope="module")
def client(cell: Cell) -> Iterator[Client]:
    session = zenoh.open(zenoh_config("client", cell.endpoint))
    states, events, alive_ = Recorder(), Recorder(), Recorder()
    try:
        subs = [
            session.declare_subscriber(f"spp/{cell.name}/robots/*/state", states),
            session.declare_subscriber(f"spp/{cell.name}/robots/*/events", events),
            session.liveliness().declare_subscriber(
                f"spp/{cell.name}/robots/*/alive", alive_, history=True
            ),
        ]
        c = Client(session, cell.name, states, events, alive_)
        for robot in ROBOTS:
            states.wait(lambda m, r=robot: m.robot == r, 15.0)  # type: ignore[misc]
            # and its token has reached this session (a query for tokens asks the peers)
            token = c.key(robot, "alive")
            alive_.wait(lambda m, k=token: m.key == k, 15.0)  # type: ignore[misc]
        yield c
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        session.close()  # type: ignore[no-untyped-call]


# --- docs/design.md §10: --name and --listen, the --json document -------------------------------


def test_cell_flags_name_listen_and_json_summary() -> None:
    """``spp cell --jobs 0 --duration S --name N --listen EP --json``: states appear under
    ``spp/N/`` at EP while it runs; exit 0 (no job, no overlap) with the §10 keys.

    One robot: the flags and the document do not depend on how many there are
    (the module's cell has three)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_ports(1)[0]}"
    name = f"{CELL}x"
    args = ["--jobs", "0", "--duration", "4", "--name", name, "--listen", endpoint]
    with CellProcess(
        [*args, "--robots", "1", "--seed", "5", "--json", "--quiet", "--insecure"]
    ) as proc:
        proc.wait_ready(90)
        session = zenoh.open(zenoh_config("client", endpoint))
        try:
            rec = Recorder()
            sub = session.declare_subscriber(f"spp/{name}/robots/*/state", rec)
            rec.wait(lambda m: m.robot == "r1", 15.0)
            sub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            session.close()  # type: ignore[no-untyped-call]
        status, out = proc.finish(60)
    assert status == 0, proc.stderr_lines[-10:]
    doc = strict_json(out.encode())
    assert isinstance(doc, dict), out
    assert {"seed", "wall_s", "jobs", "overlaps", "min_clearance_m", "tick_compute_us"} <= set(
        doc
    ), sorted(doc)
    assert doc["seed"] == 5 and is_number(doc["wall_s"]) and doc["wall_s"] >= 4.0, doc
    assert doc["jobs"]["done"] == 0 and doc["jobs"]["failed"] == 0, doc["jobs"]
    assert doc["overlaps"] == 0
    assert doc["min_clearance_m"] is None or is_number(doc["min_clearance_m"])
    assert {"p50", "p99"} <= set(doc["tick_compute_us"]), doc["tick_compute_us"]


# --- state -------------------------------------------------------------------------------


def test_state_messages_follow_the_contract(client: Client) -> None:
    start = client.states.mark()
    counts = dict.fromkeys(ROBOTS, 0)

    def enough(m: Msg) -> bool:
        counts[m.robot] = counts.get(m.robot, 0) + 1
        return all(counts[r] >= 15 for r in ROBOTS)

    client.states.wait(enough, 30.0, start)
    got = client.states.since(start)
    assert {m.robot for m in got} == set(ROBOTS), "states from robots outside the cell"
    for robot in ROBOTS:
        mine = [m for m in got if m.robot == robot]
        docs = []
        for m in mine:
            assert m.key == client.key(robot, "state")
            assert m.encoding == JSON, f"{robot}: encoding {m.encoding!r}"
            doc = m.doc()  # strict: raises on NaN/Infinity
            problems = check_state(doc, robot, m.received)
            assert not problems, f"{robot} state {m.payload!r}: {problems}"
            docs.append(doc)
        seqs = [d["seq"] for d in docs]
        assert all(b > a for a, b in itertools.pairwise(seqs)), f"{robot} seq {seqs}"
        stamps = [d["stamp"] for d in docs]
        assert all(b > a for a, b in itertools.pairwise(stamps))
        # "seq rises by one per tick": stamp time per seq step is about one tick
        per_seq = (stamps[-1] - stamps[0]) / (seqs[-1] - seqs[0])
        assert 0.5 * TICK_S < per_seq < 2.5 * TICK_S, f"{robot}: {per_seq:.3f} s per seq step"


def test_liveliness_token_of_every_robot(client: Client) -> None:
    expected = [client.key(r, "alive") for r in ROBOTS]
    # Asked again while the answer is short: at a busy start of the suite a first
    # query has come back empty although this session had seen every token.
    deadline = time.monotonic() + 30.0
    while True:
        replies = client.session.liveliness().get(f"spp/{client.cell}/robots/*/alive", timeout=5)
        keys = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
        if keys == expected or time.monotonic() > deadline:
            break
    assert keys == expected
    # the history subscriber saw them appear, and nothing went away
    seen = client.alive.since(0)
    assert {m.key for m in seen if m.kind == "PUT"} == set(keys)
    assert not [m for m in seen if m.kind == "DELETE"]


def test_a_peer_mode_client_sees_every_robot(cell: Cell) -> None:
    session = zenoh.open(zenoh_config("peer", cell.endpoint))
    try:
        rec = Recorder()
        sub = session.declare_subscriber(f"spp/{cell.name}/robots/*/state", rec)
        for robot in ROBOTS:
            rec.wait(lambda m, r=robot: m.robot == r, 15.0)  # type: ignore[misc]
        sub.undeclare()  # type: ignore[no-untyped-call]
        replies = list(session.get(f"spp/{cell.name}/robots/*/status", timeout=10.0))
        robots = sorted(str(r.ok.key_expr).split("/")[3] for r in replies if r.ok is not None)
        assert robots == list(ROBOTS)
    finally:
        session.close()  # type: ignore[no-untyped-call]


# --- status ------------------------------------------------------------------------------


def check_status(doc: dict[str, Any], robot: str) -> None:
    assert {"state", "active", "queue"} <= set(doc), sorted(doc)
    assert not check_state(doc["state"], robot, time.time()), check_state(
        doc["state"], robot, time.time()
    )
    entry_keys = {"job_id", "pick", "place", "status"}
    assert isinstance(doc["queue"], list)
    for entry in doc["queue"]:
        assert isinstance(entry, dict) and entry_keys <= set(entry), entry
        assert all(isinstance(entry[k], str) for k in entry_keys), entry
    active = doc["active"]
    if active is not None:
        assert isinstance(active, dict) and entry_keys <= set(active), active


def test_status_of_an_idle_robot(client: Client) -> None:
    for robot in ROBOTS:
        reply = client.one(robot, "status")
        assert reply.ok and reply.key == client.key(robot, "status")
        doc = reply.doc()
        check_status(doc, robot)
        assert doc["active"] is None


# --- docs/design.md §10: the operator commands against the same cell ----------------------------
# Each command runs as the command line runs it (its own Zenoh session, its exit status).


@dataclass(frozen=True)
class Ran:
    """What a command did: its exit status and what it printed on stdout and stderr."""

    returncode: int
    stdout: str
    stderr: str


def spp(*args: str) -> Ran:
    """``spp ARGS`` through :func:`spp_service.cli.main.main`, stdout and stderr captured."""
    from spp_service.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(list(args))
        except SystemExit as exc:  # argparse's refusal of a command line
            status = exc.code if isinstance(exc.code, int) else 1
    return Ran(status, out.getvalue(), err.getvalue())


def wait_idle(client: Client, timeout: float = 90.0) -> None:
    """Until every robot has said it is idle with no job (the earlier tests' jobs ended)."""
    start = client.states.mark()
    for robot in ROBOTS:
        idle = state_of(robot, lambda d: d["mode"] == "idle" and d["job"] is None)
        client.states.wait(idle, timeout, start)


def test_status_lists_every_robot(cell: Cell, client: Client) -> None:
    wait_idle(client)
    done = spp("status", "--json", *cell.flags())
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    robots = doc["robots"]
    assert sorted(robots) == ["r1", "r2", "r3"]
    for rid, status in robots.items():
        assert status["state"]["robot"] == rid
        assert status["state"]["mode"] == "idle"
        assert status["queue"] == [] and status["active"] is None
    one = spp("status", "--json", "--robot", "r2", *cell.flags())
    assert sorted(json.loads(one.stdout)["robots"]) == ["r2"]
    text = spp("watch", "--once", *cell.flags())
    assert text.returncode == 0
    assert [line.split()[0] for line in text.stdout.splitlines()[2:5]] == ["r1", "r2", "r3"]


def test_dispatch_wait_and_errors_as_sent(cell: Cell) -> None:
    done = spp(
        # r1 stands at L1 in the idle cell: one move, to L2 (any start works)
        "dispatch", "--robot", "r1", "--pick", "L1", "--place", "L2", "--job-id", "op-1",
        "--wait", "--json", *cell.flags(),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["robot"] == "r1" and doc["job_id"] == "op-1"
    assert doc["result"]["event"] == "done"
    # r1 does not serve L3: the refusal in words, and under --json as the service sent it.
    bad = spp("dispatch", "--robot", "r1", "--pick", "L3", "--place", "L1", *cell.flags())
    assert bad.returncode == 1
    assert "r1 refused:" in bad.stderr and "(unknown_table)" in bad.stderr
    bad = spp(
        "dispatch", "--robot", "r1", "--pick", "L3", "--place", "L1", "--json", *cell.flags()
    )  # fmt: skip
    assert bad.returncode == 1
    reply = json.loads(bad.stdout)
    assert reply["error"] == "unknown_table" and "L3" in reply["detail"]
    nobody = spp("dispatch", "--pick", "L1", "--place", "C9", *cell.flags())
    assert nobody.returncode == 2 and "no robot" in nobody.stderr


def test_estop_on_and_off_report_every_robot(cell: Cell, client: Client) -> None:
    wait_idle(client)
    # What the e-stop does to jobs and queues: the e-stop tests below.
    on = spp("estop", "on", "--reason", "test", "--json", *cell.flags())
    assert on.returncode == 0, on.stderr
    assert json.loads(on.stdout)["modes"] == {"r1": "estopped", "r2": "estopped", "r3": "estopped"}
    status = json.loads(spp("status", "--json", *cell.flags()).stdout)
    assert all(s["state"]["mode"] == "estopped" for s in status["robots"].values())
    off = spp("estop", "off", "--json", *cell.flags())
    assert off.returncode == 0, off.stderr
    assert set(json.loads(off.stdout)["modes"].values()) == {"idle"}


@pytest.mark.usefixtures("ctrl_c")
def test_watch_refreshes_until_ctrl_c(cell: Cell) -> None:
    watch = subprocess.Popen(
        [sys.executable, "-m", "spp_service.cli.main", "watch", "--interval", "0.2",
         *cell.flags()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert watch.stdout is not None
    # Read frames until two complete ones showed every robot alive.
    frames = 0
    rows: set[str] = set()
    for line in watch.stdout:
        parts = line.split()
        if parts[:1] in (["r1"], ["r2"], ["r3"]) and parts[1] == "yes":
            rows.add(parts[0])
        if not line.strip():
            frames += 1 if rows == {"r1", "r2", "r3"} else 0
            rows = set()
            if frames >= 2:
                break
    watch.send_signal(signal.SIGINT)
    _, err = watch.communicate(timeout=30)
    assert watch.returncode == 0, err
    assert frames >= 2


# --- jobs --------------------------------------------------------------------------------


def test_jobs_accepted_retried_and_conflicting(client: Client) -> None:
    robot, (a, b) = "r3", TABLES["r3"]
    tag = f"rv{os.getpid()}"
    first = client.job(robot, {"job_id": f"{tag}-1", "pick": a, "place": b})
    assert first.ok, first
    doc = first.doc()
    assert doc["accepted"] is True and doc["job_id"] == f"{tag}-1"
    assert is_int(doc["queued"]) and doc["queued"] >= 0
    # no job_id: the service assigns one in the allowed charset and returns it
    anon = client.job(robot, {"pick": b, "place": a})
    assert anon.ok, anon
    assigned = anon.doc()["job_id"]
    assert isinstance(assigned, str) and JOB_ID.fullmatch(assigned), assigned
    assert is_int(anon.doc()["queued"])
    # safe retry: same id, same content
    again = client.job(robot, {"job_id": f"{tag}-1", "pick": a, "place": b})
    assert again.ok and again.doc()["accepted"] is True and again.doc()["job_id"] == f"{tag}-1"
    # unknown fields are ignored by readers
    extra = client.job(robot, {"job_id": f"{tag}-1", "pick": a, "place": b, "priority": 9})
    assert extra.ok, extra
    # same id, other content: an error reply
    conflict = client.job(robot, {"job_id": f"{tag}-1", "pick": b, "place": a})
    assert not conflict.ok, conflict
    err = conflict.doc()
    assert set(err) >= {"error", "detail"} and isinstance(err["error"], str), err
    assert isinstance(err["detail"], str) and err["detail"]
    # 64 characters is still a job id
    longest = "x" * (64 - len(tag)) + tag
    assert client.job(robot, {"job_id": longest, "pick": a, "place": b}).ok
    # "queued is the job's place in the queue (0 = runs next)": the index among the
    # waiting jobs of status.queue (the active job, listed first, does not count).
    # A job that ended since (an earlier test's) moves every place up by one.
    queue = client.status(robot)["queue"]
    ids = [e["job_id"] for e in queue]
    waiting = [e["job_id"] for e in queue if e["status"] == "queued"]

    def place(job_id: str) -> int:
        return waiting.index(job_id) if job_id in waiting else 0

    accepted = [(f"{tag}-1", doc["queued"]), (assigned, anon.doc()["queued"])]
    assert any(
        all(place(job) == max(0, queued - ended) for job, queued in accepted)
        for ended in range(len(ids) + 1)
    ), (accepted, queue)
    assert ids.count(f"{tag}-1") == 1 and longest in ids, ids


MALFORMED: list[tuple[str, bytes]] = [
    ("not json", b"pick L3 place L1"),
    ("empty", b""),
    ("not utf-8", b'{"pick":"L3","place":"\xff\xfe"}'),
    ("array", b'["L3","L1"]'),
    ("string", b'"L3"'),
    ("missing place", b'{"pick":"L3"}'),
    ("pick a number", b'{"pick":3,"place":"L1"}'),
    ("place a list", b'{"pick":"L3","place":["L1"]}'),
    ("job_id a number", b'{"job_id":7,"pick":"L3","place":"L1"}'),
    ("pick true", b'{"pick":true,"place":"L1"}'),
    ("unknown table", b'{"pick":"L3","place":"L9"}'),
    ("other robot's table", b'{"pick":"L3","place":"L2"}'),
    ("NaN literal", b'{"job_id":NaN,"pick":"L3","place":"L1"}'),
    ("Infinity literal", b'{"pick":"L3","place":"L1","x":-Infinity}'),
    ("1e999", b'{"pick":"L3","place":"L1","x":1e999}'),
    ("job_id with a space", b'{"job_id":"a b","pick":"L3","place":"L1"}'),
    ("job_id with a slash", b'{"job_id":"a/b","pick":"L3","place":"L1"}'),
    ("job_id wildcard", b'{"job_id":"**","pick":"L3","place":"L1"}'),
    ("job_id trailing newline", b'{"job_id":"abc\\n","pick":"L3","place":"L1"}'),
    ("job_id non-ascii", '{"job_id":"j\u00f6b","pick":"L3","place":"L1"}'.encode()),
    ("empty job_id", b'{"job_id":"","pick":"L3","place":"L1"}'),
    ("65-char job_id", b'{"job_id":"' + b"j" * 65 + b'","pick":"L3","place":"L1"}'),
    ("deeply nested", b'{"pick":"L3","place":"L1","x":' + b"[" * 3000 + b"]" * 3000 + b"}"),
    ("huge payload", b'{"pick":"L3","place":"L1","pad":"' + b"p" * 1_000_000 + b'"}'),
]


@pytest.mark.parametrize(("what", "payload"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_job_gets_an_error_reply(client: Client, what: str, payload: bytes) -> None:
    reply = client.job("r3", payload)
    assert not reply.ok, f"{what}: accepted: {reply.payload!r}"
    doc = reply.doc()
    assert isinstance(doc, dict) and {"error", "detail"} <= set(doc), doc
    assert isinstance(doc["error"], str) and isinstance(doc["detail"], str), doc


def test_service_keeps_ticking_after_bad_requests(client: Client) -> None:
    before = client.latest_seq("r3")
    for _, payload in MALFORMED:
        assert not client.job("r3", payload).ok
    after = client.wait_ticks("r3", 3)
    assert after[-1]["seq"] > before
    assert client.one("r3", "status").ok
    assert not [m for m in client.alive.since(0) if m.kind == "DELETE"]


# --- events --------------------------------------------------------------------------------


def test_events_of_a_dispatched_job(client: Client) -> None:
    # from L2, where test_dispatch_wait_and_errors_as_sent left r1, back to L1
    robot, (b, a) = "r1", TABLES["r1"]
    job_id = f"ev{os.getpid()}"
    start = client.events.mark()
    reply = client.job(robot, {"job_id": job_id, "pick": a, "place": b})
    assert reply.ok, reply

    def of_job(kind: str) -> Callable[[Msg], bool]:
        return lambda m: (
            m.robot == robot and m.doc().get("job_id") == job_id and (m.doc().get("event") == kind)
        )

    client.events.wait(of_job("accepted"), 10.0, start)
    client.events.wait(of_job("started"), 10.0, start)
    # while it runs, status shows it active and states carry it
    client.states.wait(state_of(robot, lambda d: d["job"] == job_id), 10.0)
    status = client.status(robot)
    check_status(status, robot)
    assert status["active"] is not None and status["active"]["job_id"] == job_id, status
    done = client.events.wait(of_job("done"), 60.0, start)
    mine = [m for m in client.events.since(start) if m.robot == robot]
    kinds = [m.doc()["event"] for m in mine if m.doc().get("job_id") == job_id]
    assert kinds[:2] == ["accepted", "started"] and kinds[-1] == "done", kinds
    for m in mine:
        assert m.encoding == JSON and m.key == client.key(robot, "events")
        doc = m.doc()
        assert {"robot", "job_id", "event", "stamp", "detail"} <= set(doc), doc
        assert doc["robot"] == robot and doc["event"] in EVENTS, doc
        assert doc["job_id"] is None or isinstance(doc["job_id"], str)
        assert isinstance(doc["stamp"], float) and abs(doc["stamp"] - m.received) < 5.0
        assert doc["detail"] is None or isinstance(doc["detail"], str)
    assert done.doc()["stamp"] >= mine[0].doc()["stamp"]
    client.states.wait(state_of(robot, lambda d: d["mode"] == "idle" and d["job"] is None), 10.0)
    # a retry of the finished job is accepted again and does not run again
    retry = client.job(robot, {"job_id": job_id, "pick": a, "place": b})
    assert retry.ok and retry.doc()["job_id"] == job_id, retry
    assert job_id not in [e["job_id"] for e in client.status(robot)["queue"]]
    assert all(s["job"] != job_id for s in client.wait_ticks(robot, 3))


# --- e-stop --------------------------------------------------------------------------------


def _engaged_then_released(client: Client, payload: bytes) -> None:
    """``payload`` on ``estop`` estops every robot; a well-formed release frees them."""
    mark = client.states.mark()
    client.put_estop(payload)
    for r in ROBOTS:
        client.states.wait(state_of(r, lambda d: d["mode"] == "estopped"), 10.0, mark)
    mark = client.states.mark()
    client.put_estop(b'{"engage": false}')
    for r in ROBOTS:
        client.states.wait(state_of(r, lambda d: d["mode"] != "estopped"), 10.0, mark)


@pytest.mark.parametrize(
    "payload",
    [
        b"engage",
        b'{"engage":"true"}',
        b'{"engage":"false"}',
        b'{"engage":1}',
        b'{"engage":0}',
        b'{"engage":NaN}',
        b'{"reason":"no engage field"}',
        b'{"engage":false,"unknown":1}',
        b"[false]",
        b'{"engage":false,"reason":"' + b"x" * 17000 + b'"}',
    ],
    ids=[
        "not-json",
        "string-true",
        "string-false",
        "one",
        "zero",
        "nan",
        "no-engage",
        "release-with-unknown-field",
        "array",
        "oversized-release",
    ],
)
def test_anything_but_a_well_formed_release_engages(client: Client, payload: bytes) -> None:
    """Fail safe (§8): on an e-stop key, whatever is not a well-formed release engages.

    Each case ends with a well-formed release, so the module's later tests start
    released.
    """
    _engaged_then_released(client, payload)
    # and the cell ticks on, released
    mark = client.states.mark()
    for robot in ROBOTS:
        states = client.wait_ticks(robot, 2, start=mark)
        assert all(s["mode"] != "estopped" for s in states), (robot, states)


def test_an_engage_with_a_malformed_reason_still_engages(client: Client) -> None:
    """Fail safe: ``"engage": true`` is honoured even when the reason is not a string."""
    mark = client.states.mark()
    client.put_estop(b'{"engage": true, "reason": 5}')
    for r in ROBOTS:
        client.states.wait(state_of(r, lambda d: d["mode"] == "estopped"), 10.0, mark)
    mark = client.states.mark()
    client.put_estop(b'{"engage": false}')
    for r in ROBOTS:
        client.states.wait(state_of(r, lambda d: d["mode"] != "estopped"), 10.0, mark)


def test_estop_engages_every_robot_fails_the_active_job_and_releases(client: Client) -> None:
    robot, (a, b) = "r2", TABLES["r2"]
    tag = f"es{os.getpid()}"
    ev0 = client.events.mark()
    for i, (p, q) in enumerate([(a, b), (b, a), (a, b)]):
        assert client.job(robot, {"job_id": f"{tag}-{i}", "pick": p, "place": q}).ok
    # wait until r2 moves with one of these jobs (mid-leg), then stop the cell
    moving = client.states.wait(
        state_of(robot, lambda d: d["mode"] == "moving" and str(d["job"]).startswith(tag)), 30.0
    )
    active_job = moving.doc()["job"]
    before = {r: client.latest_seq(r) for r in ROBOTS}
    mark = client.states.mark()
    put_at = client.put_estop(b'{"engage": true, "reason": "contract test"}')
    delays: dict[str, float] = {}
    seq_steps: dict[str, int] = {}
    for r in ROBOTS:
        first = client.states.wait(state_of(r, lambda d: d["mode"] == "estopped"), 10.0, mark)
        delays[r] = round(first.received - put_at, 3)
        seq_steps[r] = first.doc()["seq"] - before[r]
    # within one tick: at most the tick already under way, then the next one
    # (one tick of slack for a loaded machine)
    assert all(steps <= 3 for steps in seq_steps.values()), (seq_steps, delays)
    # every robot announces it on its events key
    for r in ROBOTS:
        client.events.wait(event_of(r, "estop"), 10.0, ev0)
    # the active job failed with reason estop
    failed = client.events.wait(
        lambda m: m.robot == robot and m.doc().get("event") == "failed", 10.0, ev0
    )
    assert failed.doc()["job_id"] == active_job, failed.doc()
    assert "estop" in str(failed.doc()["detail"]), failed.doc()
    # latching: later states stay estopped; the queue is kept
    mark = client.states.mark()
    for r in ROBOTS:
        assert all(s["mode"] == "estopped" for s in client.wait_ticks(r, 3, start=mark))
    status = client.status(robot)
    check_status(status, robot)
    assert status["state"]["mode"] == "estopped"
    queued = [e["job_id"] for e in status["queue"] if e["job_id"].startswith(tag)]
    assert queued and active_job not in queued, status["queue"]
    # a malformed release is ignored too
    client.put_estop(b'{"engage":"false"}')
    assert all(s["mode"] == "estopped" for s in client.wait_ticks(robot, 3))
    # release: robots return to idle, the queued jobs proceed
    ev1 = client.events.mark()
    mark = client.states.mark()
    client.put_estop(b'{"engage": false, "by": "contract test"}')  # unknown fields ignored
    client.states.wait(state_of("r1", lambda d: d["mode"] == "idle"), 10.0, mark)
    client.states.wait(state_of(robot, lambda d: d["mode"] != "estopped"), 10.0, mark)
    started = client.events.wait(
        lambda m: m.robot == robot and m.doc().get("event") == "started", 15.0, ev1
    )
    assert started.doc()["job_id"] == queued[0], (started.doc(), queued)
    client.states.wait(state_of(robot, lambda d: d["mode"] == "moving"), 15.0, mark)


def test_malformed_peer_states_are_rejected(cell: Cell, client: Client) -> None:
    """Malformed puts on r1's state key: r2 and r3 reject them and keep ticking."""
    key = client.key("r1", "state")
    good = client.status("r1")["state"]
    bad = [
        b"state",
        b'{"robot":"r1","seq":NaN}',
        json.dumps({**good, "robot": "r9"}).encode(),
        json.dumps({**good, "q": [0.0, 0.0]}).encode(),
        json.dumps({**good, "mode": "dancing"}).encode(),
        json.dumps({**good, "seq": "7"}).encode(),
        b"[" * 3000 + b"]" * 3000,
        b"x" * 200_000,
    ]
    start = client.alive.mark()
    for payload in bad:
        client.session.put(key, payload, encoding=JSON, attachment=GARBAGE)
    mark = client.states.mark()
    for robot in ("r2", "r3"):
        states = client.wait_ticks(robot, 5, start=mark)
        assert all(s["mode"] not in ("faulted", "estopped") for s in states), states
        assert client.one(robot, "status").ok
    assert not [m.key for m in client.alive.since(start) if m.kind == "DELETE"]
    assert cell.process.proc.poll() is None, "spp cell ended"


def _service_pid(cell: Cell, robot: str) -> int:
    found = [
        pid
        for pid, cmd in cell.process.children().items()
        if " service " in f" {cmd} " and f"/{robot}/service.toml" in cmd
    ]
    assert len(found) == 1, cell.process.children()
    return found[0]


def test_sigkilled_service_comes_back_and_resumes_its_job(cell: Cell, client: Client) -> None:
    """As an operator would: kill -9 one service mid-job; the cell restarts it."""
    robot = "r1"
    job_id = f"kill{os.getpid()}"
    here = client.status(robot)["state"]
    assert here["mode"] == "idle", here
    ev0, alive0 = client.events.mark(), client.alive.mark()
    # r1 is parked at L1 after test_events_... (any start works: it goes to pick first)
    assert client.job(robot, {"job_id": job_id, "pick": "L1", "place": "L2"}).ok
    client.states.wait(state_of(robot, lambda d: d["job"] == job_id), 15.0)
    pid = _service_pid(cell, robot)
    last_seq = client.latest_seq(robot)
    os.kill(pid, signal.SIGKILL)
    key = client.key(robot, "alive")
    client.alive.wait(lambda m: m.key == key and m.kind == "DELETE", 15.0, alive0)
    mark, ev1 = client.states.mark(), client.events.mark()
    # the others keep working meanwhile
    for other in ("r2", "r3"):
        client.wait_ticks(other, 3, start=mark)
    client.alive.wait(lambda m: m.key == key and m.kind == "PUT", 30.0, alive0)
    back = client.states.wait(lambda m: m.robot == robot, 15.0, mark)
    assert back.doc()["seq"] > last_seq, (back.doc()["seq"], last_seq)
    assert _service_pid(cell, robot) != pid
    events = client.events

    def of_job(kind: str) -> Callable[[Msg], bool]:
        return lambda m: (
            m.robot == robot and m.doc().get("job_id") == job_id and (m.doc().get("event") == kind)
        )

    resumed = events.wait(of_job("started"), 15.0, ev1)  # the restarted service's
    assert "resumed" in str(resumed.doc()["detail"]), resumed.doc()
    done = events.wait(of_job("done"), 60.0, ev1)
    kinds = [m.doc()["event"] for m in events.since(ev0) if m.robot == robot]
    assert "failed" not in kinds, kinds
    assert done.doc()["stamp"] > resumed.doc()["stamp"]
    seqs = [m.doc()["seq"] for m in client.states.since(mark) if m.robot == robot]
    assert all(b > a for a, b in itertools.pairwise(seqs)), seqs


def _kill_and_wait_down(cell: Cell, client: Client, robot: str) -> int:
    """SIGKILL ``robot``'s service; returns the alive-recorder mark at its token's DELETE."""
    key = client.key(robot, "alive")
    mark = client.alive.mark()
    os.kill(_service_pid(cell, robot), signal.SIGKILL)
    client.alive.wait(lambda m: m.key == key and m.kind == "DELETE", 15.0, mark)
    return client.alive.mark()


def _first_states_after_restart(client: Client, robot: str, mark: int) -> list[dict[str, Any]]:
    key = client.key(robot, "alive")
    states0 = client.states.mark()
    client.alive.wait(lambda m: m.key == key and m.kind == "PUT", 30.0, mark)
    got: list[dict[str, Any]] = []

    def three(m: Msg) -> bool:
        if m.robot == robot:
            got.append(m.doc())
        return len(got) >= 3

    client.states.wait(three, 10.0, states0)
    return got


def test_estop_put_while_a_service_was_down_holds_after_its_restart(
    cell: Cell, client: Client
) -> None:
    """The latch is the cell's: a robot down at the put comes back estopped; one down
    at the release comes back released (docs/design.md §8 'latching until false')."""
    robot = "r3"
    mark = _kill_and_wait_down(cell, client, robot)
    states0 = client.states.mark()
    client.put_estop(b'{"engage": true, "reason": "while r3 was down"}')
    for r in ("r1", "r2"):
        client.states.wait(state_of(r, lambda d: d["mode"] == "estopped"), 10.0, states0)
    back = _first_states_after_restart(client, robot, mark)
    assert all(s["mode"] == "estopped" for s in back), [s["mode"] for s in back]
    mark = _kill_and_wait_down(cell, client, robot)
    states0 = client.states.mark()
    client.put_estop(b'{"engage": false}')
    for r in ("r1", "r2"):
        client.states.wait(state_of(r, lambda d: d["mode"] != "estopped"), 10.0, states0)
    back = _first_states_after_restart(client, robot, mark)
    assert all(s["mode"] != "estopped" for s in back), [s["mode"] for s in back]


def test_a_frozen_peer_makes_a_moving_robot_hold(cell: Cell, client: Client) -> None:
    """SIGSTOP r1's service (alive, but its state goes stale): moving r2 holds."""
    robot, (a, b) = "r2", TABLES["r2"]
    tag = f"fz{os.getpid()}"
    for i, (p, q) in enumerate([(a, b), (b, a)]):
        assert client.job(robot, {"job_id": f"{tag}-{i}", "pick": p, "place": q}).ok
    client.states.wait(state_of(robot, lambda d: d["mode"] == "moving"), 30.0)
    pid = _service_pid(cell, "r1")
    alive0 = client.alive.mark()
    os.kill(pid, signal.SIGSTOP)
    try:
        mark = client.states.mark()
        client.states.wait(state_of(robot, lambda d: d["mode"] == "holding"), 15.0, mark)
        # and it keeps holding while the peer stays frozen (not a passing planner hold)
        assert all(s["mode"] == "holding" for s in client.wait_ticks(robot, 5))
    finally:
        os.kill(pid, signal.SIGCONT)
    mark = client.states.mark()
    client.states.wait(state_of("r1", lambda d: True), 10.0, mark)
    client.states.wait(state_of(robot, lambda d: d["mode"] != "holding"), 15.0, mark)
    assert not [m for m in client.alive.since(alive0) if m.kind == "DELETE"]


# --- last: input that may crash a service -----------------------------------------------------


def test_deeply_nested_estop_payload_does_not_stop_services(client: Client) -> None:
    start = client.alive.mark()
    client.put_estop(b"[" * 2000 + b"]" * 2000)
    mark = client.states.mark()
    for robot in ROBOTS:
        client.wait_ticks(robot, 10, timeout=5.0, start=mark)  # two seconds of ticks
    gone = [m.key for m in client.alive.since(start) if m.kind == "DELETE"]
    assert not gone, f"liveliness tokens withdrawn (services stopped): {gone}"


def test_a_malformed_status_reply_does_not_stop_the_cell(cell: Cell, client: Client) -> None:
    start = client.states.mark()
    client.states.wait(lambda m: m.robot == "r1", 20.0, start)  # up (after earlier tests)

    def poison(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"[" * 2000 + b"]" * 2000, encoding=JSON)

    rogue = client.session.declare_queryable(f"spp/{client.cell}/robots/zz/status", poison)
    try:
        alive0 = client.alive.mark()
        mark = client.states.mark()
        for robot in ROBOTS:  # the runner polls status every 2 s: 4 s of ticks
            client.wait_ticks(robot, 20, timeout=8.0, start=mark)
        assert cell.process.proc.poll() is None, "spp cell ended"
        assert not [m.key for m in client.alive.since(alive0) if m.kind == "DELETE"]
    finally:
        rogue.undeclare()  # type: ignore[no-untyped-call]
