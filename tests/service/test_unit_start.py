"""``spp service`` under the shipped unit's sandbox: a read-only install, a writable cache.

The unit (deploy/spp@.service) runs the service with ``ProtectSystem=strict``
and ``ProtectHome=yes`` as user spp: the install tree and the home folder are
read-only to it, and the only writable places are its ``StateDirectory=``
(the journal) and ``CacheDirectory=`` (numba's cache, ``NUMBA_CACHE_DIR``).
The tests emulate that as closely as this machine allows: a private mount
namespace (``unshare -m``) in which the checkout, the virtualenv, the Python
installation and HOME are bind-mounted read-only; the state folder and the
cache are the only writable folders. (An unprivileged user cannot be used
here: the interpreter lives under /root.) systemd is a datagram socket the
test listens on as ``NOTIFY_SOCKET``; the arm is ``spp sim-controller
--link``.

The warm start loads the compiled planner from a cache filled by ``spp
warm-up`` (the install step of deploy/INSTALL.md; kept between runs in the
temporary folder and first seeded with the checkout's own cache, which ``make``
compiled, so that ``spp warm-up`` finds it warm); the cold
start begins with an empty cache and must tell systemd it needs longer
(``EXTEND_TIMEOUT_USEC``) and log ``service.compiling`` while it compiles.
The seconds to READY are printed (``-s``), not asserted.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from spp_service.model.cell import load_cell

ROOT = Path(__file__).resolve().parents[2]
SPP = [sys.executable, "-m", "spp_service.cli.main"]


def _can_unshare() -> bool:
    if shutil.which("unshare") is None:
        return False
    result = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "true"], capture_output=True, check=False
    )
    return result.returncode == 0


pytestmark = pytest.mark.skipif(
    not _can_unshare(), reason="needs unshare -m (a private mount namespace) to emulate the unit"
)

_SANDBOX = """
set -e
for d in "$@"; do
  [ "$d" = "--" ] && break
  mount --bind "$d" "$d"
  mount -o remount,bind,ro "$d"
done
while [ "$1" != "--" ]; do shift; done
shift
exec "$@"
"""


def _read_only_dirs(home: Path) -> list[str]:
    dirs = {str(ROOT), str(Path(sys.prefix).resolve()), str(Path(sys.base_prefix).resolve())}
    dirs.add(str(home))
    return sorted(dirs)


def _env(home: Path, cache: Path, notify: Path) -> dict[str, str]:
    env = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "HOME": str(home),
        "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
        "NUMBA_CACHE_DIR": str(cache),
        "NOTIFY_SOCKET": str(notify),
        "WATCHDOG_USEC": "5000000",  # the unit's WatchdogSec=5s
    }
    return env


def _persistent_cache() -> Path:
    """numba's cache for the warm start, kept between runs (numba re-checks the sources)."""
    key = hashlib.sha1(str(ROOT).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"spp-test-numba-{os.getuid()}-{key}"


@contextlib.contextmanager
def _controller(folder: Path) -> Iterator[Path]:
    cell = load_cell("paper-1.1")
    start = [float(x) for x in np.degrees(cell.spot("r1", "L1"))]
    sim_config = folder / "controller.json"
    sim_config.write_text(json.dumps({"initial_deg": start}))
    link = folder / "tty"
    proc = subprocess.Popen(
        [*SPP, "sim-controller", "--link", str(link), "--config", str(sim_config)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}"},
    )
    try:
        deadline = time.monotonic() + 60
        while not link.exists():  # the emulator makes the link once its pty is open
            assert proc.poll() is None, f"spp sim-controller exited with {proc.returncode}"
            assert time.monotonic() < deadline, "spp sim-controller made no link in 60 s"
            time.sleep(0.02)
        yield link
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _service_config(folder: Path, link: Path, port: int) -> Path:
    state = folder / "state"
    state.mkdir()
    path = folder / "r1.toml"
    path.write_text(
        "\n".join(
            [
                'robot = "r1"',
                f'state_dir = "{state}"',
                "[cell]",
                'name = "unit"',
                "[serial]",
                f'port = "{link}"',
                "[zenoh]",
                f'listen = ["tcp/127.0.0.1:{port}"]',
                "",
            ]
        )
    )
    return path


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class _Systemd:
    """The notify socket, as systemd listens on it: a bound datagram socket."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[str] = []

    def wait_for(self, needle: str, timeout_s: float, proc: subprocess.Popen[bytes]) -> float:
        """Seconds (monotonic) when a message holding ``needle`` came; AssertionError if none."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {needle!r} within {timeout_s} s; got {self.messages}"
            self.sock.settimeout(min(remaining, 1.0))
            try:
                message = self.sock.recv(4096).decode()
            except TimeoutError:
                assert proc.poll() is None, f"spp service exited with {proc.returncode}"
                continue
            self.messages.append(message)
            if needle in message:
                return time.monotonic()

    def close(self) -> None:
        self.sock.close()


def _start(
    folder: Path, cache: Path, broken_stderr: bool = False
) -> tuple[subprocess.Popen[bytes], _Systemd, Path]:
    """Start the sandboxed service; its output goes to the log file, or with
    ``broken_stderr`` into a pipe nobody reads (every write fails with EPIPE)."""
    home = folder / "home"
    home.mkdir()
    systemd = _Systemd(folder / "notify.sock")
    log = folder / "service.log"
    link = folder / "tty"
    config = _service_config(folder, link, _free_port())
    argv = [
        "unshare", "-m", "--propagation", "private", "sh", "-c", _SANDBOX, "sh",
        *_read_only_dirs(home), "--", *SPP, "service", "--config", str(config),
    ]  # fmt: skip
    if broken_stderr:
        read_end, write_end = os.pipe()
        os.close(read_end)
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=write_end,
                stderr=write_end,
                env=_env(home, cache, systemd.path),
            )
        finally:
            os.close(write_end)
        return proc, systemd, log
    with log.open("wb") as out:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=_env(home, cache, systemd.path),
        )
    return proc, systemd, log


