"""Process supervision: restart on crash, ordered stop, no orphans (real subprocesses)."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
import time
from pathlib import Path

from spp_service.cellrun.supervisor import ChildSpec, Supervisor

# A child that starts a grandchild in its own process group and then waits:
# stopping the child must take the grandchild with it.
_PARENT = (
    "import subprocess, sys, time\n"
    "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
    "print(p.pid, flush=True)\n"
    "time.sleep(600)\n"
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purpose (its parent has not reaped it yet).
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _first_line(log: Path, timeout_s: float = 20.0) -> str:
    """The child's first output line (blocking; run it in a thread)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = log.read_text() if log.exists() else ""
        if "\n" in text:
            return text.split("\n")[0]
        time.sleep(0.02)  # a file has no cheap change event
    raise TimeoutError(f"no output in {log}")


async def test_stop_all_takes_grandchildren(tmp_path: Path) -> None:
    sup = Supervisor()
    log = tmp_path / "parent.log"
    child = await sup.start(ChildSpec(name="parent", argv=[sys.executable, "-c", _PARENT], log=log))
    grandchild = int(await asyncio.to_thread(_first_line, log))
    assert child.pid is not None and _alive(child.pid) and _alive(grandchild)
    await sup.stop_all(grace_s=5.0)
    assert not child.running
    assert not _alive(grandchild)
    assert not sup.failed.is_set()


async def test_crashed_child_is_restarted_then_given_up(tmp_path: Path) -> None:
    exits: list[tuple[str, int, bool]] = []
    starts: asyncio.Queue[int | None] = asyncio.Queue()
    sup = Supervisor(
        on_exit=lambda c, code, again: exits.append((c.spec.name, code, again)),
        on_start=lambda c: starts.put_nowait(c.pid),
    )
    spec = ChildSpec(
        name="sleeper",
        argv=[sys.executable, "-c", "import time; time.sleep(600)"],
        log=tmp_path / "sleeper.log",
        restart=True,
        max_restarts=1,
        restart_delay_s=0.05,
    )
    child = await sup.start(spec)
    first = await starts.get()
    assert first is not None and first == child.pid
    os.kill(first, signal.SIGKILL)
    second_start = await asyncio.wait_for(starts.get(), 10)
    assert second_start == child.pid and child.pid != first and child.restarts == 1
    assert exits == [("sleeper", -signal.SIGKILL, True)]
    second = child.pid
    assert second is not None
    os.kill(second, signal.SIGKILL)
    await asyncio.wait_for(sup.failed.wait(), 10)
    assert (
        sup.failure is not None and "sleeper exited with status -9 after 1 restarts" in sup.failure
    )
    await sup.stop_all()


_TRAP = (
    "import signal, sys, time\n"
    "def stop(*_):\n"
    "    time.sleep(0.3)\n"
    "    with open(sys.argv[1], 'a') as f:\n"
    "        f.write(sys.argv[2] + '\\n')\n"
    "    sys.exit(0)\n"
    "signal.signal(signal.SIGTERM, stop)\n"
    "print('ready', flush=True)\n"
    "time.sleep(600)\n"
)


async def test_stop_order_by_groups(tmp_path: Path) -> None:
    sup = Supervisor()
    record = tmp_path / "order.txt"
    children = []
    for name in ("controller-a", "service-a", "service-b"):
        log = tmp_path / f"{name}.log"
        spec = ChildSpec(name=name, argv=[sys.executable, "-c", _TRAP, str(record), name], log=log)
        children.append(await sup.start(spec))
        assert await asyncio.to_thread(_first_line, log) == "ready"  # SIGTERM handler is set
    await sup.stop_all(groups=[("service-",), ("controller-",)])
    assert all(not c.running and c.exits == [0] for c in children)
    lines = record.read_text().split()
    assert sorted(lines[:2]) == ["service-a", "service-b"] and lines[2] == "controller-a"
