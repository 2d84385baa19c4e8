"""``spp cell``: the whole simulated cell as separate OS processes, run to completion.

What runs (docs/design.md §1, §8–§10):

1. a Zenoh peer session of the runner itself, listening on ``--listen``
   (where outside clients connect), carrying the dispatcher and the monitor;
2. per robot, one emulated controller ``spp sim-controller --link <pty link>``
   (started at the robot's spot on its first side table, so the arms begin
   parked and apart), then one ``spp service --config <generated>`` on it;
3. the dispatcher (:mod:`spp_service.cellrun.dispatcher`) feeding every robot
   back-and-forth jobs, and the monitor (:mod:`spp_service.cellrun.monitor`)
   checking pairwise clearance of the published states, writing the trace
   and keeping the configuration of minimum clearance for the snapshot.

Secure by default (docs/design.md §8): the run makes a fresh PKI
in its run folder (robots r1.., operators ``cell`` (the runner itself) and
``operator``, observer ``observer``), or takes ``pki`` (``--pki DIR``), and
every session (the runner's, the services', outside clients') runs mutual TLS
with the cell's access control. ``insecure`` keeps plain TCP, and says so on
every start.

It ends when every job has finished (or, with ``jobs_per_robot = 0``, after
``duration_s``), or at the time limit, on Ctrl-C/SIGTERM, or when a child
fails for good. In every case the services are stopped first (SIGTERM: they
stop their arms and exit), then the controllers; the run folder (configs,
links, journals, logs) is removed unless ``keep_dir``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from spp_service.cellrun import layout as lay
from spp_service.cellrun.dispatcher import Dispatcher, job_plan
from spp_service.cellrun.monitor import CellMonitor, Placement
from spp_service.cellrun.process import READY_PREFIX
from spp_service.cellrun.summary import CellSummary
from spp_service.cellrun.supervisor import Child, ChildSpec, Supervisor, spp_command
from spp_service.errors import ConfigError, ServiceError
from spp_service.extras import missing_extra
from spp_service.handover import LoopHandOver
from spp_service.model.cell import Cell, load_cell
from spp_service.ops.client import (
    DEFAULT_ENDPOINT,
    DEFAULT_TLS_ENDPOINT,
    ConnectOptions,
    NoReplyError,
    OperatorClient,
    RobotStatus,
)
from spp_service.planner import static_run
from spp_service.planner.neighbours import neighbours
from spp_service.security.pki import Pki, Role
from spp_service.security.router import DEFAULT_ROUTER_IDENTITY
from spp_service.sim.simulation import trace_header
from spp_service.sim.trace import TraceWriter
from spp_service.wire import messages as msg

if TYPE_CHECKING:
    from spp_service.recording.cell import CellRecording

_log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class CellRunOptions:
    """The flags of ``spp cell`` (docs/design.md §10), validated by :meth:`check`.

    ``jobs_per_robot``: jobs per robot (total = robots × jobs); 0 = idle cell.
    ``duration_s``: with jobs, the time limit of the run (None: 60 s plus 40 s
    per job per robot); with no jobs, how long the idle cell runs (None: 10 s).
    ``listen``: where outside clients connect (None: ``tls/127.0.0.1:7447``,
    or ``tcp/...`` when ``insecure``); ``pki``: an existing PKI folder (None:
    a fresh one in the run folder); ``identity``: the runner's own (operator)
    identity in it; ``insecure``: plain TCP, no authentication.
    """

    robots: int = 3
    jobs_per_robot: int = 3
    name: str = "lab"
    listen: str | None = None
    pki: Path | None = None
    identity: str = "cell"
    insecure: bool = False
    duration_s: float | None = None
    trace: Path | None = None
    #: an MCAP recording of the run (``--record``; the ``record`` extra), or None
    record: Path | None = None
    seed: int = 1
    snapshot: Path | None = None
    layout: str = "paper-1.1"
    max_delay_s: float = 2.0
    tick_period_s: float = 0.2
    restart: bool = True
    restart_delay_s: float = 1.0
    startup_timeout_s: float = 90.0
    keep_dir: bool = False
    progress: bool = True
    console: str | None = None  # HOST:PORT of the operator console (loopback only), or None
    #: the robots to run by id (None: the layout's first ``robots``), e.g. an inventory's
    robot_ids: tuple[str, ...] | None = None
    #: run the cell through a Zenoh router (``spp router``, a child like the others)
    #: listening on ``listen``: the services and the runner connect to it as clients,
    #: as robots, operators and observers do to a cell's router (docs/scale.md)
    router: bool = False
    #: the people of a fresh PKI (None: operators ``identity`` and ``operator``, observer
    #: ``observer``); the runner's own ``identity`` is added as an operator when absent
    people: tuple[tuple[str, Role], ...] | None = None

    def check(self) -> None:
        """Raise ConfigError naming the flag and value when an option is invalid."""
        if self.robots < 1:
            raise ConfigError(f"--robots must be >= 1, got {self.robots}")
        if self.jobs_per_robot < 0:
            raise ConfigError(f"--jobs must be >= 0, got {self.jobs_per_robot}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ConfigError(
                f"--duration must be a positive number of seconds, got {self.duration_s}"
            )
        try:
            msg.cell_prefix(self.name)
        except ValueError as exc:
            raise ConfigError(f"--name: {exc}") from exc
        try:
            ConnectOptions(endpoints=(), listen=(self.endpoint,))
        except ConfigError:
            raise ConfigError(
                f"--listen {self.endpoint!r} is not a Zenoh endpoint like tls/127.0.0.1:7447"
            ) from None
        if self.insecure and self.pki is not None:
            raise ConfigError("--insecure and --pki exclude each other")
        if not self.insecure and not self.endpoint.startswith("tls/"):
            raise ConfigError(
                f"--listen {self.endpoint!r}: the secured cell listens on tls/HOST:PORT only "
                "(--insecure for plain TCP)"
            )
        if not (math.isfinite(self.max_delay_s) and self.max_delay_s >= 0):
            raise ConfigError(f"--max-delay must be a finite number >= 0, got {self.max_delay_s}")
        if self.console is not None:
            from spp_service.console.server import is_loopback, parse_address

            host, _ = parse_address(self.console)
            if not is_loopback(host):
                raise ConfigError(
                    f"--console {self.console!r}: spp cell serves the console on the loopback "
                    "only; for another address run spp console --allow-remote --token-file"
                )

    @property
    def endpoint(self) -> str:
        """Where outside clients connect."""
        if self.listen is not None:
            return self.listen
        return DEFAULT_ENDPOINT if self.insecure else DEFAULT_TLS_ENDPOINT

    def time_limit_s(self) -> float:
        if self.duration_s is not None:
            return self.duration_s
        return 10.0 if self.jobs_per_robot == 0 else 60.0 + 40.0 * self.jobs_per_robot


@dataclass
class _TickStatsTrack:
    """Each service's tick statistics across restarts (a restart resets its counters).

    ``serial`` collects the sampled per-tick serial use (bytes, seconds) of
    every status poll: a sample of ticks, not every tick.
    """

    current: dict[str, msg.TickStats] = field(default_factory=dict)
    previous: dict[str, list[msg.TickStats]] = field(default_factory=dict)
    serial_bytes: dict[str, list[int]] = field(default_factory=dict)
    serial_s: dict[str, list[float]] = field(default_factory=dict)

    def update(self, status: RobotStatus) -> None:
        tick = status.reply.tick
        if tick is None:
            return
        old = self.current.get(status.robot)
        if old is not None and tick.ticks < old.ticks:
            self.previous.setdefault(status.robot, []).append(old)
        self.current[status.robot] = tick
        if tick.ticks > 0:
            self.serial_bytes.setdefault(status.robot, []).append(tick.serial_bytes_last)
            self.serial_s.setdefault(status.robot, []).append(tick.serial_s_last)

    def all_stats(self) -> dict[str, list[msg.TickStats]]:
        out: dict[str, list[msg.TickStats]] = {}
        for robot in sorted(set(self.current) | set(self.previous)):
            latest = [self.current[robot]] if robot in self.current else []
            out[robot] = [*self.previous.get(robot, []), *latest]
        return out

    def serial_summary(self, period_s: float) -> dict[str, Any] | None:
        """Sampled serial use per tick: bytes and seconds (mean, max) and the line share."""
        if not self.serial_bytes:
            return None
        per_robot: dict[str, Any] = {}
        for robot in sorted(self.serial_bytes):
            b = self.serial_bytes[robot]
            t = self.serial_s.get(robot, [])
            per_robot[robot] = {
                "bytes_mean": float(np.mean(b)),
                "bytes_max": int(max(b)),
                "s_mean": float(np.mean(t)) if t else None,
                "s_max": float(max(t)) if t else None,
                "samples": len(b),
            }
        all_s = [x for xs in self.serial_s.values() for x in xs]
        all_b = [x for xs in self.serial_bytes.values() for x in xs]
        return {
            "bytes_mean": float(np.mean(all_b)),
            "bytes_max": int(max(all_b)),
            "s_max": float(max(all_s)) if all_s else None,
            "busy_fraction_max": float(max(all_s)) / period_s if all_s else None,
            "per_robot": per_robot,
        }


ROUTER_IDENTITY = DEFAULT_ROUTER_IDENTITY
"""The router's identity in the cell's PKI (an observer, docs/scale.md)."""

ROUTER_READY = "spp router: ready:"
"""The line `spp router` prints once it listens (its READY_PREFIX)."""


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def _placements(cell: Cell, robots: list[str]) -> list[Placement]:
    out = []
    for rid in robots:
        p = cell.placement(rid)
        base = tuple(float(v) for v in p.base_m)
        out.append(
            Placement(robot=rid, base_m=(base[0], base[1], base[2]), yaw_rad=float(p.yaw_rad))
        )
    return out


class CellRun:
    """One run of the simulated cell; :meth:`run` returns the summary."""

    def __init__(
        self,
        options: CellRunOptions,
        progress_out: Callable[[str], None] | None = None,
        on_progress: Callable[[int, int, str], None] | None = None,
    ) -> None:
        """``progress_out`` takes the run's lines for the user (default: stderr);
        ``on_progress(done, total, status)`` is called every second with the jobs
        done and planned (an idle cell: the seconds run and its duration) and a
        one-line status (a progress bar); without it,
        ``options.progress`` prints that status as a line every second."""
        options.check()
        self.options = options
        self.cell = load_cell(options.layout)
        all_ids = [r.id for r in self.cell.robots]
        if options.robot_ids is not None:
            unknown = [r for r in options.robot_ids if r not in all_ids]
            if unknown or not options.robot_ids:
                raise ConfigError(
                    f"robots {list(options.robot_ids)}: cell {options.layout!r} has "
                    f"{', '.join(all_ids)}"
                )
            all_ids = [r for r in all_ids if r in options.robot_ids]
            options = replace(options, robots=len(all_ids))
            self.options = options
        if options.robots > len(all_ids):
            raise ConfigError(
                f"--robots {options.robots}: cell {options.layout!r} has only "
                f"{len(all_ids)} robots ({', '.join(all_ids)})"
            )
        self.robot_ids = all_ids[: options.robots]
        self.placements = _placements(self.cell, self.robot_ids)
        # only pairs that can meet are evaluated: a state costs with its robot's neighbours
        self.monitor = CellMonitor(
            self.cell.robot,
            self.placements,
            options.tick_period_s,
            neighbours=neighbours(self.cell),
        )
        tables = {r: list(self.cell.placement(r).tables) for r in self.robot_ids}
        self.plan = job_plan(tables, options.jobs_per_robot, options.seed, options.max_delay_s)
        self.summary = CellSummary(
            seed=options.seed,
            name=options.name,
            robots=self.robot_ids,
            jobs_per_robot=options.jobs_per_robot,
            listen=options.endpoint,
        )
        self._progress_out = progress_out or (lambda line: print(line, file=sys.stderr, flush=True))
        self._on_progress = on_progress
        self._ticks = _TickStatsTrack()
        self._alive: dict[str, bool] = {}
        self._all_states = asyncio.Event()
        self._dispatcher: Dispatcher | None = None
        self._client: OperatorClient | None = None
        self._folder: Path | None = None
        self.pki: Pki | None = None
        self.supervisor: Supervisor | None = None
        self.recording: CellRecording | None = None

    # --- Zenoh hand-over (called on Zenoh's threads: only schedule on the loop) ----------

    def _on_state(self, hand: LoopHandOver, state: msg.RobotState, received: float) -> None:
        hand.put(self._take_state, state, received)

    def _take_state(self, state: msg.RobotState, received: float) -> None:
        self.monitor.on_state(state, received)
        if self.recording is not None:
            self.recording.on_state(state, received)
        if not self._all_states.is_set() and self.monitor.have_all():
            self._all_states.set()

    def _on_event(self, hand: LoopHandOver, event: msg.JobEvent, received: float) -> None:
        hand.put(self._take_event, event, received)

    def _take_event(self, event: msg.JobEvent, received: float | None = None) -> None:
        if self.recording is not None:
            self.recording.on_event(event, received)
        _log.info(
            "job event",
            robot=event.robot,
            job=event.job_id,
            kind=event.event.value,
            detail=event.detail,
        )
        if self._dispatcher is not None:
            self._dispatcher.on_event(event)

    def _on_alive(self, hand: LoopHandOver, robot: str, alive: bool) -> None:
        hand.put(self._take_alive, robot, alive, time.time())

    def _take_alive(self, robot: str, alive: bool, t_s: float) -> None:
        self._alive[robot] = alive
        if self.recording is not None:
            self.recording.on_alive(robot, alive, t_s)

    def _on_child_exit(self, child: Child, code: int, restarting: bool) -> None:
        self._progress_out(
            f"spp cell: {child.spec.name} (pid {child.pid}) exited with status {code}"
            + ("; restarting it" if restarting else "")
        )

    # --- phases ----------------------------------------------------------------------------

    async def _start_controllers(self, folder: Path) -> None:
        assert self.supervisor is not None
        from sim_backend.config import SimConfig  # the emulator's own config model

        children = []
        for place in self.placements:
            files = lay.RobotFiles(place.robot, folder / place.robot)
            files.folder.mkdir(parents=True, exist_ok=True)
            first_table = self.cell.placement(place.robot).tables[0]
            start = np.degrees(self.cell.spot(place.robot, first_table))
            sim_config = SimConfig(initial_deg=tuple(float(v) for v in start))  # type: ignore[arg-type]
            sim_path = files.folder / "controller.json"
            sim_path.write_text(sim_config.model_dump_json(), encoding="utf-8")
            spec = ChildSpec(
                name=f"controller-{place.robot}",
                argv=spp_command(
                    "sim-controller", "--link", str(files.link), "--config", str(sim_path)
                ),
                log=files.controller_log,
            )
            children.append((await self.supervisor.start(spec), files))
        deadline = time.monotonic() + self.options.startup_timeout_s
        for child, files in children:
            # The link is a symlink the emulator makes once its pty is open; a
            # file system has no cheap event for that, so look every 20 ms.
            while not files.link.exists():
                if not child.running:
                    raise ServiceError(
                        self.supervisor.failure or f"{child.spec.name} exited at start"
                    )
                if time.monotonic() > deadline:
                    raise ServiceError(f"{child.spec.name} made no pty link {files.link} in time")
                await asyncio.sleep(0.02)

    async def _start_router(self, folder: Path) -> None:
        """Start ``spp router`` on the ``--listen`` endpoint and wait until it listens
        (its ready line in its log); ServiceError when it exits or does not in time."""
        assert self.supervisor is not None
        argv = ["router", "--cell", self.options.name, "--listen", self.options.endpoint]
        if self.pki is None:
            argv.append("--insecure")
        else:
            argv += ["--pki", str(self.pki.folder), "--as", ROUTER_IDENTITY]
        log_path = folder / "router.log"
        child = await self.supervisor.start(
            ChildSpec(name="router", argv=spp_command(*argv), log=log_path)
        )
        deadline = time.monotonic() + self.options.startup_timeout_s
        # the child's log is a file; no cheap event for a line in it: look every 20 ms
        while ROUTER_READY not in _read_text(log_path):
            if not child.running:
                raise ServiceError(
                    self.supervisor.failure
                    or f"spp router exited at start: {_read_text(log_path)[-500:]}"
                )
            if time.monotonic() > deadline:
                raise ServiceError(f"spp router did not listen on {self.options.endpoint} in time")
            await asyncio.sleep(0.02)

    async def _start_services(self, folder: Path) -> None:
        assert self.supervisor is not None
        ports = lay.free_tcp_ports(len(self.robot_ids))
        proto = "tcp" if self.pki is None else "tls"
        endpoints = {
            r: f"{proto}/127.0.0.1:{p}" for r, p in zip(self.robot_ids, ports, strict=True)
        }
        for rid in self.robot_ids:
            files = lay.RobotFiles(rid, folder / rid)
            files.state_dir.mkdir(parents=True, exist_ok=True)
            connect = [self.options.endpoint, *(endpoints[o] for o in self.robot_ids if o != rid)]
            if self.options.router:  # one link each, to the router
                connect = [self.options.endpoint]
            config = lay.service_config(
                rid,
                self.options.name,
                self.options.layout,
                files,
                "" if self.options.router else endpoints[rid],
                connect,
                self.options.tick_period_s,
                pki_dir=(
                    lay.robot_pki(self.pki.folder, rid, files.pki) if self.pki is not None else None
                ),
                mode="client" if self.options.router else "peer",
            )
            lay.write_service_config(config, files.config)
            await self.supervisor.start(
                ChildSpec(
                    name=f"service-{rid}",
                    argv=spp_command("service", "--config", str(files.config)),
                    log=files.service_log,
                    restart=self.options.restart,
                    restart_delay_s=self.options.restart_delay_s,
                )
            )

    async def _start_console(self, folder: Path) -> str | None:
        """Start ``spp console`` beside the cell (a child like the others); its URL or None."""
        o, address = self.options, self.options.console
        if address is None:
            return None
        assert self.supervisor is not None
        from spp_service.console.server import beside_cell

        pki = (self.pki.folder, o.identity) if self.pki is not None else None
        argv, url = beside_cell(address, o.name, o.layout, o.endpoint, pki)
        await self.supervisor.start(
            ChildSpec(name="console", argv=spp_command(*argv), log=folder / "console.log")
        )
        return url

    async def _wait_failure(self) -> None:
        assert self.supervisor is not None
        await self.supervisor.failed.wait()
        raise ServiceError(self.supervisor.failure or "a child process failed")

    async def _wait_ready(self) -> None:
        try:
            async with asyncio.timeout(self.options.startup_timeout_s):
                await self._all_states.wait()
        except TimeoutError:
            missing = [r for r in self.robot_ids if self.monitor.latest(r) is None]
            raise ServiceError(
                f"no state from {missing} within {self.options.startup_timeout_s} s of start"
            ) from None

    async def _poll_status(self) -> None:
        assert self._client is not None
        while True:
            await self._status_once()
            await asyncio.sleep(2.0)  # a sampling period for tick statistics

    async def _status_once(self) -> None:
        assert self._client is not None
        try:
            statuses = await asyncio.to_thread(self._client.status, None, 1.0, ())
        except NoReplyError:
            return
        except ServiceError as exc:
            _log.warning("status poll failed", error=str(exc))
            return
        now = time.time()
        for status in statuses.values():
            self._ticks.update(status)
            if self.recording is not None:
                self.recording.on_status(status.robot, status.reply.tick, now)

    async def _write_trace(self, writer: TraceWriter | None) -> None:
        """Every tick, every robot's latest ``q_cmd``: a trace line and a recording row."""
        loop = asyncio.get_running_loop()
        period = self.options.tick_period_s
        next_at = loop.time()
        while True:
            commanded = self.monitor.commanded()
            if commanded is not None:
                if writer is not None:
                    writer.write_tick(commanded)
                if self.recording is not None:
                    self.recording.on_tick(commanded, time.time())
            next_at += period
            await asyncio.sleep(max(next_at - loop.time(), 0.0))  # absolute deadlines

    def _progress_line(self, start: float) -> str:
        parts = [f"[{time.monotonic() - start:6.1f}s]"]
        d = self._dispatcher
        if d is not None:
            t = d.tally
            parts.append(f"jobs {t.done}/{t.total} done {t.failed} failed")
        for rid in self.robot_ids:
            st = self.monitor.latest(rid)
            alive = self._alive.get(rid, True)
            if st is None:
                parts.append(f"{rid} -")
            else:
                parts.append(f"{rid} {st.mode.value if alive else 'DOWN'} {st.job or ''}".rstrip())
        mc = self.monitor.min_clearance_m()
        parts.append(f"min clear {'n/a' if mc is None else f'{mc:.3f} m'}")
        parts.append(f"overlaps {self.monitor.overlaps}")
        return " | ".join(parts)

    async def _progress(self, start: float) -> None:
        began = time.monotonic()  # the work (and an idle cell's duration) starts now
        while True:
            await asyncio.sleep(1.0)  # a display refresh, not a wait for an event
            if self._on_progress is not None:
                d = self._dispatcher
                if d is not None:
                    done, total = d.tally.finished, d.tally.total
                else:
                    done = int(time.monotonic() - began)
                    total = int(self.options.time_limit_s())
                self._on_progress(done, total, self._progress_line(start))
            elif self.options.progress:
                self._progress_out(self._progress_line(start))

    async def _work(self) -> None:
        if self._dispatcher is None:
            await asyncio.sleep(self.options.time_limit_s())  # the idle cell's duration
            return
        try:
            async with asyncio.timeout(self.options.time_limit_s()):
                await self._dispatcher.run()
        except TimeoutError:
            t = self._dispatcher.tally
            self.summary.error = (
                f"time limit {self.options.time_limit_s():.0f} s reached with "
                f"{t.total - t.finished} of {t.total} jobs unfinished"
            )

    def _remove_folder(self) -> None:
        if self._folder is None:
            return
        if self.options.keep_dir:
            self._progress_out(f"spp cell: run folder kept at {self._folder}")
        else:
            shutil.rmtree(self._folder, ignore_errors=True)

    def _open_pki(self, folder: Path) -> Pki | None:
        """The run's PKI: the given one (checked), a fresh one in the run folder, or none."""
        opts = self.options
        if opts.insecure:
            self._progress_out(
                "spp cell: INSECURE: plain TCP without authentication or access control; "
                "anyone who reaches the endpoints can command the arms"
            )
            return None
        if opts.pki is None:
            robots = [(r, Role.ROBOT) for r in self.robot_ids]
            if opts.people is None:
                names = dict.fromkeys([opts.identity, "operator"])
                people = [(n, Role.OPERATOR) for n in names] + [("observer", Role.OBSERVER)]
            else:
                people = list(opts.people)
                if opts.identity not in {n for n, _ in people}:
                    people.insert(0, (opts.identity, Role.OPERATOR))
            if opts.router and ROUTER_IDENTITY not in {n for n, _ in people}:
                people.append((ROUTER_IDENTITY, Role.OBSERVER))  # docs/scale.md: an observer
            # the runner's own node forwards the requests of clients that join through it
            return Pki.init(folder / "pki", opts.name, robots + people, relays=[opts.identity])
        # absolute: the services' configs live in the run folder, elsewhere
        pki = Pki.open(Path(opts.pki).expanduser().resolve())
        if pki.cell != opts.name:
            raise ConfigError(f"--pki {opts.pki} is for cell {pki.cell!r}, not {opts.name!r}")
        for rid in self.robot_ids:
            pki.identity(rid)  # ConfigError naming what is missing
        if opts.router:
            pki.identity(ROUTER_IDENTITY)
        if pki.identity(opts.identity).role is not Role.OPERATOR:
            raise ConfigError(f"--as {opts.identity!r}: the cell runner must be an operator")
        relays = pki.relays()
        if opts.identity not in relays:
            raise ConfigError(
                f"--as {opts.identity!r} is not a relay of --pki {opts.pki} (relays: "
                f"{', '.join(relays) or 'none'}): the access control would drop the requests "
                "of clients that join through the runner; run as a relay operator, or "
                "re-issue the PKI with this identity as its relay (spp pki)"
            )
        return pki

    async def _main(self, start: float) -> None:
        """Open everything in order, run, and close in reverse order whatever happens."""
        loop = asyncio.get_running_loop()
        async with contextlib.AsyncExitStack() as stack:
            self._folder = Path(tempfile.mkdtemp(prefix=f"spp-cell-{self.options.name}-"))
            stack.callback(self._remove_folder)
            _log.info("run folder", folder=str(self._folder))
            pki = self.pki = self._open_pki(self._folder)
            supervisor = self.supervisor = Supervisor(on_exit=self._on_child_exit)
            if self.options.router:
                # the router first, listening where outside clients connect; stopped last
                stack.push_async_callback(
                    supervisor.stop_all, 5.0, [("service-",), ("controller-",), ("router",)]
                )
                await self._start_router(self._folder)
            # The listening session before any process: a taken --listen port
            # fails at once. Behind a router: a client of it.
            router = self.options.router
            client = self._client = OperatorClient(
                self.options.name,
                ConnectOptions(
                    endpoints=(self.options.endpoint,) if router else (),
                    listen=() if router else (self.options.endpoint,),
                    mode="client" if router else "peer",
                    timeout_s=2.0,
                    pki=pki.folder if pki is not None else None,
                    identity=self.options.identity if pki is not None else None,
                ),
            )
            stack.callback(client.close)
            if self.options.record is not None:
                # closed after the subscriptions and the children: it gets every state
                # the monitor counts
                self.recording = stack.enter_context(self._open_recording(self.options.record))
            if not self.options.router:
                stack.push_async_callback(
                    supervisor.stop_all, 5.0, [("service-",), ("controller-",)]
                )
            hand = LoopHandOver(loop)  # in order, one wake-up of the loop on its way at a time
            stack.enter_context(client.subscribe_states(lambda s, t: self._on_state(hand, s, t)))
            stack.enter_context(client.subscribe_events(lambda e, t: self._on_event(hand, e, t)))
            stack.enter_context(client.subscribe_alive(lambda r, a: self._on_alive(hand, r, a)))
            writer = None
            if self.options.trace is not None:
                header = trace_header(self.cell, tuple(self.robot_ids), self.options.tick_period_s)
                try:
                    writer = stack.enter_context(TraceWriter(self.options.trace, header))
                except OSError as exc:
                    raise ConfigError(
                        f"--trace {str(self.options.trace)!r}: cannot write: {exc}"
                    ) from exc
            await self._start_controllers(self._folder)
            # The planner compiled (or loaded from numba's cache) once here, so that
            # the services starting side by side do not all compile it at once.
            await asyncio.to_thread(static_run.warm_up)
            await self._start_services(self._folder)
            console_url = await self._start_console(self._folder)
            failure = loop.create_task(self._wait_failure(), name="child-failure")
            stack.callback(failure.cancel)
            ready = loop.create_task(self._wait_ready(), name="wait-ready")
            stack.callback(ready.cancel)
            done, _ = await asyncio.wait({ready, failure}, return_when=asyncio.FIRST_COMPLETED)
            if failure in done:
                failure.result()  # raises the child's failure
            ready.result()
            how = self._how_to_join(pki)
            self._progress_out(
                f"{READY_PREFIX} {len(self.robot_ids)} robots up in "
                f"{time.monotonic() - start:.1f} s; outside clients connect to "
                f"{self.options.endpoint}{how} (cell {self.options.name!r})"
            )
            if console_url is not None:
                from spp_service.console.server import wait_listening

                await wait_listening(console_url, self.options.startup_timeout_s)
                self._progress_out(f"spp cell: console at {console_url}")
            if self.options.jobs_per_robot > 0:
                self._dispatcher = Dispatcher(client, self.plan)
                self.summary.jobs_total = self._dispatcher.tally.total
            async with asyncio.TaskGroup() as group:
                work = group.create_task(self._work(), name="work")
                background = [
                    group.create_task(self._poll_status(), name="status-poll"),
                    group.create_task(self._progress(start), name="progress"),
                ]
                if writer is not None or self.recording is not None:
                    background.append(group.create_task(self._write_trace(writer), name="trace"))
                await group.create_task(self._watch_work(work, failure), name="watch")
                for task in background:
                    task.cancel()
            await self._status_once()  # the services' final tick statistics

    def _open_recording(self, path: Path) -> CellRecording:
        """The run's MCAP recording at ``path``; ConfigError naming ``--record``."""
        try:
            from spp_service.recording.cell import CellRecording
        except ImportError as exc:
            found = missing_extra(exc)
            if found is None:
                raise
            raise ConfigError(f"--record: {found}") from exc
        try:
            return CellRecording(path, self.cell, self.robot_ids, self.options.tick_period_s)
        except ConfigError as exc:
            raise ConfigError(f"--record {str(path)!r}: {exc}") from exc

    def _how_to_join(self, pki: Pki | None) -> str:
        """The ready line's advice: flags with identities this PKI really has."""
        if pki is None:
            return " (INSECURE: plain TCP)"
        roles = pki.roles()
        operators = [n for n, r in sorted(roles.items()) if r is Role.OPERATOR]
        others = [n for n in operators if n != self.options.identity]
        operator = "operator" if "operator" in others else (others or operators)[0]
        observers = [n for n, r in sorted(roles.items()) if r is Role.OBSERVER]
        also = f" (an observer: --as {observers[0]})" if observers else ""
        return f" with --pki {pki.folder} --as {operator}{also}"

    async def _watch_work(self, work: asyncio.Task[None], failure: asyncio.Task[None]) -> None:
        done, _ = await asyncio.wait({work, failure}, return_when=asyncio.FIRST_COMPLETED)
        if failure in done:
            work.cancel()
            failure.result()  # raises the child's failure

    def _finish_summary(self, start: float) -> None:
        s = self.summary
        s.wall_s = time.monotonic() - start
        m = self.monitor
        s.overlaps = m.overlaps
        s.overlap_samples = m.overlap_samples
        s.min_clearance_m = m.min_clearance_m()
        s.min_clearance_pair = list(m.minimum.pair) if m.minimum is not None else None
        s.tick_jitter_ms = m.jitter_ms()
        s.peer_latency_ms = m.latency_ms()
        s.states = m.per_robot()
        if self._dispatcher is not None:
            t = self._dispatcher.tally
            s.jobs_done, s.jobs_failed = t.done, t.failed
            s.strategy_faults = t.strategy_faults
            per: dict[str, dict[str, int]] = {}
            for outcome in t.outcomes.values():
                row = per.setdefault(outcome.job.robot, {"done": 0, "failed": 0, "planned": 0})
                row["planned"] += 1
                if outcome.event == msg.EventKind.DONE.value:
                    row["done"] += 1
                elif outcome.event == msg.EventKind.FAILED.value:
                    row["failed"] += 1
            s.jobs_per_robot_result = dict(sorted(per.items()))
        stats = self._ticks.all_stats()
        s.tick_compute_per_robot = {
            r: {
                "p50": max(x.compute_us_p50 for x in xs),
                "p99": max(x.compute_us_p99 for x in xs),
                "max": max(x.compute_us_max for x in xs),
                "ticks": sum(x.ticks for x in xs),
                "overruns": sum(x.overruns for x in xs),
            }
            for r, xs in stats.items()
            if xs
        }
        if s.tick_compute_per_robot:
            s.tick_compute_us = {
                "p50": max(v["p50"] for v in s.tick_compute_per_robot.values()),
                "p99": max(v["p99"] for v in s.tick_compute_per_robot.values()),
            }
        s.serial_per_tick = self._ticks.serial_summary(self.options.tick_period_s)
        wakeups = [x for xs in stats.values() for x in xs]
        if wakeups:
            s.tick_wakeup_jitter_ms = {
                "p50": max(x.jitter_us_p50 for x in wakeups) / 1e3,
                "p99": max(x.jitter_us_p99 for x in wakeups) / 1e3,
            }
        if self.supervisor is not None:
            s.restarts = {
                c.spec.name.removeprefix("service-"): c.restarts
                for c in self.supervisor.children
                if c.spec.name.startswith("service-")
            }
        s.trace = str(self.options.trace) if self.options.trace else None
        s.recording = str(self.options.record) if self.options.record else None

    def _snapshot(self) -> None:
        from spp_service.cellrun.snapshot import draw_cell  # matplotlib only when asked

        target = self.options.snapshot
        minimum = self.monitor.minimum
        if target is None or minimum is None:
            return
        draw_cell(
            target,
            self.cell.robot,
            self.placements,
            minimum.q,
            self.cell.boxes(),
            title=f"cell {self.options.name}: minimum clearance {minimum.clearance_m:.3f} m "
            f"({minimum.pair[0]}-{minimum.pair[1]})",
        )
        self.summary.snapshot = str(target)

    async def run(self) -> CellSummary:
        """Run the cell; returns the summary (also on failure: ``error`` says why).

        Cancellation (Ctrl-C/SIGTERM in the CLI) stops everything and marks the
        summary ``interrupted``, then re-raises.
        """
        start = time.monotonic()
        try:
            try:
                await self._main(start)
            except* (ServiceError, ConfigError) as group:
                self.summary.error = "; ".join(str(e) for e in _leaves(group))
        except asyncio.CancelledError:
            self.summary.interrupted = True
            self._finish_summary(start)
            raise
        self._finish_summary(start)
        with contextlib.suppress(ConfigError):
            self._snapshot()
        for audited in (self.options.trace, self.options.record):
            if audited is not None and audited.exists():
                self._audit(audited)
                break
        return self.summary

    def _audit(self, path: Path) -> None:
        """The sim's continuous audit of the written trace (an extra of the summary).

        ``path`` is the JSON Lines trace or the MCAP recording (its trace
        rows). The trace holds every robot's latest ``q_cmd`` sampled at the
        runner's own tick phase, so this audits that resampled motion, not
        each service's exact command timing; it does not decide the exit
        status.
        """
        from spp_service.recording.reader import read_trace_any
        from spp_service.sim.audit import audit_trace

        try:
            report = audit_trace(read_trace_any(path))
        except ConfigError as exc:
            self.summary.trace_audit = {"error": str(exc)}
            return

        def finite(x: float) -> float | None:
            return x if math.isfinite(x) else None

        self.summary.trace_audit = {
            "intervals": report.intervals,
            "overlaps": report.overlaps,
            "uncertified": report.uncertified,
            "min_robot_distance_m": finite(report.min_robot_distance_m),
            "min_lower_bound_m": finite(report.min_lower_bound_m),
            "tool_contacts": report.tool_contacts,
            "clean": report.clean,
        }


def _leaves(group: BaseExceptionGroup[BaseException]) -> list[BaseException]:
    """The exceptions a (nested) exception group holds, without the groups around them."""
    leaves: list[BaseException] = []
    for exc in group.exceptions:
        leaves.extend(_leaves(exc) if isinstance(exc, BaseExceptionGroup) else [exc])
    return leaves
