"""The asyncio ACL driver: :class:`ScorbotDriver` (see docs/acl.md for the exchange design).

Typical use (joints in radians, times in seconds)::

    async with ScorbotDriver("/dev/ttyUSB0", calibration) as arm:
        await arm.connect()            # sync with the prompt, NOECHO, define the ring
        await arm.servo(True)
        await arm.home()
        q = (await arm.read_joints()).q
        reading = await arm.send_waypoint(q_next, 0.2)   # once per tick
        await arm.abort()
        await arm.gripper(open=True)
        arm.stats, arm.fault

Every exchange has a timeout; failures raise :class:`~scorbot_acl.errors.AclError`
subclasses carrying the last raw lines. Idempotent exchanges (everything
except MOVE/MOVED/HOME) are retried once after a timeout or a garbled reply,
after re-synchronising with the prompt. A lost link is re-opened on the next
call with capped exponential backoff (``auto_reconnect``).

Streaming (:meth:`ScorbotDriver.send_waypoint`): the waypoint goes into the
next slot of a ring of ACL positions ``W[1..ring_size]``; only the axes whose
counts differ from what that slot already holds are sent (``SETPV``, one
write); once they are confirmed, ``MOVE W[k] dur`` queues the move -- so a
lost or garbled SETPV can never send the arm to a stale point. Every
``read_every``-th tick a ``LISTPV POSITION`` follows the MOVE in the same
write; the call does not wait for its ~90-byte reply, which is read in the
background and returned by the next call (and kept in ``joints``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import structlog

from scorbot_acl import dialect
from scorbot_acl.base import ArmDriver, Fault, FaultKind, JointReading
from scorbot_acl.config import DriverConfig
from scorbot_acl.dialect import AclSession, Command, Reply, check_reply
from scorbot_acl.errors import (
    AclError,
    AclIOError,
    AclTimeout,
    AclValueError,
    ControllerError,
    DriverUnavailable,
)
from scorbot_acl.stats import LinkStats, StatsRecorder, TickStats
from scorbot_acl.transport import SerialTransport
from scorbot_acl.units import N_AXES, Calibration

_log = structlog.get_logger(__name__)

#: Reply bytes allowed per command when sizing a timeout (a LISTPV reply is about 100).
_REPLY_BYTES_PER_COMMAND = 110
#: Shortest and longest waypoint duration (s): MOVE takes hundredths of a second.
_MIN_DURATION_S = 0.01
_MAX_DURATION_S = 1000.0
# move_to: how often it reads the joints, and how close (encoder counts per
# axis) counts as arrived.
_ARRIVAL_POLL_S = 0.1
_ARRIVED_COUNTS = 2
#: Faults that a successful ``CON`` ends (the controller accepted servo control again).
_CLEARED_BY_SERVO_ON: tuple[FaultKind, ...] = ("impact", "control_disabled", "controller_restarted")


@dataclass(frozen=True)
class _OpenTick:
    tick: int
    bytes_out: int
    seconds: float
    commands: int
    read: bool


class ScorbotDriver(ArmDriver):
    """ACL over a serial line, opened with ``serial.serial_for_url``.

    Args:
        url: a device path, a pty path, ``socket://host:port`` or ``spy://...``.
        calibration: counts <-> radians (overrides ``config.calibration``).
        config: driver options (:class:`DriverConfig`); defaults: 9600 baud,
            no flow control, 0.2 s ticks.

    Raises (from every operation): :class:`DriverUnavailable` (port cannot be
    opened, link lost and not re-opened, driver closed), :class:`AclIOError`
    (I/O failure, garbled reply), :class:`AclTimeout` (no prompt in time;
    also a ``TimeoutError``), :class:`ControllerError` (a ``***`` line),
    :class:`AclValueError` (a bad argument, before anything is sent).
    """

    def __init__(
        self,
        url: str,
        calibration: Calibration | None = None,
        *,
        config: DriverConfig | None = None,
    ) -> None:
        if not isinstance(url, str) or not url:
            raise AclValueError(f"url must be a non-empty string, got {url!r}")
        cfg = config or DriverConfig()
        if calibration is not None:
            cfg = cfg.model_copy(update={"calibration": calibration})
        self.url = url
        self.config = cfg
        self.calibration = cfg.calibration
        self._session = AclSession()
        self._event = asyncio.Event()
        self._lock = asyncio.Lock()
        self._transport: SerialTransport | None = None
        self._link_error: BaseException | None = None
        self._background: set[asyncio.Task[None]] = set()
        self._rx_count = 0
        self._tx_count = 0
        self._last_rx = -math.inf
        self._slots: list[list[int | None]] = [[None] * N_AXES for _ in range(cfg.ring_size)]
        self._next_slot = 1
        self._tick = 0
        self._ring_defined = False
        self._move_point_defined = False
        self._aborts = 0  # abort() calls so far: a move_to in progress watches it
        self._needs_sync = False
        self._connected_once = False
        self._closed = False
        self._consecutive_timeouts = 0
        self._fault: Fault | None = None
        self._joints: JointReading | None = None
        self._fresh: JointReading | None = None  # streamed, not yet returned
        self._open_tick: _OpenTick | None = None  # waits for its background LISTPV
        self._rx_mark = 0  # bytes received before the current tick's window
        self._stats = StatsRecorder(cfg.baud, cfg.tick_period_s, cfg.budget_fraction)
        self.banner_seen = False

    # --- public state ---------------------------------------------------------------------

    @property
    def fault(self) -> Fault | None:
        """Why the arm is reported faulted (impact, servo off, link lost, no answer), or None."""
        return self._fault

    def clear_fault(self) -> None:
        """Forget the fault (the next failure sets it again)."""
        self._fault = None

    @property
    def stats(self) -> LinkStats:
        """Bytes each way and seconds per streamed tick, against the tick's budget."""
        return self._stats.snapshot()

    def tick_history(self) -> tuple[TickStats, ...]:
        """The last 250 streamed ticks, oldest first (for benchmarks and diagnostics)."""
        return self._stats.recent()

    @property
    def joints(self) -> JointReading | None:
        """The last measured joints (from :meth:`read_joints` or a streamed LISTPV)."""
        return self._joints

    @property
    def connected(self) -> bool:
        """True while the port is open and no link error is pending."""
        return self._transport is not None and self._link_error is None

    @property
    def history(self) -> tuple[str, ...]:
        """The last raw lines (``"> "`` sent, ``"< "`` received), oldest first."""
        return tuple(self._session.history)

    # --- operations -----------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the port, sync with the prompt (banner or not), send NOECHO, define the ring.

        Raises:
            DriverUnavailable: the port cannot be opened.
            AclTimeout: no ``Done.`` and prompt within ``connect_timeout_s``.
        """
        async with self._lock:
            if self._closed:
                raise DriverUnavailable("the driver is closed")
            await self._close_transport()
            await self._open_and_prepare()
            self._connected_once = True

    async def close(self) -> None:
        """Close the port and end the I/O threads (idempotent). Does not stop the arm."""
        if self._closed:
            return
        self._closed = True
        self._link_error = DriverUnavailable("the driver was closed")
        self._event.set()  # a call waiting for a reply ends now
        for task in list(self._background):
            task.cancel()
        if self._background:
            await asyncio.gather(*self._background, return_exceptions=True)
        await self._close_transport()

    async def servo(self, on: bool) -> None:
        """``CON`` / ``COFF``. Servo on clears an impact / servo-off / restart fault."""
        await self._simple(dialect.con() if on else dialect.coff(), retry=True)
        if on and self._fault is not None and self._fault.kind in _CLEARED_BY_SERVO_ON:
            self._fault = None

    async def home(self) -> None:
        """``HOME``: home all axes; waits up to ``home_timeout_s`` for ``Homing complete``."""
        await self._simple(dialect.home(), retry=False, extra_s=self.config.home_timeout_s)

    async def read_joints(self) -> JointReading:
        """``LISTPV POSITION`` now; returns joints in radians and counts."""
        async with self._lock:
            replies = await self._transact([dialect.listpv_position()], retry=True)
            return self._reading(replies[0])

    async def send_waypoint(self, q_rad: Sequence[float], duration_s: float) -> JointReading | None:
        """Queue a joint move to ``q_rad`` (5 radians) taking ``duration_s`` (0.01..1000 s).

        Call once per tick. Every ``read_every``-th call also asks for the
        joints (LISTPV, not waited for); the call returns the newest reading
        that arrived since the previous call, else None. See the module
        docstring for the exchange and docs/acl.md for its byte budget.
        """
        duration_cs = self._duration_cs(duration_s)
        counts = self.calibration.to_counts(q_rad)
        cfg = self.config
        loop = asyncio.get_running_loop()
        async with self._lock:
            await self._ensure_ready()
            tick = self._tick
            self._tick += 1
            slot = self._next_slot
            self._next_slot = slot % cfg.ring_size + 1
            held = self._slots[slot - 1]
            read = tick % cfg.read_every == 0
            changed = [a for a in range(N_AXES) if held[a] != counts[a]]
            setpvs = [dialect.setpv(cfg.point_name, slot, a + 1, counts[a]) for a in changed]
            if self._open_tick is None:
                self._rx_mark = self._rx_count  # earlier bytes belong to other calls
            tx0, t0 = self._tx_count, loop.time()
            if setpvs:
                try:
                    replies = await self._transact(setpvs, retry=True, check=False)
                except AclError:
                    self._slots[slot - 1] = [None] * N_AXES
                    raise
                first_error: AclError | None = None
                for reply in replies:
                    try:
                        check_reply(reply, self._session.history)
                    except ControllerError as exc:
                        first_error = first_error or exc
                        self._on_controller_error(exc)
                        continue
                    axis = int(reply.command.text.split()[2])
                    held[axis - 1] = counts[axis - 1]
                if first_error is not None:
                    raise first_error
            listpv = [dialect.listpv_position()] if read else []
            await self._transact(
                [dialect.move(cfg.point_name, slot, duration_cs)], retry=False, background=listpv
            )
            if self._open_tick is not None:  # the previous tick's LISTPV reply was lost
                self._finish_tick(self._open_tick)
                self._open_tick = None
            done = _OpenTick(
                tick=tick,
                bytes_out=self._tx_count - tx0,
                seconds=loop.time() - t0,
                commands=len(setpvs) + 1 + len(listpv),
                read=read,
            )
            if read and self._session.background_pending:
                self._open_tick = done
            else:
                self._finish_tick(done)
            fresh, self._fresh = self._fresh, None
            return fresh

    def _finish_tick(self, tick: _OpenTick) -> None:
        """Record a streamed tick once its last reply is in (bytes in: its window)."""
        bytes_in = self._rx_count - self._rx_mark
        self._rx_mark = self._rx_count
        self._stats.record(
            TickStats(
                tick=tick.tick,
                bytes_out=tick.bytes_out,
                bytes_in=bytes_in,
                seconds=tick.seconds,
                line_s=max(tick.bytes_out, bytes_in) * self.config.byte_s,
                commands=tick.commands,
                read=tick.read,
            )
        )

    def _on_background_reply(self, reply: Reply) -> None:
        """A streamed LISTPV reply: the newest measured joints, and the end of its tick."""
        try:
            check_reply(reply, self._session.history)
            self._fresh = self._reading(reply)
        except ControllerError as exc:
            self._on_controller_error(exc)
            _log.warning("acl.read_error", line=exc.line)
            self._stats.read_errors += 1
        except AclIOError as exc:
            _log.info("acl.read_garbled", error=exc.message)
            self._stats.read_errors += 1
        if self._open_tick is not None:
            self._finish_tick(self._open_tick)
            self._open_tick = None

    async def move_to(self, q_rad: Sequence[float], duration_s: float | None = None) -> None:
        """Move to ``q_rad`` (5 radians) and return when the arm is there.

        Queues a ``MOVE`` (answered at once) and then polls ``LISTPV POSITION``
        every ``_ARRIVAL_POLL_S`` until every axis is within
        ``_ARRIVED_COUNTS`` of the target. A ``MOVED`` would hold the line for
        the whole move, and an :meth:`abort` with it. ``duration_s`` None: the
        move runs at the controller's SPEED. For bringing an arm up by hand
        (``spp acl move``), not for streaming.

        Raises:
            AclError: :meth:`abort` was called before the arm arrived.
            AclTimeout: not there after ``duration_s + move_timeout_s``.
        """
        duration_cs = None if duration_s is None else self._duration_cs(duration_s)
        counts = self.calibration.to_counts(q_rad)
        name = self.config.move_point
        aborts = self._aborts  # an abort() from now on ends this move
        async with self._lock:
            if not self._move_point_defined:
                await self._transact([dialect.dimp(name, 1)], retry=True)
                self._move_point_defined = True
            await self._transact(
                [dialect.setpv(name, 1, a + 1, counts[a]) for a in range(N_AXES)], retry=True
            )
            if self._aborts != aborts:
                raise AclError(f"move to counts {list(counts)} aborted", self.history)
            await self._transact([dialect.move(name, 1, duration_cs)], retry=False)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + (duration_s or 0.0) + self.config.move_timeout_s
        while True:
            reading = await self.read_joints()
            if all(
                abs(c - t) <= _ARRIVED_COUNTS for c, t in zip(reading.counts, counts, strict=True)
            ):
                return
            if self._aborts != aborts:
                raise AclError(f"move to counts {list(counts)} aborted", self.history)
            if loop.time() > deadline:
                raise AclTimeout(
                    f"the arm did not reach counts {list(counts)} within "
                    f"{(duration_s or 0.0) + self.config.move_timeout_s:.1f} s "
                    f"(at {list(reading.counts)})",
                    self.history,
                )
            await asyncio.sleep(_ARRIVAL_POLL_S)

    async def abort(self) -> None:
        """``A``: stop all motion now (queued waypoints are dropped; a :meth:`move_to` ends)."""
        self._aborts += 1
        await self._simple(dialect.abort(), retry=True)

    async def gripper(self, open: bool) -> None:
        """``OPEN`` / ``CLOSE`` the gripper."""
        await self._simple(dialect.open_gripper() if open else dialect.close_gripper(), retry=True)

    async def reconnect(self) -> None:
        """Close and re-open the link with capped exponential backoff.

        Raises:
            DriverUnavailable: every attempt failed (the last error is the cause).
        """
        async with self._lock:
            await self._reconnect()

    # --- internals: exchanges ---------------------------------------------------------------

    def _duration_cs(self, duration_s: float) -> int:
        if not isinstance(duration_s, int | float) or not math.isfinite(duration_s):
            raise AclValueError(f"duration_s = {duration_s!r} must be a finite number")
        if not _MIN_DURATION_S <= duration_s <= _MAX_DURATION_S:
            raise AclValueError(
                f"duration_s = {duration_s} is outside {_MIN_DURATION_S}..{_MAX_DURATION_S} s"
            )
        return max(1, round(duration_s * 100))

    async def _simple(self, command: Command, *, retry: bool, extra_s: float = 0.0) -> Reply:
        async with self._lock:
            return (await self._transact([command], retry=retry, extra_s=extra_s))[0]

    async def _transact(
        self,
        commands: Sequence[Command],
        *,
        retry: bool,
        extra_s: float = 0.0,
        check: bool = True,
        background: Sequence[Command] = (),
    ) -> list[Reply]:
        """Run ``commands`` (lock held): ready the link, send, wait, retry, check.

        ``background`` commands are written after ``commands`` in the same write
        and not waited for (their replies go to :meth:`_on_background_reply`).
        """
        attempts = 1 + (self.config.retries if retry else 0)
        last: AclError | None = None
        for attempt in range(attempts):
            if attempt:
                self._stats.retries += 1
                _log.info("acl.retry", commands=[c.text for c in commands], error=str(last))
            try:
                await self._ensure_ready()
                replies = await self._roundtrip(commands, extra_s, background)
            except AclTimeout as exc:
                self._on_timeout(exc)
                last = exc
                continue
            except AclIOError as exc:
                self._needs_sync = True
                last = exc
                continue
            self._consecutive_timeouts = 0
            if self._fault is not None and self._fault.kind == "no_answer":
                self._fault = None
            garbled = self._garbled(replies)
            if garbled is not None:
                self._needs_sync = True
                last = garbled
                continue
            if check:
                self._check(replies)
            return replies
        assert last is not None
        raise last

    def _garbled(self, replies: list[Reply]) -> AclIOError | None:
        for reply in replies:
            try:
                check_reply(reply, self._session.history)
            except ControllerError:
                continue
            except AclIOError as exc:
                return exc
        return None

    def _check(self, replies: list[Reply]) -> None:
        first: ControllerError | None = None
        for reply in replies:
            try:
                check_reply(reply, self._session.history)
            except ControllerError as exc:
                self._on_controller_error(exc)
                first = first or exc
        if first is not None:
            raise first

    def _on_controller_error(self, exc: ControllerError) -> None:
        text = exc.line.upper()
        kind: FaultKind | None = None
        if "IMPACT" in text:
            kind = "impact"
        elif "CONTROL DISABLED" in text:
            kind = "control_disabled"
        if "NOT DEFINED" in text and exc.command.upper().startswith(("MOVE", "SETPV")):
            # The controller lost our points (power cycle): define them again next time.
            self._ring_defined = False
            self._move_point_defined = False
            self._slots = [[None] * N_AXES for _ in range(self.config.ring_size)]
            self._needs_sync = True
        if kind is not None:
            self._set_fault(kind, f"controller answered {exc.command!r}", exc.line)

    def _on_timeout(self, exc: AclTimeout) -> None:
        self._stats.timeouts += 1
        self._consecutive_timeouts += 1
        self._needs_sync = True
        if self._consecutive_timeouts >= self.config.faulted_after_timeouts:
            self._set_fault("no_answer", exc.message)

    def _set_fault(self, kind: FaultKind, detail: str, line: str | None = None) -> None:
        if kind == "control_disabled" and self._fault is not None and self._fault.kind == "impact":
            return  # the servo is off because of the impact: keep the cause
        if self._fault is None or self._fault.kind != kind:
            _log.warning("acl.fault", kind=kind, detail=detail, line=line)
        self._fault = Fault(kind, detail, line)

    async def _roundtrip(
        self, commands: Sequence[Command], extra_s: float, background: Sequence[Command] = ()
    ) -> list[Reply]:
        if self.config.pipeline:
            return await self._send_and_wait(commands, extra_s, background)
        replies: list[Reply] = []
        for i, command in enumerate(commands):
            last = i == len(commands) - 1
            replies += await self._send_and_wait([command], extra_s, background if last else ())
        return replies

    async def _send_and_wait(
        self, commands: Sequence[Command], extra_s: float, background: Sequence[Command] = ()
    ) -> list[Reply]:
        data = self._session.send(commands)
        if background:
            data += self._session.send(background, background=True)
        try:
            await self._write(data)
            return await self._wait_replies(commands, len(data), extra_s)
        except asyncio.CancelledError:
            self._session.abandon()  # late replies are matched and dropped, not misread
            raise

    async def _wait_replies(
        self, commands: Sequence[Command], sent_bytes: int, extra_s: float
    ) -> list[Reply]:
        loop = asyncio.get_running_loop()
        line_s = (sent_bytes + _REPLY_BYTES_PER_COMMAND * len(commands)) * self.config.byte_s
        timeout = self.config.timeout_s + extra_s + line_s
        deadline = loop.time() + timeout
        replies: list[Reply] = []
        while True:
            replies += self._session.pop_replies()
            if len(replies) >= len(commands):
                return replies
            if self._closed:
                raise DriverUnavailable("the driver was closed", self._session.history)
            if self._link_error is not None:
                raise AclIOError(
                    f"serial link {self.url!r} lost: {self._link_error}", self._session.history
                ) from self._link_error
            remaining = deadline - loop.time()
            if remaining <= 0:
                self._session.reset()
                raise AclTimeout(
                    f"no reply to {commands[len(replies)].text!r} within {timeout:.2f} s",
                    self._session.history,
                )
            self._event.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._event.wait(), remaining)

    async def _write(self, data: bytes) -> None:
        transport = self._transport
        if transport is None:
            raise DriverUnavailable(f"serial port {self.url!r} is not open", self.history)
        try:
            await transport.write(data)
        except AclIOError as exc:
            self._link_error = exc
            self._set_fault("link_lost", str(exc))
            raise AclIOError(exc.message, self._session.history) from exc
        self._tx_count += len(data)
        self._stats.count_bytes(out=len(data))

    def _reading(self, reply: Reply) -> JointReading:
        axes = dialect.parse_axis_counts(reply.lines)
        counts = tuple(axes[a] for a in range(1, N_AXES + 1))
        cart = tuple(sorted(dialect.parse_cartesian(reply.lines).items()))
        reading = JointReading(
            q=self.calibration.to_radians(counts),
            counts=counts,
            stamp=asyncio.get_running_loop().time(),
            cartesian=cart,
        )
        self._joints = reading
        return reading

    # --- internals: link ----------------------------------------------------------------------

    def _on_data(self, data: bytes) -> None:
        self._rx_count += len(data)
        self._stats.count_bytes(into=len(data))
        self._last_rx = asyncio.get_running_loop().time()
        answer = self._session.receive(data)
        for reply in self._session.pop_background():
            self._on_background_reply(reply)
        if answer and self._transport is not None:
            self._session.note_sent("<cr> (page)")
            task = asyncio.get_running_loop().create_task(
                self._write_quietly(answer), name="scorbot-acl-page"
            )
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        if self._session.system_ready_seen and self._connected_once and not self._needs_sync:
            self._session.system_ready_seen = False
            self._needs_sync = True
            self._ring_defined = False
            self._move_point_defined = False
            self._slots = [[None] * N_AXES for _ in range(self.config.ring_size)]
            self._set_fault("controller_restarted", "the controller printed its banner again")
        while self._session.unsolicited:
            line = self._session.unsolicited.popleft()
            if dialect.is_error(line) and "IMPACT" in line.upper():
                self._set_fault("impact", "impact protection reported", line)
        self._event.set()

    async def _write_quietly(self, data: bytes) -> None:
        try:
            await self._write(data)
        except AclError as exc:  # the waiting exchange sees the link error
            _log.warning("acl.page_write_failed", error=str(exc))

    def _on_error(self, exc: BaseException) -> None:
        self._link_error = exc
        self._set_fault("link_lost", f"serial link {self.url!r} failed: {exc}")
        self._event.set()

    async def _open(self) -> None:
        self._link_error = None
        self._session.reset()
        self._transport = await SerialTransport.open(
            self.url,
            baud=self.config.baud,
            xonxoff=self.config.xonxoff,
            write_timeout_s=self.config.timeout_s + 1.0,
            on_data=self._on_data,
            on_error=self._on_error,
        )
        if self._closed:  # closed while the port was opening (e.g. during a reconnect)
            await self._close_transport()
            raise DriverUnavailable("the driver was closed", self.history)

    async def _open_and_prepare(self) -> None:
        self._needs_sync = True  # a banner seen while syncing is a power-up, not a restart
        await self._open()
        try:
            await self._sync(self.config.connect_timeout_s)
            await self._define_ring()
        except BaseException:
            await self._close_transport()
            raise
        if self._fault is not None and self._fault.kind in ("link_lost", "no_answer"):
            self._fault = None

    async def _close_transport(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            await transport.close()

    async def _ensure_ready(self) -> None:
        if self._closed:
            raise DriverUnavailable("the driver is closed", self.history)
        if self._transport is None or self._link_error is not None:
            if not self._connected_once:
                raise DriverUnavailable("not connected: call connect() first", self.history)
            if not self.config.auto_reconnect:
                raise DriverUnavailable(f"serial link {self.url!r} is down", self.history)
            await self._reconnect()
        if self._needs_sync:
            self._stats.resyncs += 1
            await self._sync(max(2.0 * self.config.timeout_s, 0.5))
        if not self._ring_defined:
            await self._define_ring()

    async def _reconnect(self) -> None:
        cfg = self.config
        delay = cfg.backoff_initial_s
        last: AclError | None = None
        for attempt in range(cfg.reconnect_attempts):
            if attempt:
                await asyncio.sleep(delay)
                delay = min(2.0 * delay, cfg.backoff_max_s)
            if self._closed:
                raise DriverUnavailable("the driver was closed", self.history)
            await self._close_transport()
            try:
                await self._open_and_prepare()
            except (DriverUnavailable, AclIOError, AclTimeout, ControllerError) as exc:
                last = exc
                _log.info("acl.reconnect_failed", url=self.url, attempt=attempt + 1, error=str(exc))
                continue
            self._stats.reconnects += 1
            _log.info("acl.reconnected", url=self.url, attempt=attempt + 1)
            return
        raise DriverUnavailable(
            f"cannot reconnect to {self.url!r} after {cfg.reconnect_attempts} attempts: {last}",
            self.history,
        ) from last

    async def _quiet(self, deadline: float) -> None:
        """Wait until the line has been silent a moment (a banner or stale reply has ended)."""
        loop = asyncio.get_running_loop()
        quiet_s = max(0.05, 30 * self.config.byte_s)
        while True:
            now = loop.time()
            gap = now - self._last_rx
            if gap >= quiet_s or now >= deadline:
                return
            await asyncio.sleep(min(quiet_s - gap, deadline - now))

    async def _sync(self, timeout_s: float) -> None:
        """Find the prompt: NOECHO until it answers ``Done.``, then once more cleanly."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        last: BaseException | None = None
        while loop.time() < deadline:
            await self._quiet(deadline)
            self._session.reset()
            try:
                first = await self._send_and_wait([dialect.noecho()], 0.0)
                check_reply(first[0], self._session.history)
                second = await self._send_and_wait([dialect.noecho()], 0.0)
            except (AclTimeout, ControllerError) as exc:
                last = exc
                continue
            except AclIOError as exc:
                if self._link_error is not None:
                    raise
                last = exc
                continue
            if second[0].lines == ("Done.",):
                if self._session.system_ready_seen:
                    self.banner_seen = True
                self._session.system_ready_seen = False
                self._needs_sync = False
                return
            last = AclIOError(f"unexpected reply to NOECHO: {second[0].lines!r}")
        raise AclTimeout(
            f"no prompt from the controller on {self.url!r} within {timeout_s:.1f} s"
            + (f" ({last})" if last else ""),
            self._session.history,
        ) from last

    async def _define_ring(self) -> None:
        cfg = self.config
        replies = await self._send_and_wait([dialect.dimp(cfg.point_name, cfg.ring_size)], 0.0)
        self._check(replies)
        self._ring_defined = True
        self._slots = [[None] * N_AXES for _ in range(cfg.ring_size)]


def describe(driver: ScorbotDriver) -> dict[str, Any]:
    """A JSON-ready summary of the driver's state (for status commands and logs)."""
    fault = driver.fault
    joints = driver.joints
    return {
        "url": driver.url,
        "connected": driver.connected,
        "banner_seen": driver.banner_seen,
        "fault": None
        if fault is None
        else {"kind": fault.kind, "detail": fault.detail, "line": fault.line},
        "q": None if joints is None else list(joints.q),
        "counts": None if joints is None else list(joints.counts),
        "stats": driver.stats.as_dict(),
    }
