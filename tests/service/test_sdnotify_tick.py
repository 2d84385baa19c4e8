"""sd_notify over a real unix datagram socket; the absolute-deadline tick clock."""

from __future__ import annotations

import asyncio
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


async def test_tick_deadlines_stay_on_grid_and_overruns_are_counted() -> None:
    period = 0.05
    clock = TickClock(period)
    first = await clock.wait()
    deadlines = [first]
    for _ in range(3):
        deadlines.append(await clock.wait())
    # on the grid t0 + k * period, rising (a loaded machine may skip some, never drift)
    steps = [(b - a) / period for a, b in itertools.pairwise(deadlines)]
    assert all(step >= 1 - 1e-9 and abs(step - round(step)) < 1e-6 for step in steps)
    overruns = clock.overruns
    # work that takes more than three periods: an overrun, missed deadlines skipped
    await asyncio.sleep(3.5 * period)
    clock.record_compute(3.5 * period)
    late = await clock.wait()
    assert clock.overruns == overruns + 1 and clock.skipped >= 2
    assert abs((late - first) / period - round((late - first) / period)) < 1e-6
    stats = clock.stats()
    assert stats.ticks == 5 and stats.overruns == clock.overruns
    assert stats.compute_us_max == pytest.approx(3.5 * period * 1e6)
    with pytest.raises(ValueError, match="period_s"):
        TickClock(0.0)
