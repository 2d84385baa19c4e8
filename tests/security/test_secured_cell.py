"""Hostile clients against a real secured cell (mutual TLS + access control on loopback).

Every attack is followed by the same check: the cell's state (each robot's
mode, e-stop and jobs) is what it was before. Attackers use peer-mode
sessions (a refused link is no error there, so the attack is really tried)
and, where the attack needs a session at all, client-mode operator tools.

In a secured cell every request goes to ``robots/<robot>/<verb>/<identity>``
(the bare keys are denied to everyone). The tests that need the services to
answer such requests run with the services that declare them (the wire
helper ``request_key`` of CONTRACT §1 comes with them); the others watch the
robots' states, which need no request.
"""

from __future__ import annotations

import json
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from spp_service.cellrun.runner import CellRun, CellRunOptions
from spp_service.cli.main import main
from spp_service.errors import ServiceError
from spp_service.model.cell import load_cell
from spp_service.ops.client import NoReplyError
from spp_service.security.zenoh_security import ZenohSecurity
from spp_service.wire import messages as m
from spp_service.wire.zenoh_config import session_config

CELL = "sec"  # as in conftest.py
ROBOTS = ("r1", "r2", "r3")
IDLE = {r: ("idle", False, ()) for r in ROBOTS}
#: The pose of the forged states (no real robot of the cell parks there).
FORGED_Q = (0.0, 0.0, 0.0, 0.0, 0.123)
#: Whether the services answer identity-keyed requests (CONTRACT §1).
IDENTITY_KEYS = hasattr(m, "request_key")
needs_identity_keys = pytest.mark.skipif(
    not IDENTITY_KEYS,
    reason="the services here answer no robots/<robot>/<verb>/<identity> request",
)
TICK_S = 0.2
#: How many times its written timeout a wait for the cell allows: a hang guard, not a
#: measurement (the timeouts are what an unloaded machine needs; the suite's is loaded).
LOADED_FACTOR = 4
#: The events a robot puts about a peer it does not trust (peer_conflict once the wire has it).
ALARMS = {m.EventKind.PEER_IMPLAUSIBLE, getattr(m.EventKind, "PEER_CONFLICT", "peer_conflict")}


def request_key(robot: str, verb: str, identity: str) -> str:
    """``spp/<cell>/robots/<robot>/<verb>/<identity>`` (CONTRACT §1)."""
    return f"spp/{CELL}/robots/{robot}/{verb}/{identity}"


def raw_session(
    endpoint: str | list[str],
    pki: Path | None,
    identity: str | None,
    mode: str = "peer",
    ca_only: Path | None = None,
) -> zenoh.Session:
    """A Zenoh session as a hostile client would open it (peer mode: no error on a refused link).

    ``pki``/``identity``: present that identity; ``ca_only``: trust this CA but
    present no certificate; neither: plain, whatever ``endpoint`` says.
    """
    endpoints = [endpoint] if isinstance(endpoint, str) else endpoint
    extra: dict[str, Any] = {}
    if pki is not None and identity is not None:
        # a client filters nothing itself: the node it reaches does (zenoh_security)
        extra = ZenohSecurity(pki, identity, CELL, access_control=mode != "client").settings()
    elif ca_only is not None:
        extra = {"transport/link/tls/root_ca_certificate": str(ca_only)}
    return zenoh.open(session_config(mode, connect=endpoints, extra=extra))


def cell_state(cell: Any) -> dict[str, tuple[str, bool, tuple[str, ...]]]:
    """What operator ``op`` sees of every robot: mode, e-stop, unfinished job ids (asked on
    ``robots/*/status/op`` through the runner, which relays for its clients)."""
    session = raw_session(cell.endpoint, cell.pki.folder, "op", mode="client")
    out: dict[str, tuple[str, bool, tuple[str, ...]]] = {}
    try:
        deadline = time.monotonic() + LOADED_FACTOR * 20.0
        while set(out) != set(ROBOTS):
            assert time.monotonic() < deadline, f"only {sorted(out)} answered"
            for reply in session.get(request_key("*", "status", "op"), timeout=2.0):
                if reply.ok is None:
                    continue
                status = m.decode(m.StatusReply, reply.ok.payload.to_bytes())
                assert status.state is not None
                jobs = tuple(e.job_id for e in status.queue)
                out[status.state.robot] = (status.state.mode.value, status.estop, jobs)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return dict(sorted(out.items()))


