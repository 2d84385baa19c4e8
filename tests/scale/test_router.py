"""``spp router``: real Zenoh on loopback, mutual TLS, the cell's access control at the router.

The router runs as its own process (``spp router --pki``); robots, an
operator and an observer are client sessions that connect to it only, with
TLS and no access control of their own (the router filters every link).
"""

from __future__ import annotations

import json
import os
import re
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from spp_service.cellrun.layout import free_tcp_ports
from spp_service.cli.main import main
from spp_service.cli.router import READY_PREFIX
from spp_service.errors import ConfigError
from spp_service.security.pki import Pki, Role
from spp_service.security.router import open_router, router_config
from spp_service.security.zenoh_security import ZenohSecurity
from spp_service.wire.zenoh_config import session_config

CELL = "hub"
PREFIX = f"spp/{CELL}"
WAIT_S = 20.0  # a bound for a loaded machine, not a timing assertion


class RouterProcess:
    """``spp router ARGS`` in its own session; reads stderr until the ready line."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "spp_service.cli.main", "router", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._buffer = b""

    def wait_line(self, pattern: str, timeout_s: float) -> str:
        assert self.proc.stderr is not None
        deadline = time.monotonic() + timeout_s
        regex = re.compile(pattern)
        while True:
            for line in self.lines:
                if regex.search(line):
                    return line
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {pattern!r} from spp router: {self.lines[-5:]}"
            with selectors.DefaultSelector() as sel:
                sel.register(self.proc.stderr, selectors.EVENT_READ)
                if not sel.select(remaining):
                    continue
            chunk = os.read(self.proc.stderr.fileno(), 65536)
            assert chunk, f"spp router ended ({self.proc.wait()}): {self.lines[-5:]}"
            self._buffer += chunk
            *lines, self._buffer = self._buffer.split(b"\n")
            self.lines.extend(x.decode("utf-8", "replace") for x in lines)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    identities = [(r, Role.ROBOT) for r in ("r1", "r2", "r3")]
    identities += [("op", Role.OPERATOR), ("obs", Role.OBSERVER), ("router", Role.OBSERVER)]
    return Pki.init(tmp_path_factory.mktemp("pki") / "pki", CELL, identities)


@pytest.fixture(scope="module")
def router(pki: Pki) -> Iterator[str]:
    """A running ``spp router --pki``; its endpoint. SIGTERM at the end must exit 0."""
    endpoint = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
    proc = RouterProcess(["--cell", CELL, "--pki", str(pki.folder), "--listen", endpoint])
    try:
        proc.wait_line(re.escape(READY_PREFIX), 60.0)
        yield endpoint
    finally:
        status = proc.stop()
    assert status == 0, proc.lines[-5:]


@pytest.fixture
def client(pki: Pki, router: str) -> Iterator[Callable[[str], zenoh.Session]]:
    """Client sessions of PKI identities that connect to the router only; all closed after."""
    sessions: list[zenoh.Session] = []

    def open_as(identity: str) -> zenoh.Session:
        secure = ZenohSecurity(pki.folder, identity, CELL, access_control=False).settings()
        session = zenoh.open(session_config("client", connect=[router], extra=secure))
        sessions.append(session)
        return session

    yield open_as
    for session in sessions:
        session.close()  # type: ignore[no-untyped-call]


class Inbox:
    """Samples a subscriber received (Zenoh's thread appends; the test waits on an event)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._changed:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._changed.notify_all()

    def wait_for(
        self, predicate: Callable[[list[tuple[str, bytes]]], bool], put: Callable[[], None]
    ) -> bool:
        """Repeat ``put`` (routes are declared asynchronously) until ``predicate`` holds."""
        deadline = time.monotonic() + WAIT_S
        with self._changed:
            while not predicate(self.samples):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._lock.release()
                try:
                    put()
                finally:
                    self._lock.acquire()
                self._changed.wait(min(0.1, remaining))
            return True

    def keys(self) -> set[str]:
        with self._lock:
            return {k for k, _ in self.samples}


def state(robot: str, seq: int) -> bytes:
    return json.dumps({"robot": robot, "seq": seq}).encode()


def test_two_robots_behind_the_router_exchange_states(
    client: Callable[[str], zenoh.Session],
) -> None:
    r1, r2, r3 = client("r1"), client("r2"), client("r3")
    inbox = {"r1": Inbox(), "r2": Inbox(), "r3": Inbox()}
    subs = [
        s.declare_subscriber(f"{PREFIX}/robots/*/state", inbox[r])
        for r, s in (("r1", r1), ("r2", r2), ("r3", r3))
    ]
    try:
        key1, key2 = f"{PREFIX}/robots/r1/state", f"{PREFIX}/robots/r2/state"

        def got(key: str) -> Callable[[list[tuple[str, bytes]]], bool]:
            return lambda samples: any(k == key for k, _ in samples)

        assert inbox["r2"].wait_for(got(key1), lambda: r1.put(key1, state("r1", 1)))
        assert inbox["r1"].wait_for(got(key2), lambda: r2.put(key2, state("r2", 1)))
        assert inbox["r3"].wait_for(got(key1), lambda: r1.put(key1, state("r1", 2)))
        # r1 cannot pass for r2: its put on r2's key is dropped at the router. r1's own
        # state after it takes the same path, so once that arrived the forgery would have
        forged = json.dumps({"robot": "r2", "seq": 999}).encode()
        r1.put(key2, forged)
        marker = state("r1", 3)
        for r in ("r2", "r3"):
            assert inbox[r].wait_for(lambda s: (key1, marker) in s, lambda: r1.put(key1, marker))
            assert all(payload != forged for _, payload in inbox[r].samples)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def _replies(session: zenoh.Session, key: str, payload: bytes) -> list[bytes]:
    out = []
    for reply in session.get(key, payload=payload, timeout=2.0):
        if reply.ok is not None:
            out.append(reply.ok.payload.to_bytes())
    return out


def test_an_observer_through_the_router_cannot_dispatch(
    client: Callable[[str], zenoh.Session],
) -> None:
    r1 = client("r1")
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b'{"accepted": true, "job_id": "j", "queued": 0}')

    # the bare key of docs/design.md §8 and the identity-bound one; the cell's rules allow one
    queryables = [
        r1.declare_queryable(f"{PREFIX}/robots/r1/jobs", answer),
        r1.declare_queryable(f"{PREFIX}/robots/r1/jobs/*", answer),
    ]
    try:
        job = b'{"job_id": "j", "pick": "L1", "place": "L2"}'
        op, obs = client("op"), client("obs")
        keys = ("op", "obs")
        # the operator's query is answered (retried while the queryables' routes settle)
        deadline = time.monotonic() + WAIT_S
        answered: list[bytes] = []
        while not answered and time.monotonic() < deadline:
            for key in (f"{PREFIX}/robots/r1/jobs", f"{PREFIX}/robots/r1/jobs/{keys[0]}"):
                answered += _replies(op, key, job)
        assert answered, "the operator got no reply through the router"
        seen = len(asked)
        for key in (f"{PREFIX}/robots/r1/jobs", f"{PREFIX}/robots/r1/jobs/{keys[1]}"):
            assert _replies(obs, key, job) == []
        assert len(asked) == seen  # the query never reached the robot
        # what an observer may do still works through the router: robot states
        inbox = Inbox()
        sub = obs.declare_subscriber(f"{PREFIX}/robots/*/state", inbox)
        try:
            key = f"{PREFIX}/robots/r1/state"
            assert inbox.wait_for(lambda s: bool(s), lambda: r1.put(key, state("r1", 1)))
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        for q in queryables:
            q.undeclare()  # type: ignore[no-untyped-call]


