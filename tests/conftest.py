"""Suite-wide fixtures: free loopback endpoints; every test must leave no threads or ptys behind.

``no_leaked_tasks`` is there for the folders whose tests are all asyncio
(they make it autouse in their own conftest). Module-scoped fixtures that
need a port call :func:`spp_service.cellrun.layout.free_tcp_ports` directly.
"""

from __future__ import annotations

import asyncio
import hashlib
import importlib.metadata
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import settings

from spp_service.cellrun.layout import free_tcp_ports

# No time limit per example: on a loaded machine a deadline is a timing
# assertion that fails for reasons the code under test has nothing to do with.
settings.register_profile("spp", deadline=None)
settings.load_profile("spp")


ROOT = Path(__file__).resolve().parents[1]

#: One part compiled per process, as the Makefile's step does (the simulator's kernels
#: after the planner's step part: the two processes take about as long).
_WARM_UP = (
    "from spp_service.service import warmup; warmup.warm_part({part!r}); "
    "{part!r} == 'step' and warmup.warm_part('simulator')"
)
#: pytest's cache entry: :func:`_compiled_key` when the planner was last compiled or loaded.
_COMPILED_KEY = "spp/compiled-planner"


def _compiled_key() -> str:
    """What numba's cache of this checkout depends on, cheaply (no numba import): the
    interpreter, numba's version, ``NUMBA_CACHE_DIR``, every source file's stamp (numba
    keys its entries on the source file's modification time and size) and the names of
    the planner's cache index files (a removed cache is a cold one)."""
    digest = hashlib.sha256()
    try:
        numba_version = importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        numba_version = "none"
    digest.update(f"{sys.version}|{numba_version}|{os.environ.get('NUMBA_CACHE_DIR')}".encode())
    for path in sorted((ROOT / "spp_service").rglob("*.py")):
        stat = path.stat()
        digest.update(f"{path.relative_to(ROOT)}:{stat.st_mtime_ns}:{stat.st_size}\n".encode())
    for folder in ("model", "planner"):
        names = sorted(
            p.name for p in (ROOT / "spp_service" / folder / "__pycache__").glob("*.nbi")
        )
        digest.update(",".join(names).encode())
    return digest.hexdigest()


def pytest_sessionstart(session: pytest.Session) -> None:
    """With pytest-xdist: compile the planner into numba's cache once, before the workers start.

    numba caches next to the sources (``__pycache__``), so a checkout whose
    cache is cold (a new clone, an edit of a compiled module) would otherwise
    be compiled by every worker and every service process the tests start at
    the same time: 30 s of CPU each. The two parts compile side by side (as
    ``make .venv/.compiled`` does); a warm cache loads in a second or two.
    This hook runs before xdist's own (``trylast``), which starts the workers.
    Skipped when nothing numba's cache depends on changed since the last time
    (:func:`_compiled_key`, kept in pytest's cache): a warm cache is loaded by
    each process that needs it anyway.
    """
    config = session.config
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    cache = getattr(config, "cache", None)  # None under -p no:cacheprovider
    if cache is not None and cache.get(_COMPILED_KEY, None) == _compiled_key():
        return
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), str(ROOT / "drivers"), *filter(None, [env.get("PYTHONPATH")])]
    )
    parts = ("evaluation", "step")
    procs = [
        subprocess.Popen([sys.executable, "-c", _WARM_UP.format(part=part)], env=env, cwd=ROOT)
        for part in parts
    ]
    failed = [part for part, proc in zip(parts, procs, strict=True) if proc.wait() != 0]
    if failed:
        raise pytest.UsageError(f"the planner's {', '.join(failed)} part did not compile")
    if cache is not None:
        cache.set(_COMPILED_KEY, _compiled_key())