def next_modes(operator: Any, ticks: int = 8) -> dict[str, set[str]]:
    """The modes of every robot's next ``ticks`` states (what an operator sees of the cell
    without asking anything). ``ticks`` of 0.2 s: an e-stop that got through shows by then."""
    states: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
    seen: dict[str, list[str]] = {r: [] for r in ROBOTS}
    with operator.subscribe_states(lambda s, _t: states.put(s)):
        deadline = time.monotonic() + LOADED_FACTOR * 30.0
        while min(len(v) for v in seen.values()) < ticks:
            assert time.monotonic() < deadline, {r: len(v) for r, v in seen.items()}
            try:
                state = states.get(timeout=1.0)
            except queue.Empty:
                continue
            seen.setdefault(state.robot, []).append(state.mode.value)
    return {r: set(v[:ticks]) for r, v in seen.items()}


def _wait_links(session: zenoh.Session, count: int, timeout_s: float = 20.0) -> None:
    """Wait until ``session`` has links to ``count`` peers (TLS handshakes take a moment)."""
    deadline = time.monotonic() + LOADED_FACTOR * timeout_s
    while len(list(session.info.peers_zid())) < count:
        assert time.monotonic() < deadline, "the peer session did not link to every robot"
        time.sleep(0.05)  # no event for a new link in the Python API
    time.sleep(0.3)  # and the subscribers' declarations on them


def _wait_direct_states(session: zenoh.Session, robots: tuple[str, ...]) -> None:
    """Wait until ``session`` has a state of every robot (its subscription reached them).

    A count of links is not enough: gossip may link the session to the
    runner's node before a robot's own TLS handshake is through.
    """
    heard: queue.SimpleQueue[str] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        m.all_states_key(CELL), lambda s: heard.put(m.robot_of_key(str(s.key_expr)))
    )
    try:
        deadline = time.monotonic() + LOADED_FACTOR * 20.0
        seen: set[str] = set()
        while not seen >= set(robots):
            assert time.monotonic() < deadline, f"only {sorted(seen)} reached the session"
            try:
                seen.add(heard.get(timeout=1.0))
            except queue.Empty:
                continue
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]


def _attack(session_args: dict[str, Any], endpoint: str) -> list[str]:
    """Engage the e-stop, dispatch to every robot, ask every status, on the bare keys and
    on the identity's own sub-keys; what answered."""
    session = raw_session(endpoint, **session_args)
    me = session_args.get("identity") or "anonymous"
    try:
        estop = m.encode(m.EStop(engage=True, reason="attack"))
        for key in (m.estop_key(CELL), f"{m.estop_key(CELL)}/{me}", f"spp/{CELL}/robots/r1/estop"):
            session.put(key, estop)
        job = m.encode(m.JobRequest(job_id="evil", pick="L1", place="L2"))
        answers = []
        for robot in ROBOTS:
            for key in (m.jobs_key(CELL, robot), request_key(robot, "jobs", me)):
                for reply in session.get(key, payload=job, timeout=1.0):
                    answers.append(f"{key}: {reply.ok or reply.err}")
        for key in (m.all_status_key(CELL), request_key("*", "status", me)):
            for reply in session.get(key, timeout=1.0):
                answers.append(f"{key}: {reply.ok or reply.err}")
        return answers
    finally:
        session.close()  # type: ignore[no-untyped-call]


@needs_identity_keys
def test_without_a_valid_identity_nothing_is_read_or_changed(secured_cell: Any, pkis: Any) -> None:
    assert cell_state(secured_cell) == IDLE
    ca = pkis.cell.ca_cert
    # the runner's endpoint (it routes for clients) and a robot's own
    tls = [secured_cell.endpoint, secured_cell.service_endpoints["r1"]]
    plain = [ep.replace("tls/", "tcp/") for ep in tls]
    attempts: dict[str, tuple[dict[str, Any], list[str]]] = {
        "plain tcp": ({"pki": None, "identity": None}, plain),
        "tls without a certificate": ({"pki": None, "identity": None, "ca_only": ca}, tls),
        "a foreign CA's operator": ({"pki": pkis.foreign.folder, "identity": "op"}, tls),
        "an expired operator": ({"pki": pkis.cell.folder, "identity": "late"}, tls),
        "a rotated-out operator": ({"pki": pkis.stolen["op2"], "identity": "op2"}, tls),
        "a revoked operator": ({"pki": pkis.stolen["gone"], "identity": "gone"}, tls),
    }
    for what, (args, targets) in attempts.items():
        for target in targets:
            assert _attack(args, target) == [], f"{what} at {target} got answers"
    # the operator tools refuse to start a session that cannot be established
    with pytest.raises(ServiceError):
        secured_cell.client("late").close()
    assert cell_state(secured_cell) == IDLE


