"""A request flood stops at the Zenoh bridge: over-rate requests are refused ``busy`` on
Zenoh's thread without reaching the loop, and the loop's replies go out on the bridge's
reply thread (a reply to a congested querier waits there, not on the loop)."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Awaitable, Callable

import zenoh

from spp_service.service.config import ZenohConfig
from spp_service.service.intake import RATE_BURST, RATE_PER_S
from spp_service.service.zenoh_bridge import (
    Admission,
    BridgeHandlers,
    Replier,
    Request,
    ZenohBridge,
)
from spp_service.wire import messages as m


def test_admission_is_a_bucket_per_verb_and_identity() -> None:
    now = [0.0]
    admission = Admission(rate_per_s=10.0, burst=3.0, clock=lambda: now[0])
    assert [admission.admit("jobs", "a") for _ in range(3)] == [None, None, None]
    wait = admission.admit("jobs", "a")
    assert wait == 0.1  # a token every 0.1 s
    assert admission.admit("status", "a") is None  # another verb, another bucket
    assert admission.admit("jobs", "b") is None  # another identity, another bucket
    assert admission.admit("cancel", "a") is None  # verbs not listed always pass
    now[0] = 0.1
    assert admission.admit("jobs", "a") is None
    assert admission.admit("jobs", "a") is not None


def test_the_default_admission_is_the_intakes_own_rate() -> None:
    now = [0.0]
    admission = Admission(clock=lambda: now[0])
    passed = sum(admission.admit("jobs", "x") is None for _ in range(int(RATE_BURST) + 50))
    assert passed == int(RATE_BURST)
    now[0] = 1.0
    passed = sum(admission.admit("jobs", "x") is None for _ in range(int(RATE_PER_S) + 50))
    assert passed == int(RATE_PER_S)


def test_the_replier_sends_in_order_on_its_own_thread_and_finishes_at_close() -> None:
    replier = Replier()
    ran: list[tuple[int, str]] = []

    def note(i: int) -> Callable[[], None]:
        return lambda: ran.append((i, threading.current_thread().name))

    def fail() -> None:
        raise RuntimeError("a reply that failed")

    for i in range(5):
        replier.send(note(i))
    replier.send(fail)  # a failing send does not end the thread
    replier.send(note(5))
    replier.close(10.0)
    assert ran == [(i, "spp-replies") for i in range(6)]
    replier.send(note(6))  # after close: inline
    assert ran[-1] == (6, threading.current_thread().name)


async def test_over_rate_requests_are_refused_busy_without_reaching_the_loop(
    endpoint: str,
    peer_config: Callable[[list[str], list[str]], ZenohConfig],
    client: Callable[[str], Awaitable[zenoh.Session]],
) -> None:
    loop_thread = threading.get_ident()
    handled: list[str] = []
    reply_threads: set[str] = set()

    def jobs(request: Request) -> None:
        assert threading.get_ident() == loop_thread
        handled.append(request.identity)
        assert request.sender is not None  # the loop's reply goes to the reply thread

        def send(fn: Callable[[], None]) -> None:
            def wrapped() -> None:
                reply_threads.add(threading.current_thread().name)
                fn()

            assert sender is not None
            sender(wrapped)

        sender = request.sender
        request.sender = send
        request.reply(m.encode(m.JobAccepted(job_id="j1", queued=0)))
        assert request.answered

    handlers = BridgeHandlers(
        peer_state=lambda r, p, t: None,
        liveliness=lambda r, a: None,
        estop=lambda p: None,
        jobs=jobs,
        status=lambda r: r.reply(b"{}"),
    )
    async with ZenohBridge(peer_config([endpoint], []), "t", "r1", handlers) as bridge:
        bridge.admission = Admission(rate_per_s=1.0, burst=5.0, clock=lambda: 0.0)
        session = await client(endpoint)

        def flood(identity: str, n: int) -> list[str]:
            key = m.request_key("t", "r1", "jobs", identity)
            codes: list[str] = []
            for _ in range(n):
                for reply in session.get(key, payload=b"{}", timeout=10.0):
                    if reply.ok is not None:
                        codes.append("ok")
                    else:
                        assert reply.err is not None
                        codes.append(json.loads(reply.err.payload.to_bytes())["error"])
            return codes

        codes = await asyncio.to_thread(flood, "alice", 12)
        assert codes == ["ok"] * 5 + ["busy"] * 7
        assert handled == ["alice"] * 5 and bridge.refused_busy == 7
        assert await asyncio.to_thread(flood, "bob", 2) == ["ok", "ok"]  # bob's own bucket
        assert reply_threads == {"spp-replies"}