def test_an_operators_estop_through_the_router_reaches_every_robot(
    client: Callable[[str], zenoh.Session],
) -> None:
    robots = {r: client(r) for r in ("r1", "r2", "r3")}
    inboxes = {r: Inbox() for r in robots}
    subs = [s.declare_subscriber(f"{PREFIX}/estop", inboxes[r]) for r, s in robots.items()]
    try:
        op, obs = client("op"), client("obs")
        release = json.dumps({"engage": False, "reason": "observer"}).encode()
        obs.put(f"{PREFIX}/estop", release)  # refused at the router: observers put nothing
        engage = json.dumps({"engage": True, "reason": "door open", "by": "op"}).encode()
        for r, inbox in inboxes.items():
            assert inbox.wait_for(
                lambda s: (f"{PREFIX}/estop", engage) in s,
                lambda: op.put(f"{PREFIX}/estop", engage),
            ), f"{r} never got the operator's e-stop"
        obs.put(f"{PREFIX}/estop", release)
        marker = json.dumps({"engage": True, "reason": "marker", "by": "op"}).encode()
        for inbox in inboxes.values():
            assert inbox.wait_for(
                lambda s: (f"{PREFIX}/estop", marker) in s,
                lambda: op.put(f"{PREFIX}/estop", marker),
            )
            assert all(payload != release for _, payload in inbox.samples)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def test_router_config_refuses_plain_endpoints_and_another_cells_pki(pki: Pki) -> None:
    with pytest.raises(ConfigError, match="TLS only"):
        router_config(CELL, ["tcp/127.0.0.1:7447"], pki_dir=pki.folder)
    with pytest.raises(ConfigError, match="not 'other'"):
        router_config("other", ["tls/127.0.0.1:7447"], pki_dir=pki.folder)
    with pytest.raises(ConfigError, match="no identity 'nobody'"):
        router_config(CELL, ["tls/127.0.0.1:7447"], pki_dir=pki.folder, identity="nobody")
    with pytest.raises(ConfigError, match="at least one listen"):
        router_config(CELL, [], pki_dir=pki.folder)
    doc = router_config(CELL, ["tls/127.0.0.1:7447"], pki_dir=pki.folder, folder_as="/etc/spp/pki")
    assert doc["mode"] == "router"
    assert doc["transport"]["link"]["protocols"] == ["tls"]
    assert doc["access_control"]["default_permission"] == "deny"
    assert doc["transport"]["link"]["tls"]["listen_certificate"] == "/etc/spp/pki/router.pem"