def test_rotated_out_and_revoked_keys_neither_engage_nor_release(
    secured_cell: Any, pkis: Any
) -> None:
    """op2's previous certificate (op2 was re-issued) and gone's (revoked) link to every
    node (the CA signed them) and change nothing; op's e-stop does, as a control."""
    targets = [secured_cell.endpoint, *secured_cell.service_endpoints.values()]
    thieves = [raw_session(targets, folder, name) for name, folder in pkis.stolen.items()]
    engage = m.encode(m.EStop(engage=True, reason="thief"))
    release = m.encode(m.EStop(engage=False, reason="thief"))
    try:
        with secured_cell.client("op") as operator:
            for thief, name in zip(thieves, pkis.stolen, strict=True):
                _wait_links(thief, len(targets))
                for key in (m.estop_key(CELL), f"{m.estop_key(CELL)}/{name}"):
                    thief.put(key, engage)
            assert next_modes(operator) == {r: {"idle"} for r in ROBOTS}
            operator.estop(True, "control")
            _, missing = operator.wait_states(
                ROBOTS, lambda s: s.mode is m.Mode.ESTOPPED, LOADED_FACTOR * 20.0
            )
            assert missing == []
            for thief, name in zip(thieves, pkis.stolen, strict=True):
                for key in (m.estop_key(CELL), f"{m.estop_key(CELL)}/{name}"):
                    thief.put(key, release)
            assert next_modes(operator) == {r: {"estopped"} for r in ROBOTS}
            operator.estop(False, "control over")
            _, missing = operator.wait_states(
                ROBOTS, lambda s: s.mode is m.Mode.IDLE, LOADED_FACTOR * 20.0
            )
            assert missing == []
    finally:
        for thief in thieves:
            thief.close()  # type: ignore[no-untyped-call]


@needs_identity_keys
def test_an_operator_asks_on_its_own_sub_key_only(secured_cell: Any) -> None:
    """op, straight to every robot and through the runner: its own sub-key is answered,
    another operator's and the bare key are not; nothing changed."""
    targets = [secured_cell.endpoint, *secured_cell.service_endpoints.values()]
    for mode, where in (("peer", targets), ("client", [secured_cell.endpoint])):
        session = raw_session(where, secured_cell.pki.folder, "op", mode=mode)
        try:
            deadline = time.monotonic() + LOADED_FACTOR * 20.0
            mine: set[str] = set()
            while mine != set(ROBOTS):
                assert time.monotonic() < deadline, (mode, mine)
                for reply in session.get(request_key("*", "status", "op"), timeout=2.0):
                    if reply.ok is not None:
                        mine.add(str(reply.ok.key_expr).split("/")[3])  # .../robots/<r>/...
            for key in (request_key("r1", "status", "op2"), m.status_key(CELL, "r1")):
                assert [r for r in session.get(key, timeout=1.0) if r.ok is not None] == [], key
            job = m.encode(m.JobRequest(job_id="not-mine", pick="L1", place="L2"))
            got = list(session.get(request_key("r1", "jobs", "op2"), payload=job, timeout=1.0))
            assert got == [], (mode, got)
        finally:
            session.close()  # type: ignore[no-untyped-call]
    assert cell_state(secured_cell) == IDLE