# The longest files (their tests' summed durations: cells, services, a browser,
# whole simulations), longest first: run first (`make test` runs files on four
# workers in collection order), they do not end the run alone while the other
# workers sit idle.
_LONG_FILES = (
    "console/test_console_browser.py",
    "contract/test_zenoh_contract.py",
    "security/test_secured_cell.py",
    "cellrun/test_cell_run.py",
    "ops/test_ops_cell.py",
    "sim/test_reproduce_cli.py",
    "deploy/test_documented_commands.py",
    "scorbot_acl/test_faults.py",
    "service/test_service.py",
    "service/test_unit_start.py",
    "scale/test_router_cell.py",
    "cellrun/test_cell_cli.py",
    "offline/test_optimize_sim.py",
    "security/test_live_topologies.py",
    "cellrun/test_cell_router.py",
    "scorbot_acl/test_cli.py",
    "service/test_safety.py",
    "planner/test_compiled.py",
    "planner/test_backends_simulation.py",
    "recording/test_live_record.py",
    "console/test_console_replay.py",
    "sim/test_simulation_speed.py",
    "contract/test_acl_contract.py",
    "scorbot_acl/test_safety.py",
    "offline/test_sweep.py",
    "offline/test_executor.py",
    "service/test_log_format.py",
    "offline/test_problem1.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The long files first, in :data:`_LONG_FILES` order; the rest as collected."""

    def rank(item: pytest.Item) -> int:
        path = item.path.as_posix()
        for i, name in enumerate(_LONG_FILES):
            if path.endswith(f"/tests/{name}"):
                return i
        return len(_LONG_FILES)

    items.sort(key=rank)  # stable: a file's own tests keep their order


@pytest.fixture
def new_endpoint() -> Callable[[], str]:
    """Factory of tcp endpoints on 127.0.0.1 whose port was free a moment ago."""
    return lambda: f"tcp/127.0.0.1:{free_tcp_ports(1)[0]}"


@pytest.fixture
def endpoint(new_endpoint: Callable[[], str]) -> str:
    """A tcp endpoint on 127.0.0.1 whose port was free a moment ago."""
    return new_endpoint()


@pytest.fixture
def ctrl_c() -> Iterator[None]:
    """SIGINT acts as a terminal's Ctrl-C does: KeyboardInterrupt here, the default in children.

    A suite started as a background job of a non-interactive shell inherits
    SIGINT ignored, and so would every child it starts; the tests of Ctrl-C
    put the interpreter's own handler back for their duration.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


# Threads that libraries start once per process and keep (not leaks of a test).
_LONG_LIVED_PREFIXES = ("asyncio_", "ThreadPoolExecutor", "Dask", "Profile", "AsyncProcess")


def _own_threads() -> set[threading.Thread]:
    return {
        t
        for t in threading.enumerate()
        if t is not threading.main_thread() and not t.name.startswith(_LONG_LIVED_PREFIXES)
    }


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a thread of its own running (after a grace period)."""
    before = _own_threads()
    yield
    deadline = time.monotonic() + 5.0
    leaked = _own_threads() - before
    while leaked and time.monotonic() < deadline:
        time.sleep(0.05)
        leaked = {t for t in leaked if t.is_alive()}
    assert not leaked, f"test leaked threads: {sorted(t.name for t in leaked)}"


def _pty_fds() -> set[int]:
    fds = set()
    for name in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue
        if target.startswith(("/dev/pts/", "/dev/ptmx")):
            fds.add(int(name))
    return fds


@pytest.fixture(autouse=True)
def no_leaked_ptys() -> Iterator[None]:
    """Fail a test that leaves a pty (master or slave) open."""
    before = _pty_fds()
    yield
    leaked = _pty_fds() - before
    assert not leaked, f"test leaked pty file descriptors: {sorted(leaked)}"


@pytest.fixture
async def no_leaked_tasks() -> AsyncIterator[None]:
    """Fail a test that leaves an asyncio task running."""
    before = asyncio.all_tasks()
    yield
    await asyncio.sleep(0)
    me = asyncio.current_task()  # teardown may run in another task than set-up
    leaked = [t for t in asyncio.all_tasks() - before - {me} if not t.done()]
    for task in leaked:
        task.cancel()
    assert not leaked, f"test leaked tasks: {[t.get_name() for t in leaked]}"
