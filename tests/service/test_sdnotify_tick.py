"""sd_notify over a real unix datagram socket; the absolute-deadline tick clock."""

from __future__ import annotations

import itertools
import socket
from pathlib import Path

import pytest

from spp_service.service.sdnotify import Notifier, watchdog_interval_s
from spp_service.service.tick import TickClock


def test_notify_sends_datagrams(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(str(path))
        server.settimeout(5)
        with Notifier(str(path)) as notifier:
            assert notifier.enabled
            assert notifier.ready("up")
            assert server.recv(4096) == b"READY=1\nSTATUS=up"
            assert notifier.watchdog()
            assert server.recv(4096) == b"WATCHDOG=1"
            assert notifier.status("a\nb")
            assert server.recv(4096) == b"STATUS=a b"
        assert not notifier.notify("READY=1")  # closed: no-op


def test_notify_without_socket_is_noop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    with Notifier() as notifier:
        assert not notifier.enabled
        assert not notifier.ready()
    monkeypatch.setenv("WATCHDOG_USEC", "4000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert watchdog_interval_s() is None


def test_notify_to_missing_socket_does_not_raise(tmp_path: Path) -> None:
    with Notifier(str(tmp_path / "gone.sock")) as notifier:
        assert notifier.enabled
        assert not notifier.ready()


class FakeTime:
    """A monotonic clock that moves only when slept on or worked on."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.now += seconds

    def work(self, seconds: float) -> None:
        self.now += seconds


async def test_tick_deadlines_stay_on_the_grid_whatever_the_work() -> None:
    time = FakeTime()
    clock = TickClock(0.2, time=time, sleep=time.sleep)
    first = await clock.wait()
    assert first == 1000.0 and clock.deadline == pytest.approx(1000.2)
    deadlines = [first]
    for work in (0.05, 0.15, 0.0, 0.199):  # all shorter than a period: no drift
        time.work(work)
        clock.record_compute(work)
        deadlines.append(await clock.wait())
    assert deadlines == pytest.approx([1000.0 + 0.2 * k for k in range(5)], abs=1e-9)
    assert clock.overruns == 0 and clock.skipped == 0
    stats = clock.stats()
    assert stats.ticks == 5 and stats.jitter_us_p99 == pytest.approx(0.0, abs=1e-3)
    assert stats.compute_us_max == pytest.approx(0.199e6)


async def test_an_overrun_starts_the_next_tick_at_once_and_skips_what_it_missed() -> None:
    time = FakeTime()
    clock = TickClock(0.2, time=time, sleep=time.sleep)
    await clock.wait()
    time.work(0.25)  # late by 0.05 s: the next tick at once, nothing skipped
    late = await clock.wait()
    assert late == pytest.approx(1000.2) and time.now == pytest.approx(1000.25)
    assert (clock.overruns, clock.skipped) == (1, 0)
    time.work(0.7)  # 0.55 s after the deadline 1000.4: it and 1000.6 are skipped,
    skipped = await clock.wait()  # and the tick of 1000.8 runs at once
    assert (clock.overruns, clock.skipped) == (2, 2)
    assert skipped == pytest.approx(1000.8) and time.now == pytest.approx(1000.95)
    assert await clock.wait() == pytest.approx(1001.0)  # back on the grid, on time
    assert time.now == pytest.approx(1001.0)
    stats = clock.stats()
    assert stats.ticks == 4 and stats.overruns == 2


async def test_the_loop_clock_ticks_on_its_grid() -> None:
    """The default time and sleep: the running loop's (a loaded machine may skip, not drift)."""
    period = 0.02
    clock = TickClock(period)
    first = await clock.wait()
    deadlines = [first] + [await clock.wait() for _ in range(3)]
    steps = [(b - a) / period for a, b in itertools.pairwise(deadlines)]
    assert all(step >= 1 - 1e-9 and abs(step - round(step)) < 1e-6 for step in steps)
    with pytest.raises(ValueError, match="period_s"):
        TickClock(0.0)
