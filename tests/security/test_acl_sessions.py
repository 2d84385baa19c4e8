"""The cell's access control on real Zenoh sessions (mutual TLS on loopback, no service).

A node acting as robot ``r1`` runs the config ``spp pki`` makes for it and
declares the queryables a service declares (``robots/r1/<verb>/*`` and the
bare keys) and the e-stop subscriptions; other identities' sessions, with
their own generated configs, try what they may and may not do. This is the
access control Zenoh enforces, whichever service answers behind it.

Negative checks wait for a query's timeout (a denied query is dropped, not
answered); every one follows a positive check on the same link, so the link
and its declarations are known to be up.
"""

from __future__ import annotations

import queue
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from spp_service.cellrun.layout import free_tcp_ports
from spp_service.security.pki import Pki, Role
from spp_service.security.zenoh_security import ZenohSecurity
from spp_service.wire.zenoh_config import session_config

CELL = "acl"
P = f"spp/{CELL}"
VERBS = ("jobs", "status", "cancel", "reset")
IDENTITIES = [
    ("r1", Role.ROBOT),
    ("cell", Role.OPERATOR),  # the relay (first operator)
    ("alice", Role.OPERATOR),
    ("bob", Role.OPERATOR),
    ("eye", Role.OBSERVER),
]


def _session(folder: Path, identity: str, listen: str | None, connect: str | None) -> zenoh.Session:
    secure = ZenohSecurity(folder, identity, CELL).settings()
    listen_on, connect_to = [listen] if listen else [], [connect] if connect else []
    return zenoh.open(session_config("peer", listen=listen_on, connect=connect_to, extra=secure))


class Robot:
    """The r1 node: answers every request with the key it came on; keeps the e-stop keys."""

    def __init__(self, folder: Path) -> None:
        self.endpoint = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
        self.session = _session(folder, "r1", self.endpoint, None)
        self.estops: queue.SimpleQueue[str] = queue.SimpleQueue()

        def answer(query: zenoh.Query) -> None:
            query.reply(query.key_expr, str(query.key_expr).encode())

        self.decls: list[zenoh.Queryable[None] | zenoh.Subscriber[None]] = [
            self.session.declare_queryable(f"{P}/robots/r1/{verb}{form}", answer)
            for verb in VERBS
            for form in ("/*", "")
        ]
        for key in (f"{P}/estop", f"{P}/estop/*"):
            self.decls.append(
                self.session.declare_subscriber(key, lambda s: self.estops.put(str(s.key_expr)))
            )

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


@contextmanager
def robot(folder: Path) -> Iterator[Robot]:
    node = Robot(folder)
    try:
        yield node
    finally:
        node.close()


@contextmanager
def client(folder: Path, identity: str, node: Robot) -> Iterator[zenoh.Session]:
    session = _session(folder, identity, None, node.endpoint)
    try:
        yield session
    finally:
        session.close()  # type: ignore[no-untyped-call]


def answers(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[str]:
    out = []
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            out.append(reply.ok.payload.to_bytes().decode())
    return out


def until_answered(session: zenoh.Session, key: str) -> list[str]:
    """Ask ``key`` until it is answered (the TLS link and declarations take a moment)."""
    deadline = time.monotonic() + 20.0
    while True:
        got = answers(session, key, 0.5)
        if got or time.monotonic() > deadline:
            return got


def linked(session: zenoh.Session, node: Robot) -> bool:
    """Whether ``session`` has a transport to ``node`` (TLS handshake done)."""
    zid = str(node.session.info.zid())
    deadline = time.monotonic() + 20.0
    while zid not in {str(z) for z in session.info.peers_zid()}:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)  # no event for a new link in the Python API
    return True


def put_until_seen(session: zenoh.Session, key: str, node: Robot) -> bool:
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        session.put(key, b'{"engage": true, "reason": "test"}')
        try:
            while node.estops.get(timeout=0.5) != key:
                pass
            return True
        except queue.Empty:
            continue
    return False


@pytest.fixture
def pki(tmp_path: Path) -> Pki:
    return Pki.init(tmp_path / "pki", CELL, IDENTITIES)


def test_each_identity_may_ask_on_its_own_sub_key_only(pki: Pki) -> None:
    folder = pki.folder
    with robot(folder) as r1:
        with client(folder, "alice", r1) as alice:
            assert until_answered(alice, f"{P}/robots/r1/status/alice") == [
                f"{P}/robots/r1/status/alice"
            ]
            for verb in VERBS:
                assert answers(alice, f"{P}/robots/r1/{verb}/alice") != []
            # another operator's sub-key, a bare key, a wildcard: nothing reaches r1
            assert answers(alice, f"{P}/robots/r1/jobs/bob") == []
            assert answers(alice, f"{P}/robots/r1/jobs") == []
            assert answers(alice, f"{P}/robots/r1/jobs/*") == []
        with client(folder, "eye", r1) as eye:
            assert until_answered(eye, f"{P}/robots/r1/status/eye") != []
            for verb in ("jobs", "cancel", "reset"):
                assert answers(eye, f"{P}/robots/r1/{verb}/eye") == []  # cannot dispatch
            assert answers(eye, f"{P}/robots/r1/status/alice") == []
            assert answers(eye, f"{P}/robots/r1/status") == []
        with client(folder, "cell", r1) as relay:
            # the relay forwards its clients' requests under their identities
            assert until_answered(relay, f"{P}/robots/r1/jobs/alice") != []
            assert answers(relay, f"{P}/robots/r1/jobs") == []