@needs_identity_keys
def test_an_observer_reads_but_cannot_dispatch_or_release(secured_cell: Any) -> None:
    with secured_cell.client("obs") as observer:
        assert sorted(observer.status(expect=ROBOTS)) == list(ROBOTS)  # it may read
        states: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
        with observer.subscribe_states(lambda s, _t: states.put(s)):
            assert states.get(timeout=LOADED_FACTOR * 10.0).robot in ROBOTS
        with pytest.raises(NoReplyError):
            observer.dispatch("r1", "L1", "L2", job_id="obs-job", timeout_s=1.0)
        observer.estop(True, "observer")
        time.sleep(1.0)  # a tick is 0.2 s: an e-stop that got through shows by now
    assert cell_state(secured_cell) == IDLE
    with secured_cell.client("op") as operator:
        operator.estop(True, "door open")
        _, missing = operator.wait_states(
            ROBOTS, lambda s: s.mode is m.Mode.ESTOPPED, LOADED_FACTOR * 20.0
        )
        assert missing == []
        engaged = cell_state(secured_cell)
        with secured_cell.client("obs") as observer:
            observer.estop(False, "observer releases")
            time.sleep(1.0)
        assert cell_state(secured_cell) == engaged  # still estopped
        operator.estop(False, "door closed")
        _, missing = operator.wait_states(
            ROBOTS, lambda s: s.mode is m.Mode.IDLE, LOADED_FACTOR * 20.0
        )
        assert missing == []
    assert cell_state(secured_cell) == IDLE


def test_a_robot_can_engage_but_never_release(secured_cell: Any) -> None:
    """The fail-safe key robots/<id>/estop: r3's identity (as its PC would, straight to the
    robots) engages every robot; its release there, or on the operators' key, does nothing."""
    robots = list(secured_cell.service_endpoints.values())  # a robot's PC links to all
    session = raw_session(robots, secured_cell.pki.folder, "r3")
    try:
        with secured_cell.client("op") as operator:
            _wait_direct_states(session, ROBOTS)
            # an engage is idempotent: put it again until the subscriptions have reached
            # every robot (a link is up before the peers' declarations have arrived)
            deadline = time.monotonic() + LOADED_FACTOR * 20.0
            while True:
                engage = m.EStop(engage=True, reason="r3")
                session.put(f"spp/{CELL}/robots/r3/estop", m.encode(engage))
                _, missing = operator.wait_states(ROBOTS, lambda s: s.mode is m.Mode.ESTOPPED, 1.0)
                if not missing or time.monotonic() > deadline:
                    break
            assert missing == []
            session.put(f"spp/{CELL}/robots/r3/estop", m.encode(m.EStop(engage=False)))
            session.put(m.estop_key(CELL), m.encode(m.EStop(engage=False)))
            session.put(f"{m.estop_key(CELL)}/r3", m.encode(m.EStop(engage=False)))
            assert next_modes(operator) == {r: {"estopped"} for r in ROBOTS}
            operator.estop(False, "checked")
            _, missing = operator.wait_states(
                ROBOTS, lambda s: s.mode is m.Mode.IDLE, LOADED_FACTOR * 20.0
            )
            assert missing == []
            assert next_modes(operator, 2) == {r: {"idle"} for r in ROBOTS}
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _forged_state(robot: str, q: tuple[float, ...], seq: int) -> bytes:
    doc = {"robot": robot, "seq": seq, "stamp": time.time(), "q": list(q), "mode": "idle"}
    return m.encode(m.RobotState.model_validate({**doc, "q_cmd": list(q)}))


def test_r2_cannot_publish_r1s_state(secured_cell: Any) -> None:
    forged_seq = int(time.time() / 0.2) + 3
    seen: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
    events: queue.SimpleQueue[m.JobEvent] = queue.SimpleQueue()
    with (
        secured_cell.client("op") as operator,
        operator.subscribe_states(lambda s, _t: seen.put(s)),
        operator.subscribe_events(lambda e, _t: events.put(e)),
    ):
        for target in [secured_cell.endpoint, *secured_cell.service_endpoints.values()]:
            session = raw_session(target, secured_cell.pki.folder, "r2")
            try:
                _wait_links(session, 1)  # the forgery really goes out on a link
                # a forged "done" of r1's job: on r1's key, and on r2's own naming r1
                done = m.JobEvent(
                    robot="r1", job_id="forged", event=m.EventKind.DONE, stamp=time.time()
                )
                for _ in range(5):
                    payload = _forged_state("r1", FORGED_Q, forged_seq)
                    session.put(m.state_key(CELL, "r1"), payload)
                    session.put(m.events_key(CELL, "r1"), m.encode(done))
                    session.put(m.events_key(CELL, "r2"), m.encode(done))
                    time.sleep(0.05)
            finally:
                session.close()  # type: ignore[no-untyped-call]
        time.sleep(0.5)
    real = []
    while not seen.empty():
        state = seen.get()
        assert state.q != FORGED_Q, "a forged r1 state got through"
        real.append(state.robot)
    assert "r1" in real  # the real r1 was heard meanwhile
    kinds = []
    while not events.empty():
        event = events.get()
        assert event.job_id != "forged", "a forged done event got through"
        kinds.append(event.event)
    assert not set(kinds) & ALARMS  # nobody even saw the state
    with secured_cell.client("op") as operator:
        assert next_modes(operator, 2) == {r: {"idle"} for r in ROBOTS}


