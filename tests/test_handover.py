"""Work handed from other threads to the loop: every call, in order, one wake-up at a time."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import pytest

from spp_service.handover import LoopHandOver, OneWake


class _Counting:
    """The loop's ``call_soon_threadsafe``, counted (each call is a byte in its self-pipe)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.calls = 0
        self._real = loop.call_soon_threadsafe

    def __enter__(self) -> _Counting:
        def counting(callback: Any, *args: Any) -> Any:
            self.calls += 1
            return self._real(callback, *args)

        self.loop.call_soon_threadsafe = counting  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe = self._real  # type: ignore[method-assign]


async def test_pokes_before_the_callback_ran_wake_it_once() -> None:
    loop = asyncio.get_running_loop()
    ran: list[int] = []
    with _Counting(loop) as counted:
        wake = OneWake(loop, lambda: ran.append(1))
        poker = threading.Thread(target=lambda: [wake.poke() for _ in range(3000)])
        poker.start()
        poker.join()
        assert counted.calls == 1
        await asyncio.sleep(0)
        assert ran == [1]
        wake.poke()  # after it ran: the next poke schedules the next run
        await asyncio.sleep(0)
        assert ran == [1, 1] and counted.calls == 2


async def test_every_call_runs_in_order_on_the_loop() -> None:
    loop = asyncio.get_running_loop()
    seen: list[tuple[str, int]] = []
    on_loop: list[bool] = []
    hand = LoopHandOver(loop)

    def take(name: str, i: int) -> None:
        on_loop.append(threading.current_thread() is threading.main_thread())
        seen.append((name, i))

    with _Counting(loop) as counted:
        producers = [
            threading.Thread(target=lambda n=n: [hand.put(take, n, i) for i in range(500)])
            for n in ("a", "b")
        ]
        for p in producers:
            p.start()
        for p in producers:
            p.join()
        assert counted.calls == 1  # the loop ran nothing meanwhile
        await asyncio.sleep(0)
    assert len(seen) == 1000 and all(on_loop)
    for name in ("a", "b"):
        assert [i for n, i in seen if n == name] == list(range(500))


async def test_a_failing_call_is_reported_and_the_next_ones_run() -> None:
    loop = asyncio.get_running_loop()
    reported: list[dict[str, Any]] = []
    loop.set_exception_handler(lambda _loop, context: reported.append(context))
    try:
        seen: list[int] = []
        hand = LoopHandOver(loop)

        def boom() -> None:
            raise ValueError("a malformed message")

        hand.put(seen.append, 1)
        hand.put(boom)
        hand.put(seen.append, 2)
        await asyncio.sleep(0)
    finally:
        loop.set_exception_handler(None)
    assert seen == [1, 2]
    assert isinstance(reported[0]["exception"], ValueError)


def test_a_poke_after_the_loop_closed_is_harmless() -> None:
    loop = asyncio.new_event_loop()
    loop.close()
    wake = OneWake(loop, lambda: pytest.fail("a closed loop runs nothing"))
    wake.poke()
    wake.poke()
