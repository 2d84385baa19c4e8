"""``spp service --config FILE``: run one robot's live service (docs/design.md §9).

In order, before anything opens: the config is read and validated, then the
preflight (:func:`spp_service.service.preflight.preflight`, the checks ``spp
config check`` runs: cell, strategy table, Δ and h, serial settings and
device, PKI folder and identity) — a refusal exits 2 naming every field;
then numba's cache is chosen (:func:`spp_service.service.warmup.choose_cache_dir`:
``$NUMBA_CACHE_DIR``, systemd's ``$CACHE_DIRECTORY``, …) and the planner
compiled or loaded from it, with ``EXTEND_TIMEOUT_USEC`` to systemd and a
log line every 5 s while that takes (``service.compiling`` once a kernel had
to be compiled, a cold cache: 30-120 s; ``service.loading`` while all came
from the cache, a second or two unless the machine is loaded), and
``service.compiled`` at the end with the kernels loaded and compiled (numba's
cache hits and misses); only then the service is built and run
(READY=1 once the arm and Zenoh are up). SIGTERM and SIGINT stop the arm,
close Zenoh and the serial line in reverse order, and exit 0. Logs are
structlog lines on stderr (``--log-format``; JSON, or journald's ``<N>``
prefixes under systemd).
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import TYPE_CHECKING, Any

import structlog

from spp_service.cli.common import configure_logging, fail, log_format
from spp_service.cli.progress import progress
from spp_service.errors import ConfigError, SppError

if TYPE_CHECKING:
    from spp_service.service.app import Service

log = structlog.get_logger(__name__)

#: How often a compiling start-up says it is alive, s (log line, systemd extension).
PROGRESS_EVERY_S = 5.0
#: How far each ``EXTEND_TIMEOUT_USEC`` pushes systemd's start timeout, s.
EXTEND_S = 30.0
#: How long one thread keeps the interpreter while another waits for it, s (Python's
#: default is 0.005): an e-stop arriving on a Zenoh thread, and the hand-over to the
#: loop that writes the abort, each wait at most about this long for a busy loop.
SWITCH_INTERVAL_S = 0.001


async def _serve(service: Service) -> int:
    loop = asyncio.get_running_loop()
    signals = (signal.SIGTERM, signal.SIGINT)
    for sig in signals:
        loop.add_signal_handler(sig, service.request_stop)
    try:
        await service.run()
    except SppError as exc:
        log.error("service.failed", error=str(exc))
        return 1
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)
    log.info("service.stopped")
    return 0


def _kernels_so_far() -> tuple[int, int]:
    """(loaded, compiled) kernels so far, (0, 0) while the warm-up thread still imports them.

    Never imports: the progress callback must not wait on the module lock of an
    import the warm-up thread is doing (it would stop the EXTEND_TIMEOUT_USEC)."""
    module = sys.modules.get("spp_service.planner.static_run")
    counts = getattr(module, "kernel_counts", None)  # defined once its imports are done
    if counts is None:
        return 0, 0
    loaded, compiled = counts()
    return int(loaded), int(compiled)


def compile_planner(quiet: bool = False) -> float:
    """Choose numba's cache and compile (or load) the planner, saying so; the seconds taken.

    Under systemd each 5 s of warm-up sends ``EXTEND_TIMEOUT_USEC`` (30 s)
    and a STATUS line, and logs ``service.compiling`` once a kernel had to be
    compiled (numba's cache had none for it) or ``service.loading`` while every
    kernel so far came from the cache; on a terminal a bar shows the time. At
    the end ``service.compiled`` says how many kernels were loaded and compiled.
    Call before anything imports numba.
    """
    from spp_service.service.sdnotify import Notifier
    from spp_service.service.warmup import choose_cache_dir, warm_up

    cache = choose_cache_dir()
    log.info("service.compile_cache", folder=cache.folder, source=cache.source)
    if not cache.durable:
        log.warning(
            "service.compile_cache_temporary",
            folder=cache.folder,
            hint="no writable compile cache: the planner compiles again after every reboot; "
            "give the unit CacheDirectory=spp and NUMBA_CACHE_DIR (deploy/spp@.service)",
        )
    with Notifier() as notifier:
        notifier.extend_timeout(EXTEND_S, "loading the compiled planner")
        quiet = quiet or log_format() != "console"
        bar = progress(None, "loading or compiling the planner", unit="s", quiet=quiet)

        def alive(elapsed_s: float) -> None:
            loaded, compiled = _kernels_so_far()
            where = cache.folder or cache.source
            if compiled:
                notifier.extend_timeout(EXTEND_S, f"compiling the planner ({elapsed_s:.0f} s)")
                log.info(
                    "service.compiling",
                    elapsed_s=round(elapsed_s, 1),
                    kernels_loaded=loaded,
                    kernels_compiled=compiled,
                    cache=where,
                    note="the cache lacks this version's kernels (spp warm-up at install)",
                )
            else:
                notifier.extend_timeout(
                    EXTEND_S, f"loading the compiled planner ({elapsed_s:.0f} s)"
                )
                log.info(
                    "service.loading",
                    elapsed_s=round(elapsed_s, 1),
                    kernels_loaded=loaded,
                    cache=where,
                )
            bar.set_elapsed()

        with bar:
            seconds = warm_up(alive, PROGRESS_EVERY_S)
    from spp_service.planner.static_run import kernel_counts

    counts = kernel_counts()
    log.info(
        "service.compiled",
        seconds=round(seconds, 2),
        kernels_loaded=counts.loaded,
        kernels_compiled=counts.compiled,
        cache=cache.folder or cache.source,
    )
    return seconds


def _run(args: argparse.Namespace) -> int:
    # the service logs its life at info level (the default elsewhere is warning)
    configure_logging(
        max(1, getattr(args, "verbose", 0)), getattr(args, "log_format", None), structured=True
    )
    from spp_service.service.config import load_config
    from spp_service.service.preflight import require_preflight

    try:
        config = load_config(args.config)
        require_preflight(config, source=str(args.config))
    except ConfigError as exc:
        return fail(str(exc))
    structlog.contextvars.bind_contextvars(robot=config.robot, cell=config.cell.name)
    compile_planner()
    from spp_service.service.build import build_service

    try:
        service = build_service(config)
    except ConfigError as exc:
        return fail(str(exc))
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return asyncio.run(_serve(service))


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "service", help="run one robot's live service (Zenoh + arm driver)"
    )
    parser.add_argument("--config", required=True, metavar="FILE", help="service config TOML")
    parser.set_defaults(func=_run)