def _alarms_about(events: queue.SimpleQueue[m.JobEvent], robot: str) -> list[tuple[str, str]]:
    """(reporting robot, detail) of every peer alarm about ``robot`` taken from ``events``."""
    out = []
    while not events.empty():
        e = events.get()
        if e.event in ALARMS and (e.detail or "").startswith(f"{robot}:"):
            out.append((e.robot, e.detail or ""))
    return out


def test_a_stolen_robot_key_beside_the_real_robot_is_an_alarm(secured_cell: Any) -> None:
    """r1's key on another PC publishes r1 states three ticks ahead of the grid, one small
    step from where r1 parks (inside any reach bound): r2 does not drop the real r1 as
    out of order but reports two sources of r1's state, naming r1."""
    events: queue.SimpleQueue[m.JobEvent] = queue.SimpleQueue()
    real: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
    with (
        secured_cell.client("op") as operator,
        operator.subscribe_events(lambda e, _t: events.put(e)),
        operator.subscribe_states(lambda s, _t: real.put(s) if s.robot == "r1" else None),
    ):
        r1 = real.get(timeout=LOADED_FACTOR * 20.0)
        assert _alarms_about(events, "r1") == []  # nothing said about r1 before
        session = raw_session(secured_cell.service_endpoints["r2"], secured_cell.pki.folder, "r1")
        alarms: list[tuple[str, str]] = []
        try:
            _wait_links(session, 1)
            deadline = time.monotonic() + LOADED_FACTOR * 20.0
            # (gossip may link the session to r3 as well: r3 may report it too)
            while "r2" not in [by for by, _ in alarms] and time.monotonic() < deadline:
                near = (r1.q[0] + 0.05, *r1.q[1:])
                seq = int(time.time() / TICK_S) + 3
                session.put(m.state_key(CELL, "r1"), _forged_state("r1", near, seq))
                time.sleep(TICK_S)
                alarms += _alarms_about(events, "r1")
        finally:
            session.close()  # type: ignore[no-untyped-call]
    from_r2 = [detail for by, detail in alarms if by == "r2"]
    assert from_r2 and "two sources of r1's state" in from_r2[0], alarms


