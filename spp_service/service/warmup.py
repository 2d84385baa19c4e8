"""The planner's compiled code when a service starts: a cache it can write, and a warm-up.

numba compiles the hot path (:mod:`spp_service.model.compiled`) on first
use and keeps the machine code in an on-disk cache; with no writable cache
it refuses at import (``cannot cache function ...: no locator available``).
A robot PC's install is read-only to the service (systemd's
``ProtectSystem=strict``, ``User=spp``), so :func:`choose_cache_dir` picks,
before numba is imported:

1. ``$NUMBA_CACHE_DIR`` when set (the shipped unit sets it to
   ``/var/cache/spp/numba``, its ``CacheDirectory=spp``);
2. else ``$CACHE_DIRECTORY/numba`` (systemd sets ``CACHE_DIRECTORY`` for a
   unit with ``CacheDirectory=``);
3. else numba's own choice (next to the sources, or ``~/.cache/numba``) when
   that is writable;
4. else a folder in the temporary directory, compiled again after every
   reboot (:attr:`CacheChoice.durable` is False: say so).

:func:`warm_up` then compiles, or loads from the cache, every entry point a
service runs (:func:`spp_service.planner.static_run.warm_up`) and, with
``simulator``, the simulator's own kernels too
(:func:`spp_service.sim.simulation.warm_up`: ``spp warm-up``, ``spp
reproduce``, the EPF stage), in a thread, calling back every few seconds
while it is not done: a cold cache takes 30-120 s of CPU (the simulator as
much again), a warm one about a second or two. :func:`warm_part` is one part
of that, for a build that compiles the parts side by side (the Makefile).
"""

from __future__ import annotations

import importlib.util
import os
import tempfile
import threading
import time
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from pathlib import Path

#: numba's own environment variable for the cache's folder.
CACHE_ENV = "NUMBA_CACHE_DIR"
#: What systemd sets for a unit with ``CacheDirectory=`` (colon-separated folders).
SYSTEMD_CACHE_ENV = "CACHE_DIRECTORY"
#: How :func:`choose_cache_dir` chose a ``NUMBA_CACHE_DIR`` it set (children inherit both).
CHOICE_ENV = "SPP_COMPILE_CACHE"


@dataclass(frozen=True)
class CacheChoice:
    """Where numba caches: ``folder`` (None: numba's default), how it was chosen, durable or not."""

    folder: str | None
    source: str  #: "NUMBA_CACHE_DIR", "CACHE_DIRECTORY", "numba default" or "temporary"
    durable: bool


def _writable(path: Path) -> bool:
    """Whether ``path`` could be created or written by this user (nearest existing parent)."""
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate.is_dir() and os.access(candidate, os.W_OK | os.X_OK)
    return False


def _numba_default_writable() -> bool:
    spec = importlib.util.find_spec("spp_service")
    origin = spec.origin if spec is not None else None
    if origin is not None and _writable(Path(origin).parent / "model" / "__pycache__"):
        return True
    home = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return _writable(Path(home) / "numba")


def choose_cache_dir(environ: MutableMapping[str, str] | None = None) -> CacheChoice:
    """Pick numba's cache folder and set ``NUMBA_CACHE_DIR`` in ``environ`` when needed.

    Call before anything imports numba (numba reads the variable at import).
    ``environ`` defaults to ``os.environ``. Never raises: at worst the cache
    is a temporary folder.
    """
    env = os.environ if environ is None else environ
    given = env.get(CACHE_ENV)
    if given:
        source = env.get(CHOICE_ENV, CACHE_ENV)
        return CacheChoice(given, source, durable=source != "temporary")
    systemd = env.get(SYSTEMD_CACHE_ENV)
    if systemd:
        folder = str(Path(systemd.split(":")[0]) / "numba")
        env[CACHE_ENV], env[CHOICE_ENV] = folder, SYSTEMD_CACHE_ENV
        return CacheChoice(folder, SYSTEMD_CACHE_ENV, durable=True)
    if _numba_default_writable():
        return CacheChoice(None, "numba default", durable=True)
    folder = str(Path(tempfile.gettempdir()) / f"spp-numba-{os.getuid()}")
    env[CACHE_ENV], env[CHOICE_ENV] = folder, "temporary"
    return CacheChoice(folder, "temporary", durable=False)


#: The parts :func:`warm_part` compiles: the planner's two (``static_run.WARM_UP_PARTS``)
#: and the simulator's.
PARTS = ("evaluation", "step", "simulator")


def warm_part(part: str) -> None:
    """Compile (or load from the cache) one of :data:`PARTS`; ValueError for another name.

    ``"simulator"`` compiles the planner's step first (its kernels call it).
    """
    from spp_service.planner import static_run

    if part not in PARTS:
        raise ValueError(f"warm-up part must be one of {PARTS}, got {part!r}")
    if part != "simulator":
        static_run.warm_up([part])
        return
    from spp_service.sim import simulation

    static_run.warm_up(["step"])
    simulation.warm_up()


def warm_up(
    on_progress: Callable[[float], None] | None = None,
    every_s: float = 5.0,
    simulator: bool = False,
) -> float:
    """Compile (or load from the cache) what a service runs; the seconds it took.

    ``on_progress(elapsed_s)`` is called from the calling thread every
    ``every_s`` seconds while the compilation runs (a systemd
    ``EXTEND_TIMEOUT_USEC``, a log line, a progress bar). ``simulator``: the
    simulator's kernels too (:func:`warm_part`). Re-raises what the
    compilation raised.
    """
    from spp_service.planner import static_run

    failure: list[BaseException] = []
    done = threading.Event()

    def compile_all() -> None:
        try:
            static_run.warm_up()
            if simulator:
                warm_part("simulator")
        except BaseException as exc:  # handed to the caller's thread below
            failure.append(exc)
        finally:
            done.set()

    start = time.monotonic()
    worker = threading.Thread(target=compile_all, name="spp-warm-up", daemon=True)
    worker.start()
    while not done.wait(every_s):
        if on_progress is not None:
            on_progress(time.monotonic() - start)
    worker.join()
    if failure:
        raise failure[0]
    return time.monotonic() - start