def _stop(proc: subprocess.Popen[bytes]) -> int:
    proc.terminate()
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _events(log: Path) -> list[str]:
    out = []
    for line in log.read_text(errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line)["event"])
    return out


def _seed(cache: Path) -> None:
    """Copy the checkout's numba cache (``__pycache__`` beside the sources) into ``cache``.

    numba keeps a ``NUMBA_CACHE_DIR`` entry in ``<folder>_<sha1 of the folder's path>``
    and checks each entry against its source's size and time, so a copy loads
    as its original does; a stale or missing one is compiled by ``spp warm-up``.
    An entry newer here than in the checkout is kept.
    """
    for pycache in (ROOT / "spp_service").rglob("__pycache__"):
        folder = str(pycache.parent)
        entry = cache / f"{pycache.parent.name}_{hashlib.sha1(folder.encode()).hexdigest()}"
        for path in pycache.iterdir():
            copy = entry / path.name
            if path.suffix not in (".nbi", ".nbc"):
                continue
            if not copy.exists() or copy.stat().st_mtime < path.stat().st_mtime:
                entry.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, copy)


def _warm_cache() -> Path:
    """The install step: ``spp warm-up`` into the cache (fast when the cache is warm)."""
    cache = _persistent_cache()
    _seed(cache)
    result = subprocess.run(
        [*SPP, "warm-up", "--json"],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
        env={
            **os.environ,
            "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}",
            "NUMBA_CACHE_DIR": str(cache),
        },
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["cache_dir"] == str(cache)
    return cache


@pytest.mark.timeout(900)  # the first run on a machine compiles the cache (spp warm-up)
def test_the_service_is_ready_under_the_sandbox_with_a_warm_cache(tmp_path: Path) -> None:
    cache = _warm_cache()
    with _controller(tmp_path):
        t0 = time.monotonic()
        proc, systemd, log = _start(tmp_path, cache)
        try:
            ready = systemd.wait_for("READY=1", 120, proc)
            print(f"\nwarm start: READY {ready - t0:.1f} s after spawn")
            assert any(m.startswith("EXTEND_TIMEOUT_USEC=") for m in systemd.messages)
            assert _stop(proc) == 0, log.read_text()[-3000:]
        finally:
            if proc.poll() is None:
                _stop(proc)
            systemd.close()
    events = _events(log)
    assert "service.compiled" in events and "service.stopped" in events, events
    # the sandbox held: nothing was written into the read-only checkout's caches
    assert not (tmp_path / "home" / ".cache").exists()


@pytest.mark.timeout(900)
def test_a_stderr_nobody_reads_does_not_stop_the_service(tmp_path: Path) -> None:
    cache = _warm_cache()
    with _controller(tmp_path):
        proc, systemd, _ = _start(tmp_path, cache, broken_stderr=True)
        try:
            systemd.wait_for("READY=1", 120, proc)
            systemd.wait_for("WATCHDOG=1", 60, proc)  # the tick loop lives on
            assert proc.poll() is None
            assert _stop(proc) == 0
        finally:
            if proc.poll() is None:
                _stop(proc)
            systemd.close()


def _cold_start(tmp_path: Path, until: str) -> tuple[list[str], list[str], float]:
    cache = tmp_path / "cache"
    cache.mkdir()
    with _controller(tmp_path):
        t0 = time.monotonic()
        proc, systemd, log = _start(tmp_path, cache)
        try:
            seen = systemd.wait_for(until, 900, proc)
            if until != "READY=1":  # the first progress: the log says so too
                deadline = time.monotonic() + 60
                while "service.compiling" not in _events(log):
                    assert time.monotonic() < deadline, log.read_text()[-3000:]
                    time.sleep(0.1)
            _stop(proc)
        finally:
            if proc.poll() is None:
                _stop(proc)
            systemd.close()
    return systemd.messages, _events(log), seen - t0


def test_a_cold_start_asks_systemd_for_more_time_and_says_so(tmp_path: Path) -> None:
    messages, events, _ = _cold_start(tmp_path, "compiling the planner (")
    extensions = [m for m in messages if "EXTEND_TIMEOUT_USEC=" in m]
    assert len(extensions) >= 2, messages  # one at the start, one per 5 s of compiling
    assert "READY=1" not in "".join(messages)
    assert "service.compiling" in events


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_cold_start_becomes_ready(tmp_path: Path) -> None:
    messages, events, seconds = _cold_start(tmp_path, "READY=1")
    print(f"\ncold start: READY {seconds:.1f} s after spawn")
    assert "service.compiling" in events and "service.compiled" in events
    assert sum("EXTEND_TIMEOUT_USEC=" in m for m in messages) >= 2