@needs_identity_keys
@pytest.mark.parametrize(("turn_rad", "ahead"), [(2.5, 2), (0.3, 3)])
def test_a_compromised_r1_cannot_make_r2_plan_against_a_ghost(
    secured_cell: Any, turn_rad: float, ahead: int
) -> None:
    """r1's own identity publishes r1 states beside the real r1 while r2 works, far off
    (2.5 rad) or a small step off with a seq three ahead: r2 holds, says why, goes on."""
    layout = load_cell("paper-1.1")
    tables = layout.placement("r2").tables
    states: queue.SimpleQueue[m.RobotState] = queue.SimpleQueue()
    events: queue.SimpleQueue[m.JobEvent] = queue.SimpleQueue()
    with secured_cell.client("op", timeout_s=5.0) as operator:
        real_r1 = operator.status("r1")["r1"].reply.state
        assert real_r1 is not None
        with (
            operator.subscribe_states(lambda s, _t: states.put(s)),
            operator.subscribe_events(lambda e, _t: events.put(e)),
        ):
            job_id = f"ghost-{ahead}"
            # from the table r2 stands at (where the last job left it) to the other: one move
            here = operator.status("r2")["r2"].reply.state
            assert here is not None
            pick = min(tables[:2], key=lambda t: float(np.abs(layout.spot("r2", t) - here.q).max()))
            place = tables[1] if pick == tables[0] else tables[0]
            operator.dispatch("r2", pick, place, job_id=job_id)
            _, missing = operator.wait_states(
                ["r2"], lambda s: s.mode is m.Mode.MOVING, LOADED_FACTOR * 30.0
            )
            assert missing == []
            # a ghost far from the real r1 (its waist turned by 2.5 rad), with a fresh seq
            turn = -turn_rad if real_r1.q[0] > 0 else turn_rad
            ghost = (real_r1.q[0] + turn, *real_r1.q[1:])
            # straight to r2, as r1's PC would (the runner forwards no robot's state)
            r2_endpoint = secured_cell.service_endpoints["r2"]
            session = raw_session(r2_endpoint, secured_cell.pki.folder, "r1")
            held: list[m.RobotState] = []
            try:
                _wait_links(session, 1)
                while not states.empty():
                    states.get()  # what r2 did before the attack
                t_end = time.monotonic() + 3.0
                while time.monotonic() < t_end:
                    seq = int(time.time() / TICK_S) + ahead
                    session.put(m.state_key(CELL, "r1"), _forged_state("r1", ghost, seq))
                    time.sleep(0.1)
                    while not states.empty():
                        s = states.get()
                        if s.robot == "r2":
                            held.append(s)
            finally:
                session.close()  # type: ignore[no-untyped-call]
            # the last 2 s of the attack: r2 held still
            late = held[len(held) // 3 :]
            assert late and all(s.mode is m.Mode.HOLDING for s in late), [s.mode for s in late]
            assert len({s.q_cmd for s in late}) == 1  # no new command (q settles behind it)
            assert all(s.clearance is None or s.clearance > 0 for s in held)
            # ... and said why, once
            seen = []
            while not events.empty():
                e = events.get()
                if e.robot == "r2":
                    seen.append((e.event, e.detail or ""))
            alarms = [d for k, d in seen if k in ALARMS]
            assert alarms and alarms[0].startswith("r1:"), seen
            # the real r1 is not ignored: the job completes once the forgery stops
            final = operator.wait_job(job_id, 90.0, events, robot="r2")
            assert final is not None and final.event is m.EventKind.DONE, final
            _, missing = operator.wait_states(
                ["r2"], lambda s: s.mode is m.Mode.IDLE, LOADED_FACTOR * 10.0
            )
            assert missing == []
    assert cell_state(secured_cell) == IDLE


def test_insecure_is_said_and_tcp_needs_it(tmp_path: Path) -> None:
    lines: list[str] = []
    run = CellRun(CellRunOptions(insecure=True, robots=1), progress_out=lines.append)
    assert run.options.endpoint.startswith("tcp/")
    assert run._open_pki(tmp_path) is None
    assert any("INSECURE" in line for line in lines)
    assert main(["cell", "--insecure", "--pki", str(tmp_path)]) == 2
    assert main(["cell", "--listen", "tcp/127.0.0.1:1"]) == 2  # plain needs --insecure
    fresh = CellRun(CellRunOptions(robots=2), progress_out=lines.append)._open_pki(tmp_path)
    assert fresh is not None and set(fresh.roles()) == {"r1", "r2", "cell", "operator", "observer"}


@needs_identity_keys
def test_the_operator_commands_take_pki_and_as(
    secured_cell: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    flags = ["--cell", CELL, "--pki", str(secured_cell.pki.folder), "--connect"]
    flags += [secured_cell.endpoint, "--timeout", "10"]  # the tools' wait for replies
    assert main(["status", *flags, "--as", "obs", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert sorted(doc["robots"]) == list(ROBOTS)
    assert main(["watch", *flags, "--as", "obs", "--once"]) == 0
    assert "r3" in capsys.readouterr().out
    # an observer's job is refused by the tool itself (exit 1), and nothing is sent
    assert main(["dispatch", *flags, "--as", "obs", "--robot", "r1", "--pick", "L1",
                 "--place", "L2"]) == 1  # fmt: skip
    assert "may not dispatch" in capsys.readouterr().err
    assert main(["status", *flags]) == 2  # --pki without --as
    assert cell_state(secured_cell) == IDLE