def test_insecure_router_opens_and_a_taken_port_fails(
    new_endpoint: Callable[[], str], capsys: pytest.CaptureFixture[str]
) -> None:
    endpoint = new_endpoint()
    session = open_router(router_config(CELL, [endpoint]))
    try:
        assert main(["router", "--cell", CELL, "--insecure", "--listen", endpoint]) == 1
        assert "cannot open the Zenoh router" in capsys.readouterr().err
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_cli_prints_the_config_and_needs_a_pki(
    pki: Pki, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["router", "--cell", CELL, "--pki", str(pki.folder), "--listen", "tls/0.0.0.0:7447"]
    assert main([*args, "--print-config", "--folder-as", "/etc/spp/pki"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert main(["router", "--cell", CELL]) == 2
    assert "--pki DIR" in capsys.readouterr().err
    assert main(["router", "--cell", CELL, "--insecure", "--pki", str(pki.folder)]) == 2


def test_the_shipped_example_is_what_the_cli_prints() -> None:
    """deploy/zenoh/router.json5 is ``spp router --print-config`` output behind a comment."""
    text = (Path(__file__).parents[2] / "deploy" / "zenoh" / "router.json5").read_text("utf-8")
    body = "\n".join(line for line in text.splitlines() if not line.startswith("//"))
    doc = json.loads(body)
    assert doc["mode"] == "router"
    assert doc["access_control"]["enabled"] is True
    assert doc["transport"]["link"]["tls"]["enable_mtls"] is True
    names = {n for s in doc["access_control"]["subjects"] for n in s["cert_common_names"]}
    # a certificate's common name is the identity's name (with a generation suffix, +N)
    assert {"r1", "r2", "r3", "operator"} <= {re.sub(r"\+\d+$", "", n) for n in names}
    tls = doc["transport"]["link"]["tls"]
    assert tls["listen_certificate"] == "/etc/spp/pki/router.pem"
