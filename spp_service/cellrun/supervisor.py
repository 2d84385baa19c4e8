"""Child processes of the simulated cell: start, watch, restart, stop — no orphans.

Every child runs in its own process group (``start_new_session``) so that a
terminal's Ctrl-C reaches only the cell runner, which then stops the children
in order (services first, so they stop their arms; then the controllers), and
so that stopping a child also stops anything it started (``killpg``).
Stopping is SIGTERM, then SIGKILL after a grace period. A child that dies
while the cell runs is restarted when its spec says so (a crashed service
resumes its journal), up to a limit; otherwise, or past the limit, the
supervisor records the failure and the runner ends the run.

Child output (stdout and stderr) goes to a log file per child in the run's
folder; the tail is shown when a child fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from spp_service.errors import ServiceError

_log = structlog.get_logger(__name__)


def _group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, from ``/proc``.

    Orphans are reparented to PID 1, which in a container may never reap them,
    so ``killpg(pgid, 0)`` would see their zombies forever.
    """
    members: list[int] = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone while we looked
        state, pgrp = fields[0], int(fields[3])
        if pgrp == pgid and state not in ("Z", "X"):
            members.append(int(entry.name))
    return members


def spp_command(*args: str) -> list[str]:
    """The argv that runs ``spp ARGS`` with this interpreter (no PATH lookup).

    Through :mod:`spp_service.cellrun.child`, so the child gets SIGTERM if
    this process dies without cleaning up (even by SIGKILL).
    """
    return [sys.executable, "-m", "spp_service.cellrun.child", "--parent", str(os.getpid()), *args]


def log_tail(path: Path, lines: int = 15) -> str:
    """The last lines of a child's log file (empty if it has none)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


@dataclass(frozen=True)
class ChildSpec:
    """How to run one child: ``name`` (e.g. ``service-r1``), argv, log file, restart policy.

    ``restart``: restart it when it exits while the cell runs, at most
    ``max_restarts`` times, after ``restart_delay_s`` seconds.
    """

    name: str
    argv: Sequence[str]
    log: Path
    restart: bool = False
    max_restarts: int = 3
    restart_delay_s: float = 1.0


@dataclass
class Child:
    """A running (or finished) child and its history."""

    spec: ChildSpec
    process: asyncio.subprocess.Process | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.returncode is None


class Supervisor:
    """Starts children and keeps them running until :meth:`stop_all`.

    ``on_exit(child, returncode, restarting)`` is called on the event loop when
    a child exits while the cell runs, ``on_start(child)`` after every start
    (restarts included). ``failed`` is set when a child exits
    and will not be restarted; ``failure`` then says which and why.
    """

    def __init__(
        self,
        on_exit: Callable[[Child, int, bool], None] | None = None,
        env: dict[str, str] | None = None,
        on_start: Callable[[Child], None] | None = None,
    ) -> None:
        self._children: list[Child] = []
        self._watchers: set[asyncio.Task[None]] = set()
        self._stopping = False
        self._on_exit = on_exit
        self._on_start = on_start
        self._env = env
        self.failed = asyncio.Event()
        self.failure: str | None = None

    @property
    def children(self) -> list[Child]:
        return list(self._children)

    def child(self, name: str) -> Child:
        for c in self._children:
            if c.spec.name == name:
                return c
        raise KeyError(name)

    async def _spawn(self, child: Child) -> None:
        spec = child.spec
        spec.log.parent.mkdir(parents=True, exist_ok=True)
        # O_APPEND: a restarted child's output follows the previous run's.
        log = os.open(spec.log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            child.process = await asyncio.create_subprocess_exec(
                *spec.argv,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                start_new_session=True,
                env=self._env,
            )
        except OSError as exc:
            raise ServiceError(f"cannot start {spec.name} ({spec.argv[0]}): {exc}") from exc
        finally:
            os.close(log)
        _log.info("child started", child=spec.name, pid=child.pid)
        if self._on_start is not None:
            self._on_start(child)
        task = asyncio.get_running_loop().create_task(self._watch(child), name=f"watch-{spec.name}")
        self._watchers.add(task)
        task.add_done_callback(self._watchers.discard)

    async def start(self, spec: ChildSpec) -> Child:
        """Start a child; ServiceError if the program cannot be run at all."""
        if self._stopping:
            raise ServiceError(f"cannot start {spec.name}: the cell is stopping")
        child = Child(spec=spec)
        self._children.append(child)
        await self._spawn(child)
        return child

    async def _watch(self, child: Child) -> None:
        process = child.process
        assert process is not None
        code = await process.wait()
        child.exits.append(code)
        if self._stopping:
            return
        restarting = child.spec.restart and child.restarts < child.spec.max_restarts
        _log.info(
            "child exited", child=child.spec.name, pid=process.pid, code=code, restarting=restarting
        )
        if self._on_exit is not None:
            self._on_exit(child, code, restarting)
        if not restarting:
            self.failure = (
                f"{child.spec.name} exited with status {code}"
                + (f" after {child.restarts} restarts" if child.restarts else "")
                + f"; last lines of {child.spec.log}:\n{log_tail(child.spec.log)}"
            )
            self.failed.set()
            return
        await asyncio.sleep(child.spec.restart_delay_s)  # back-off before a restart
        if self._stopping:
            return
        child.restarts += 1
        try:
            await self._spawn(child)
        except ServiceError as exc:
            self.failure = str(exc)
            self.failed.set()

    async def _stop_one(self, child: Child, grace_s: float) -> None:
        process = child.process
        if process is None or process.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        try:
            await asyncio.wait_for(process.wait(), grace_s)
        except TimeoutError:
            _log.warning("child ignored SIGTERM, killing", child=child.spec.name, pid=process.pid)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            await process.wait()
        # Anything the child left in its group goes too, and is gone when we return.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)
        for _ in range(200):  # up to 2 s; a dying orphan gives no event we could await
            if not _group_members(process.pid):
                break
            await asyncio.sleep(0.01)

    async def stop_all(self, grace_s: float = 5.0, groups: Sequence[Sequence[str]] = ()) -> None:
        """Stop every child: SIGTERM, SIGKILL after ``grace_s``; idempotent.

        ``groups`` gives the order: name prefixes stopped one group after the
        other (e.g. services before controllers); children in no group go last.
        Children of one group stop concurrently.
        """
        self._stopping = True
        remaining = list(reversed(self._children))
        for prefixes in (*groups, ("",)):
            batch = [c for c in remaining if c.spec.name.startswith(tuple(prefixes))]
            remaining = [c for c in remaining if c not in batch]
            await asyncio.gather(*(self._stop_one(c, grace_s) for c in batch))
        # Watchers have recorded the exits; one may still sit in a restart delay.
        for task in list(self._watchers):
            task.cancel()
        if self._watchers:
            await asyncio.gather(*self._watchers, return_exceptions=True)

    def kill_all_now(self) -> None:
        """Last resort (interpreter exit): SIGKILL every child group still there."""
        for child in self._children:
            if child.process is not None and child.process.returncode is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(child.process.pid, signal.SIGKILL)