def test_operators_put_estop_and_their_own_estop_key_only(pki: Pki) -> None:
    folder = pki.folder
    with robot(folder) as r1:
        with client(folder, "alice", r1) as alice:
            assert put_until_seen(alice, f"{P}/estop/alice", r1)
            # puts on one link arrive in order: the marker after the forged key says
            # that the forged one was dropped, not late
            alice.put(f"{P}/estop/bob", b'{"engage": false}')
            alice.put(f"{P}/estop", b'{"engage": true}')
            assert r1.estops.get(timeout=10.0) == f"{P}/estop"
        with client(folder, "eye", r1) as eye:
            assert until_answered(eye, f"{P}/robots/r1/status/eye") != []
            eye.put(f"{P}/estop", b'{"engage": false}')
            eye.put(f"{P}/estop/eye", b'{"engage": false}')
            assert answers(eye, f"{P}/robots/r1/status/eye") != []  # the link is still up
        with pytest.raises(queue.Empty):
            r1.estops.get(timeout=0.5)


def test_a_rotated_out_or_revoked_certificate_gets_nothing(pki: Pki, tmp_path: Path) -> None:
    """The old key of alice (a stolen laptop) after ``spp pki issue`` again, and bob's key
    after ``spp pki revoke``: both complete a TLS handshake (the CA signed them) and
    the node, started with the new roles.json, gives them nothing."""
    folder = pki.folder
    stolen = {}
    for name in ("alice", "bob"):
        copy = stolen[name] = tmp_path / f"stolen-{name}"
        copy.mkdir()
        for f in ("ca.pem", "roles.json", f"{name}.pem", f"{name}.key"):
            shutil.copy(folder / f, copy / f)
    assert pki.issue("alice", Role.OPERATOR).common_name == "alice+2"
    assert pki.remove("bob") == 1
    with robot(folder) as r1:
        with client(folder, "alice", r1) as alice:  # the new generation works
            assert until_answered(alice, f"{P}/robots/r1/jobs/alice") != []
        for name, copy in stolen.items():
            with client(copy, name, r1) as thief:
                assert linked(thief, r1), f"{name}'s old certificate did not even link"
                thief.put(f"{P}/estop", b'{"engage": false}')
                thief.put(f"{P}/estop/{name}", b'{"engage": false}')
                for verb in VERBS:
                    assert answers(thief, f"{P}/robots/r1/{verb}/{name}") == [], name
        with pytest.raises(queue.Empty):
            r1.estops.get(timeout=0.5)


def test_a_relay_forwards_its_clients_requests_under_their_identities(pki: Pki) -> None:
    """The ``spp cell`` topology: alice and eye are clients of the relay's node (a client
    filters nothing itself); the relay's node checks each on ingress, and r1 takes from
    the relay what it forwards."""
    folder = pki.folder
    with robot(folder) as r1:
        relay_ep = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
        relay = _session(folder, "cell", relay_ep, r1.endpoint)
        try:

            @contextmanager
            def via_relay(identity: str) -> Iterator[zenoh.Session]:
                secure = ZenohSecurity(folder, identity, CELL, access_control=False).settings()
                session = zenoh.open(session_config("client", connect=[relay_ep], extra=secure))
                try:
                    yield session
                finally:
                    session.close()  # type: ignore[no-untyped-call]

            with via_relay("alice") as alice:
                assert until_answered(alice, f"{P}/robots/r1/jobs/alice") != []
                assert answers(alice, f"{P}/robots/r1/jobs/bob") == []
                assert answers(alice, f"{P}/robots/r1/jobs") == []
                assert put_until_seen(alice, f"{P}/estop/alice", r1)
                alice.put(f"{P}/estop/bob", b'{"engage": false}')
                alice.put(f"{P}/estop", b'{"engage": true}')
                assert r1.estops.get(timeout=10.0) == f"{P}/estop"  # bob's was dropped
            with via_relay("eye") as eye:
                assert until_answered(eye, f"{P}/robots/r1/status/eye") != []
                assert answers(eye, f"{P}/robots/r1/jobs/eye") == []
                assert answers(eye, f"{P}/robots/r1/status/alice") == []
        finally:
            relay.close()  # type: ignore[no-untyped-call]
