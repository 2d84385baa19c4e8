"""The asyncio ACL driver: :class:`ScorbotDriver` (see docs/acl.md for the exchange design).

Typical use (joints in radians, times in seconds)::

    async with ScorbotDriver("/dev/ttyUSB0", calibration) as arm:
        await arm.connect()            # sync with the prompt, NOECHO, define the ring
        await arm.servo(True)
        await arm.home()
        q = (await arm.read_joints()).q
        reading = await arm.send_waypoint(q_next, 0.2)   # once per tick
        await arm.abort()              # never waits for the call in flight
        await arm.gripper(open=True)
        arm.stats, arm.fault, arm.clear_fault()

The driver keeps only I/O, timeouts and retries; what the bytes mean is
:mod:`scorbot_acl.dialect` (commands, replies, the session's state, fault
classification, strict LISTPV reading) and :mod:`scorbot_acl.ring` (which
axes of which waypoint slot must be sent).

Every exchange has a timeout; failures raise :class:`~scorbot_acl.errors.AclError`
subclasses carrying the last raw lines. Idempotent exchanges (everything
except MOVE/MOVED/HOME) are retried once after a timeout or a garbled reply,
after re-synchronising with the prompt. A lost link is re-opened on the next
call with capped exponential backoff (``auto_reconnect``), or by
:meth:`ScorbotDriver.reconnect`; neither turns the servo on or homes.

The abort (:meth:`ScorbotDriver.abort`) has its own path: it never waits for
the lock or the exchange in flight. It abandons that exchange (its caller
gets :class:`~scorbot_acl.errors.AclAborted`), discards output not yet sent,
writes ``A`` at once, then confirms that the controller answers (a resync)
and latches a fault when it does not.

Faults latch (impact, a controller restart, not homed, repeated garbling,
an unconfirmed abort): while one is latched, motion, servo-on and the
gripper raise :class:`~scorbot_acl.errors.ArmFaulted` until
:meth:`ScorbotDriver.clear_fault`. While the controller is known not to be
homed (restart seen, or it said so) motion is refused until :meth:`home`.

Streaming (:meth:`ScorbotDriver.send_waypoint`): the waypoint goes into the
next slot of the ring (``W[11]``, ``W[22]``, ...); only the axes whose counts
differ from what a read-back showed the slot to hold are sent (``SETPV``),
with a read-back of the slot (``LISTPV W[i]``) in the same write; the call
returns, and the rest of the tick runs as the replies come: the ``MOVE W[i]
dur`` goes out only once a read-back shows the slot holding exactly the
waypoint (axes that differ are sent again) -- so no garbled byte, in either
direction, can send the arm to a target it was not given. Every
``read_every``-th tick (every ``read_every_verifying``-th while the ticks
read their slots back: the read-backs fill the line) a ``LISTPV POSITION``
follows the MOVE in the same write; its ~90-byte reply is read in the
background and returned by the next call (and kept in ``joints``). A
garbled acknowledgement of the MOVE does not fail the tick; a MOVE refused as garbled is sent again.

What shows a restart (the controller is then not homed, and nothing moves
before :meth:`home`): its banner, at connect or later; commands echoed again
after ``NOECHO`` was answered; its points gone (a slot once shown full now
undefined); an encoder jump (a reading beyond the joints' reach, confirmed by
the next). Every fault makes an ``A`` owed: sent before the next command,
and first on a new link.

Pauses: waits measure the loop's own lateness; a wait that ends much later
than asked (SIGSTOP/SIGCONT, a stalled loop, a clock jump) does not count
toward the reply timeout, and the driver drains and resyncs before its next
exchange instead of declaring a fault.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import structlog

from scorbot_acl import dialect
from scorbot_acl.base import LATCHING_KINDS, ArmDriver, Fault, FaultKind, JointReading
from scorbot_acl.config import DriverConfig
from scorbot_acl.dialect import (
    AclSession,
    BannerSeen,
    Command,
    ErrorLine,
    Reply,
    SessionState,
    check_reply,
    normalize,
)
from scorbot_acl.errors import (
    AclAborted,
    AclError,
    AclIOError,
    AclTimeout,
    AclValueError,
    ArmFaulted,
    ControllerError,
    DriverUnavailable,
    ErrorKind,
    WaypointGap,
)
from scorbot_acl.ring import RingTick, WaypointRing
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
#: A wait wakes at least this often, so that a pause is measured tightly (s).
_WAKE_S = 0.1
#: Errors that are the controller's state, never a garbled byte: a streamed exchange
#: raises them at once instead of trying again.
_NOT_GARBLING = frozenset({ErrorKind.IMPACT, ErrorKind.CONTROL_DISABLED, ErrorKind.NOT_HOMED})
#: Rounds of ``read_joints`` (each with ``retries``) before a garbled line is raised.
_READ_ROUNDS = 3
#: The refusals of a command heard garbled, as the controller prints them.
_GARBLED_REFUSALS = ("*** UNKNOWN COMMAND", "*** POSITION NOT DEFINED", "*** BAD PARAMETER")


#: A reading confirms the one before it (for the encoder-jump check) only if within the
#: joints' reach of this long at most (s): after a long stand any reading is within reach.
_VOUCH_WITHIN_S = 0.5


def _one_char_off(a: str, b: str) -> bool:
    """Whether ``a`` is ``b`` with at most one character changed, dropped or added."""
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        return sum(x != y for x, y in zip(a, b, strict=True)) <= 1
    short, long_ = (a, b) if len(a) < len(b) else (b, a)
    return any(long_[:i] + long_[i + 1 :] == short for i in range(len(long_)))


def _garbled_copy(a: Sequence[int], b: Sequence[int]) -> bool:
    """Whether ``a`` and ``b`` differ in one axis only, by one character of its number."""
    differ = [(x, y) for x, y in zip(a, b, strict=True) if x != y]
    return len(differ) == 1 and _one_char_off(str(differ[0][0]), str(differ[0][1]))


def _one_char_variants(value: int) -> list[int]:
    """The numbers ``value`` could have been before one character of it was garbled into
    another (a digit into a digit, a sign into a digit or back). Only numbers the
    controller prints: a variant with a leading zero (``-000386`` from ``-100386``) is
    not one, so a jump of many counts is never taken for one garbled character."""
    text = str(value)
    out: list[int] = []
    for i, char in enumerate(text):
        for other in "-0123456789":
            if other == char:
                continue
            variant = text[:i] + other + text[i + 1 :]
            with contextlib.suppress(ValueError):
                number = int(variant)
                if str(number) == variant:
                    out.append(number)
    return out


def _refused_as_garbled(exc: ControllerError) -> bool:
    """An error line saying (perhaps one character off) that a command was heard garbled."""
    if exc.kind in (ErrorKind.NOT_DEFINED, ErrorKind.BAD_PARAMETER, ErrorKind.UNKNOWN_COMMAND):
        return True
    line = " ".join(exc.line.split()).upper() if exc.line else ""
    return any(_one_char_off(line, known) for known in _GARBLED_REFUSALS)


#: A MOVE refused with one of these was not queued and may be sent again: a byte of it
#: was changed on the way (the point it names is always defined and verified).
_MOVE_REFUSED_AS_GARBLED = frozenset(
    {ErrorKind.NOT_DEFINED, ErrorKind.BAD_PARAMETER, ErrorKind.UNKNOWN_COMMAND, ErrorKind.OTHER}
)


class _OutOfStepError(AclIOError):
    """The session lost step while a call waited (a restart's banner, say)."""


class _JumpError(AclIOError):
    """A reading the joints cannot have reached since the last one (held, not used)."""


class _StallError(AclTimeout):
    """Replies began and stopped: a garbled prompt or line end left one unclosed."""


@dataclass(frozen=True)
class _TickStart:
    tick: int
    tx: int
    t0: float
    read: bool
    waited_s: float = 0.0


@dataclass(frozen=True)
class _OpenTick:
    tick: int
    bytes_out: int
    seconds: float
    commands: int
    read: bool
    waited_s: float = 0.0


@dataclass(frozen=True)
class _AbortStart:
    """An abort begun: its bytes, and what the urgent write made of them so far."""

    requested: float
    data: bytes
    preempt: bool
    waiter: asyncio.Future[Reply]
    syncs: int
    written: tuple[float, str | None, bytes] | None  # (written at, flush error, rest)


@dataclass(frozen=True)
class AbortReport:
    """The last :meth:`ScorbotDriver.abort`, for diagnostics and benchmarks.

    ``requested_at`` / ``written_at``: ``time.monotonic()`` when ``abort()`` was
    called and when the write of ``A`` returned; ``preempted``: an exchange was
    in flight (or the link out of step) and was abandoned; ``confirmed``: the
    controller answered afterwards; ``flush_error``: why unsent output could
    not be discarded (None when it was).
    """

    requested_at: float
    written_at: float
    preempted: bool
    confirmed: bool
    flush_error: str | None = None

    @property
    def latency_s(self) -> float:
        """Seconds from the call to ``A`` written to the port."""
        return self.written_at - self.requested_at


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
    :class:`AclValueError` (a bad argument, before anything is sent),
    :class:`ArmFaulted` (refused: a latched fault, or not homed; nothing
    sent), :class:`AclAborted` (abandoned by :meth:`abort`).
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
        self._ring = WaypointRing(cfg.point_name, cfg.ring_size, N_AXES)
        self._move_ring = WaypointRing(cfg.move_point, 2, N_AXES)  # move_to uses slot 1
        self._tick = 0
        self._ring_defined = False
        self._move_point_defined = False
        self._aborts = 0  # abort() calls so far: a call started before one is abandoned
        self._abort_reply: tuple[Command, asyncio.Future[Reply]] | None = None
        self._abort_started: _AbortStart | None = None  # abort_now() wrote; abort() confirms
        self._syncs = 0  # successful syncs so far (one after an abort confirms it)
        self._resync_pending = False  # a pause was seen: drain and sync before the next exchange
        self._connected_once = False
        self._closed = False
        self._consecutive_timeouts = 0
        self._consecutive_garbled = 0.0  # a leaky count: garbled replies +1, clean ones -credit
        self._fault: Fault | None = None
        self._homed: bool | None = None
        self._home_kind: FaultKind = "not_homed"  # why homed is False (the refusal's kind)
        self._jump_ref: tuple[tuple[int, ...], float] | None = None  # last accepted reading
        self._jump_ref_confirmed = False  # a reading within reach of it followed it
        self._jump_candidate: tuple[tuple[int, ...], float] | None = None  # held, beyond it
        self._echo_off = False  # a sync's NOECHO was answered on this link
        self._abort_pending = False  # an A must reach the controller before anything else
        self._abort_requested_at = 0.0
        self._connecting = False  # connect()/reconnect() holds the lock
        self._retry_now = asyncio.Event()  # an abort cuts a reconnect's backoff short
        self._last_read_tick = -1_000_000  # the streamed tick that last asked for the joints
        self._points_defined_here = False  # this driver defined the ring on this controller
        self.points_created = False
        self._joints: JointReading | None = None
        self._fresh: JointReading | None = None  # streamed, not yet returned
        self._open_tick: _OpenTick | None = None  # waits for its background LISTPV
        self._tail: asyncio.Task[None] | None = None  # the rest of the last streamed tick
        self._deferred: AclError | None = None  # what that tail could not raise itself
        self._gap: str | None = None  # why a waypoint did not reach the arm (WaypointGap)
        self._rx_mark = 0  # bytes received before the current tick's window
        self._stats = StatsRecorder(cfg.baud, cfg.tick_period_s, cfg.budget_fraction)
        self.last_abort: AbortReport | None = None
        self.banner_seen = False

    # --- public state ---------------------------------------------------------------------

    @property
    def fault(self) -> Fault | None:
        """Why the arm is reported faulted, or None (see :class:`~scorbot_acl.base.Fault`)."""
        return self._fault

    def clear_fault(self) -> Fault | None:
        """An operator's reset: forget the fault, latched or not, and return it.

        Does not make the controller homed (see :attr:`homed`) and sends nothing.
        """
        fault, self._fault = self._fault, None
        self._consecutive_garbled = 0.0
        self._consecutive_timeouts = 0
        if fault is not None:
            _log.info("acl.fault_cleared", kind=fault.kind, latched=fault.latched)
        return fault

    @property
    def homed(self) -> bool | None:
        """True after :meth:`home` succeeded, False when the controller is known not
        to be homed (its banner seen, at connect or later; its points lost; it
        refused a move as not homed), None when not known (e.g. right after
        connecting to a silent controller). Motion is refused while False."""
        return self._homed

    @property
    def needs_home(self) -> bool:
        """True while motion waits for a successful :meth:`home` (``homed is False``)."""
        return self._homed is False

    @property
    def abort_pending(self) -> bool:
        """True while an ``A`` is owed to the controller: an :meth:`abort` or a fault
        came while no byte could be written, or its confirmation is still due. It
        goes out first when the port (re)opens, and before any other command."""
        return self._abort_pending

    @property
    def state(self) -> SessionState:
        """The exchange's state (ready, awaiting a reply, needs-sync, error)."""
        return self._session.state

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

    async def connect(self, *, abort_first: bool = False) -> None:
        """Open the port, sync with the prompt (banner or not), send NOECHO, define the ring.

        ``abort_first``: write ``A`` the moment the port is open, before the
        sync (moves a previous session queued stop at once); an abort owed
        since a link loss is written so anyway. A latched fault stays latched
        across a (re)connect; the servo is not turned on and the arm is not homed.

        What the controller shows of its memory: its banner seen at any time
        (it has just been switched on) makes :attr:`homed` False; a ring it
        did not hold yet (``DIMP`` answered ``Done.``) sets
        :attr:`points_created` -- at a reconnect of this driver, after it had
        defined the ring, that is a restart (a latched ``controller_restarted``).

        Raises:
            DriverUnavailable: the port cannot be opened.
            AclTimeout: no ``Done.`` and prompt within ``connect_timeout_s``.
        """
        if abort_first:
            self._abort_pending = True
        async with self._exclusive():
            if self._closed:
                raise DriverUnavailable("the driver is closed")
            self._connecting = True
            try:
                await self._close_transport()
                await self._open_and_prepare()
            finally:
                self._connecting = False
            self._connected_once = True
            self._gap = None  # the moves of the old link were aborted on this one

    async def close(self) -> None:
        """Close the port and end the I/O threads (idempotent). Does not stop the arm,
        except that an ``A`` still owed (:attr:`abort_pending`) is written first."""
        if self._closed:
            return
        transport = self._transport
        if self._abort_pending and transport is not None and self._link_error is None:
            with contextlib.suppress(AclError):
                await transport.write_urgent(b"\r" + dialect.encode(dialect.abort()))
                self._stats.aborts_sent += 1
        self._closed = True
        self._link_error = DriverUnavailable("the driver was closed")
        self._event.set()  # a call waiting for a reply ends now
        for task in list(self._background):
            task.cancel()
        if self._background:
            await asyncio.gather(*self._background, return_exceptions=True)
        await self._close_transport()

    async def servo(self, on: bool) -> None:
        """``CON`` / ``COFF``. Servo on is refused while a fault is latched; it ends
        an unlatched ``control_disabled`` fault. Servo off is always allowed."""
        aborts = self._aborts
        if on:
            self._refuse_if_latched("servo on")
        await self._simple(dialect.con() if on else dialect.coff(), retry=True, aborts=aborts)
        if on:
            self._clear_unlatched("control_disabled")

    async def home(self) -> None:
        """``HOME``: home all axes; waits up to ``home_timeout_s`` for ``Homing complete``.

        Refused while a fault is latched. Afterwards :attr:`homed` is True.
        """
        aborts = self._aborts
        self._refuse_if_latched("home")
        await self._simple(
            dialect.home(), retry=False, extra_s=self.config.home_timeout_s, aborts=aborts
        )
        self._homed = True
        self._gap = None
        self._home_kind = "not_homed"
        self._jump_ref = self._jump_candidate = None  # homing re-references the encoders

    async def read_joints(self, *, max_age_s: float | None = None) -> JointReading:
        """The joints in radians and counts, measured within about one tick.

        ``max_age_s``: return the last reading without any I/O if it was received
        at most this long ago. Otherwise, if the LISTPV of the last streamed tick
        is still on its way (asked for less than one tick ago), wait for it
        instead of asking again -- a grip tick then costs no second ~100-byte
        reply -- else send ``LISTPV POSITION`` now.

        The reply must parse strictly to axes 1-5 (:func:`dialect.parse_position`);
        a garbled one is counted (``stats.read_errors``) and asked for again (up to
        three rounds of ``1 + retries`` tries, until a fault latches), then raised
        as :class:`AclIOError` -- never returned as a reading. A reading beyond the
        joints' reach of the last one is held and asked for again once.
        """
        aborts = self._aborts
        last = self._joints
        if max_age_s is not None and last is not None and last.age_s() <= max_age_s:
            return last
        async with self._exclusive():
            streamed = await self._streamed_reading(aborts)
            if streamed is not None:
                return streamed
            jumps = 0
            timed_out: AclTimeout | None = None
            for attempt in range(_READ_ROUNDS):
                try:
                    replies = await self._transact(
                        [dialect.listpv_position()], retry=True, aborts=aborts
                    )
                except (AclTimeout, AclIOError) as exc:
                    # a garbled line: a reading is harmless to ask for again, while the
                    # garbled count (which latches ``garbled``) and the link allow it
                    if isinstance(exc, AclTimeout) and timed_out is None:
                        timed_out = exc  # the cause (later rounds may read stale replies)
                    if self._link_error is not None or attempt == _READ_ROUNDS - 1:
                        if timed_out is not None and timed_out is not exc:
                            raise timed_out from exc
                        raise
                    if self._fault is not None and self._fault.latched:
                        raise timed_out or exc from None
                    continue
                try:
                    return self._reading(replies[0])
                except _JumpError:
                    self._stats.read_errors += 1
                    jumps += 1
                    if jumps == 2 or attempt == _READ_ROUNDS - 1:
                        raise
            raise AssertionError("unreachable")

    async def _streamed_reading(self, aborts: int) -> JointReading | None:
        """Wait for the streamed LISTPV in flight (lock held); its reading, or None."""
        session = self._session
        if not session.background_pending or session.state is not SessionState.AWAITING_REPLY:
            return None
        before = self._fresh
        loop = asyncio.get_running_loop()
        cfg = self.config
        deadline = loop.time() + cfg.timeout_s + _REPLY_BYTES_PER_COMMAND * cfg.byte_s
        while session.background_pending and session.state is SessionState.AWAITING_REPLY:
            self._check_not_aborted(aborts)
            if self._link_error is not None or self._closed:
                return None
            now = loop.time()
            if now >= deadline:
                return None  # the normal read below resyncs and asks again
            self._event.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._event.wait(), min(deadline - now, _WAKE_S))
        fresh = self._fresh
        return fresh if fresh is not None and fresh is not before else None

    async def send_waypoint(self, q_rad: Sequence[float], duration_s: float) -> JointReading | None:
        """Queue a joint move to ``q_rad`` (5 radians) taking ``duration_s`` (0.01..1000 s).

        Call once per tick. The waypoint goes into the next slot of the ring:
        the axes the slot does not hold yet are sent (``SETPV``) with a
        read-back of the slot (``LISTPV W[i]``) in one write; the ``MOVE`` is
        sent only once a read-back shows the slot holding exactly these counts
        (axes that differ are sent again, ``verify_attempts`` tries in all).
        Every ``read_every``-th call (``read_every_verifying``-th while the calls
        read their slots back) also asks for the joints (LISTPV, not waited for);
        the call returns the newest reading that arrived since
        the previous call, else None. A MOVE acknowledged by a line one
        garbled character away from ``Done.`` ran (the controller's only other
        answers are ``***`` lines); a MOVE the controller refused as garbled
        (``***`` for a point or parameter it could not read) is sent once more.
        A waypoint that did not reach the arm (its slot not verified, its MOVE
        refused three times, or its MOVE's reply lost so nobody knows whether
        it runs) makes this call, or the next, raise :class:`WaypointGap`
        before anything is sent: the next target must be planned from where
        the arm is. See docs/acl.md for the byte budget.

        Raises:
            ArmFaulted: a fault is latched or the controller is not homed.
            AclAborted: :meth:`abort` was called meanwhile (no MOVE goes out after it).
            WaypointGap: this waypoint, or an earlier one, did not reach the arm;
                nothing of this one was sent (the arm goes on to the waypoints
                it took only).
            ControllerError: the controller refused the move (out of range,
                impact, servo off, ...).
        """
        aborts = self._aborts
        duration_cs = self._duration_cs(duration_s)
        counts = self.calibration.to_counts(q_rad)
        cfg = self.config
        loop = asyncio.get_running_loop()
        entered = loop.time()
        async with self._exclusive():
            try:
                self._refuse_motion("waypoint")
            except ArmFaulted:
                self._deferred = None  # the fault says it already
                raise
            self._raise_deferred()
            self._raise_gap()
            await self._ensure_ready(aborts)
            tick = self._tick
            self._tick += 1
            plan = self._ring.plan(counts, duration_cs)
            since_read = tick - self._last_read_tick
            every = (
                cfg.read_every if plan.verified else max(cfg.read_every, cfg.read_every_verifying)
            )
            read = since_read >= every
            if read:
                self._last_read_tick = tick
            if self._open_tick is None:
                self._rx_mark = self._rx_count  # earlier bytes belong to other calls
            t0 = loop.time()
            start = _TickStart(tick, self._tx_count, t0, read, t0 - entered)
            listpv = [dialect.listpv_position()] if read else []
            if plan.verified or not cfg.pipeline:
                moved = False
                try:
                    plan = await self._store_verified(self._ring, plan, aborts, "waypoint")
                except AclIOError as exc:
                    if self._link_error is not None or self._closed:
                        raise
                    _log.warning("acl.waypoint_unverified", error=exc.message)
                    self._gap = exc.message
                else:
                    self._refuse_motion("waypoint")
                    await self._send_move(plan.move, listpv, aborts)
                    moved = True
                finally:
                    self._end_tick(start, loop.time() - t0, len(plan.setpvs) + 1 + len(listpv))
                if not moved:
                    self._raise_gap()  # this waypoint's own: nothing of it was sent
            else:
                # The slot's SETPVs and its read-back go out now; the rest of the tick
                # (check the read-back, send again what differs, the MOVE) runs as the
                # replies come, while the caller plans the next tick: the read-back's
                # ~90 bytes need the line for longer than a tick leaves after the SETPVs.
                commands = [*plan.setpvs, plan.readback]
                self._stats.readbacks += 1
                data = self._session.send(commands)
                await self._write(data)
                call_s = loop.time() - t0
                task = loop.create_task(
                    self._tick_tail(plan, commands, len(data), listpv, aborts, start, call_s),
                    name="scorbot-acl-tick",
                )
                self._tail = task
                self._background.add(task)
                task.add_done_callback(self._background.discard)
            fresh, self._fresh = self._fresh, None
            return fresh

    async def _tick_tail(
        self,
        plan: RingTick,
        commands: list[Command],
        sent: int,
        listpv: list[Command],
        aborts: int,
        start: _TickStart,
        call_s: float,
    ) -> None:
        """The rest of a streamed tick, after its SETPVs and read-back were written.

        Runs with the driver to itself: every other call first waits for it
        (:meth:`_exclusive`). An abort ends it before its MOVE. A controller
        error or a lost link is kept and raised by the next :meth:`send_waypoint`;
        a slot that could not be verified sends no MOVE (``stats.unverified``).
        """

        async def first() -> list[Reply] | None:
            return await self._wait_tolerant(commands, sent, aborts)

        try:
            plan = await self._store_verified(self._ring, plan, aborts, "waypoint", first=first)
            self._refuse_motion("waypoint")
            await self._send_move(plan.move, listpv, aborts)
        except (AclAborted, ArmFaulted):
            pass  # an abort ended the tick; or the fault is the driver's: the next call sees it
        except AclError as exc:
            if isinstance(exc, ControllerError) or self._link_error is not None or self._closed:
                self._deferred = exc
            else:
                _log.warning("acl.waypoint_unverified", error=exc.message)
                self._gap = exc.message
        finally:
            self._end_tick(start, call_s, len(commands) + 1 + len(listpv))

    def _end_tick(self, start: _TickStart, call_s: float, commands: int) -> None:
        if self._open_tick is not None:  # the previous tick's LISTPV reply was lost
            self._finish_tick(self._open_tick)
            self._open_tick = None
        done = _OpenTick(
            tick=start.tick,
            bytes_out=self._tx_count - start.tx,
            seconds=call_s,
            commands=commands,
            read=start.read,
            waited_s=start.waited_s,
        )
        if start.read and self._session.background_pending:
            self._open_tick = done
        else:
            self._finish_tick(done)

    async def settle(self) -> None:
        """Wait until the last streamed tick is done (its MOVE sent, or given up).

        Raises what that tick could not raise itself: the controller's refusal
        of its move (:class:`ControllerError`), a lost link (:class:`AclIOError`).
        """
        async with self._exclusive():
            self._raise_deferred()

    def _raise_deferred(self) -> None:
        """Raise what the previous tick's tail kept (a controller error, a lost link)."""
        deferred, self._deferred = self._deferred, None
        if deferred is not None:
            raise deferred

    def _raise_gap(self) -> None:
        """Raise :class:`WaypointGap` once when a waypoint did not reach the arm."""
        gap, self._gap = self._gap, None
        if gap is not None:
            self._stats.gaps += 1
            raise WaypointGap(f"a waypoint did not reach the arm: {gap}", self._session.history)

    @contextlib.asynccontextmanager
    async def _exclusive(self) -> AsyncIterator[None]:
        """The driver to ourselves: the lock, and the previous tick's tail finished."""
        async with self._lock:
            tail = self._tail
            if tail is not None:
                await asyncio.wait({tail})
                self._tail = None
            yield

    async def _store_verified(
        self,
        ring: WaypointRing,
        plan: RingTick,
        aborts: int,
        what: str,
        *,
        first: Callable[[], Awaitable[list[Reply] | None]] | None = None,
    ) -> RingTick:
        """Store ``plan``'s counts in its slot and read them back until they match (lock held).

        A ``Done.`` to a SETPV only says the controller read a command; the
        read-back says what the slot holds. Garbled or error replies to the
        SETPVs (a byte changed on the way: ``*** BAD PARAMETER``, ``*** POSITION
        NOT DEFINED`` for a garbled name, a garbled ``Done.``) are left to the
        read-back. A read-back answered ``POSITION NOT DEFINED`` asks the
        controller whether it still holds the ring (:meth:`_points_lost`).

        Raises:
            AclIOError: no read-back matched within ``verify_attempts`` tries.
            ArmFaulted: the controller lost its points (a restart, latched).
            ControllerError: impact, servo off, not homed (these are not garbling).
        """
        attempts = self.config.verify_attempts
        problem = "no read-back"
        resend: tuple[int, ...] = plan.axes  # the axes to send (again) with the read-back
        for attempt in range(attempts):
            if plan.verified:
                return plan
            setpvs = tuple(c for c, a in zip(plan.setpvs, plan.axes, strict=True) if a in resend)
            if attempt and setpvs:
                self._stats.resent_axes += len(setpvs)
            if setpvs:
                ring.sent(plan)
            if attempt == 0 and first is not None:
                replies = await first()
            else:
                commands = [*setpvs, plan.readback]
                self._stats.readbacks += 1
                replies = await self._exchange_tolerant(commands, aborts)
            if replies is None:
                ring.record(plan, None)
                plan = ring.replan(plan)
                resend = plan.axes  # the SETPVs may or may not have arrived
                problem = "the replies were lost"
                continue
            suspect_points = False
            for reply in replies[:-1]:
                kind = reply.error_kind
                if kind is None:
                    if any(dialect.is_done(line) for line in reply.lines):
                        self._note_clean()
                    else:
                        self._note_garbled(AclIOError(f"garbled reply to {reply.command.text!r}"))
                elif kind is not ErrorKind.NOT_DEFINED and kind not in _NOT_GARBLING:
                    self._note_garbled(AclIOError(f"{reply.command.text!r}: {reply.error}"))
                if kind in _NOT_GARBLING:
                    exc = dialect.controller_error(
                        reply.error or "", reply.command.text, self._session.history
                    )
                    self._on_controller_error(exc, reply.command)
                    ring.record(plan, None)
                    raise exc
                if kind is ErrorKind.NOT_DEFINED:
                    suspect_points = True
            readback = replies[-1]
            kind = readback.error_kind
            if kind in _NOT_GARBLING:
                exc = dialect.controller_error(
                    readback.error or "", readback.command.text, self._session.history
                )
                self._on_controller_error(exc, readback.command)
                raise exc
            if kind is ErrorKind.NOT_DEFINED or (suspect_points and kind is not None):
                if await self._points_lost(ring, aborts):
                    self._refuse_motion(what)  # latched by the restart: raises
                ring.forget(plan.slot)
                plan = ring.replan(plan)
                problem = f"the slot was not defined ({readback.error})"
                continue
            shown = dialect.parse_stored_counts(readback.lines, ring.n_axes)
            if None in shown:
                self._note_garbled(AclIOError(f"garbled read-back: {list(readback.lines)!r}"))
            else:
                self._note_clean()
            ring.record_axes(plan, shown)
            plan = ring.replan(plan)
            if plan.verified:
                return plan
            # axes shown holding something else are sent again; unreadable ones read again
            held = ring.held(plan.slot)
            resend = tuple(a for a in plan.axes if held[a - 1] is not None)
            problem = (
                f"read-back of {plan.readback.text!r} shows {list(shown)} for {list(plan.counts)}"
            )
            _log.info("acl.readback_mismatch", slot=plan.slot, resend=list(resend))
        self._stats.unverified += 1
        self._note_garbled(AclIOError(problem))
        raise AclIOError(
            f"{what} not sent: slot {plan.readback.text!r} not verified after {attempts} "
            f"tries ({problem})",
            self._session.history,
        )

    async def _send_move(self, move: Command, background: Sequence[Command], aborts: int) -> None:
        """Send a MOVE to a verified slot (lock held); see :meth:`send_waypoint`.

        Raises ControllerError only for what the controller's state refuses (out
        of range, servo off, impact, not homed, a full buffer); a refusal that
        reads as a command garbled on the way is sent again (twice at most), then
        given up like an unverified waypoint: the arm holds at the last one. A
        MOVE whose fate is unknown (no reply, replies merged, a reply unlike
        ``Done.``) or given up leaves a gap (:class:`WaypointGap` next).
        """
        for attempt in range(3):
            replies = await self._exchange_tolerant([move], aborts, background)
            background = ()
            if replies is None:
                self._unconfirmed(move, "its reply was lost")
                return
            reply = replies[0]
            error = reply.error
            if len(reply.lines) != 1:
                # more (or fewer) lines than a MOVE prints: replies merged by a lost
                # prompt; whether it ran is unknown, and the session is out of step
                self._session.lose_step("a MOVE's reply merged with another")
                self._note_garbled(AclIOError(f"merged reply to {move.text!r}: {reply.lines!r}"))
                self._unconfirmed(move, "its reply merged with another")
                return
            if error is None:
                line = reply.lines[0]
                if dialect.is_done(line):
                    self._note_clean()
                elif dialect.resembles_done(line):
                    self._note_garbled(AclIOError(f"garbled Done. to {move.text!r}: {line!r}"))
                else:
                    self._note_garbled(AclIOError(f"garbled reply to {move.text!r}: {line!r}"))
                    self._unconfirmed(move, f"its reply {line!r} was unreadable")
                return
            exc = dialect.controller_error(error, move.text, self._session.history)
            if exc.kind not in _MOVE_REFUSED_AS_GARBLED:
                self._on_controller_error(exc, move)
                raise exc
            # Refused, so not queued: a byte of the command was garbled on the way.
            self._note_garbled(AclIOError(f"{move.text!r} refused: {error}"))
            if attempt < 2:
                self._stats.resent_moves += 1
        self._stats.unverified += 1
        _log.warning("acl.move_refused", move=move.text, line=reply.error)
        self._gap = f"{move.text!r} refused three times ({reply.error})"

    def _unconfirmed(self, move: Command, why: str) -> None:
        """A MOVE may have run or not: the next waypoint must wait for a reading."""
        self._stats.unconfirmed_moves += 1
        self._gap = f"{move.text!r} may not have run: {why}"

    async def _exchange_tolerant(
        self, commands: Sequence[Command], aborts: int, background: Sequence[Command] = ()
    ) -> list[Reply] | None:
        """Send ``commands`` once and return their replies unchecked (lock held).

        None when the replies were lost (a timeout, a stall, garbled input the
        session could not match): the session then needs a sync, which the
        next exchange runs. Raises on an abort, a lost link or a closed driver.
        """
        await self._ensure_ready(aborts)
        return await self._tolerate(self._roundtrip(commands, 0.0, background, aborts))

    async def _wait_tolerant(
        self, commands: Sequence[Command], sent: int, aborts: int
    ) -> list[Reply] | None:
        """Wait for the replies of ``commands`` already written (``sent`` bytes);
        None when they were lost (see :meth:`_exchange_tolerant`)."""
        return await self._tolerate(self._wait_replies(commands, sent, 0.0, aborts))

    async def _tolerate(self, exchange: Awaitable[list[Reply]]) -> list[Reply] | None:
        try:
            replies = await exchange
        except AclTimeout as exc:
            self._session.lose_step("reply timeout")
            self._on_timeout(exc)
            return None
        except AclAborted:
            raise
        except _OutOfStepError:
            return None
        except AclIOError as exc:
            if self._link_error is not None or self._closed:
                raise
            self._session.lose_step("garbled input")
            self._note_garbled(exc)
            return None
        self._consecutive_timeouts = 0
        self._clear_unlatched("no_answer")
        return replies

    async def _points_lost(self, ring: WaypointRing, aborts: int) -> bool:
        """Ask whether the controller still holds ``ring``'s points (lock held).

        Asked of a slot a read-back once showed full (ACL cannot unset an axis,
        so only a lost memory makes it undefined): ``LISTPV`` of it answered
        ``*** POSITION NOT DEFINED`` three times running is a restart (latched,
        not homed; returns True); any answer showing a value says the points
        are there (the ``NOT DEFINED`` came from a command garbled on the way:
        a slot's index turned into one the driver never sets). With no slot
        ever shown full nothing can be told: False (the waypoint stays
        unverified and nothing moves).
        """
        full = sorted(ring.full_slots)
        if not full:
            return False
        command = dialect.listpv(ring.name, ring.index(full[0]))
        undefined = 0
        for _ in range(5):
            replies = await self._exchange_tolerant([command], aborts)
            if replies is None:
                continue
            reply = replies[0]
            if reply.error is not None and normalize(reply.error) == "*** POSITION NOT DEFINED":
                undefined += 1
                if undefined >= 3:
                    self._on_restart(
                        f"the controller no longer holds the driver's points "
                        f"({command.text!r}: {reply.error}, three times)"
                    )
                    return True
                continue
            if any(v is not None for v in dialect.parse_stored_counts(reply.lines)):
                return False
        return False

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
                waited_s=tick.waited_s,
            )
        )

    def _on_background_reply(self, reply: Reply) -> None:
        """A streamed LISTPV reply: the newest measured joints, and the end of its tick."""
        try:
            check_reply(reply, self._session.history)
            self._fresh = self._reading(reply)
            self._stats.readings += 1
            self._note_clean()
        except ControllerError as exc:
            self._on_controller_error(exc, reply.command)
            _log.warning("acl.read_error", line=exc.line)
            self._stats.read_errors += 1
        except AclIOError as exc:
            _log.info("acl.read_garbled", error=exc.message)
            self._stats.read_errors += 1
            self._note_garbled(exc)
        if self._open_tick is not None:
            self._finish_tick(self._open_tick)
            self._open_tick = None

    async def move_to(self, q_rad: Sequence[float], duration_s: float | None = None) -> None:
        """Move to ``q_rad`` (5 radians) and return when the arm is there.

        Stores the target in ``SPPM[11]`` and reads it back (as a streamed
        waypoint is), queues a ``MOVE`` (answered at once) and then polls ``LISTPV POSITION``
        every ``_ARRIVAL_POLL_S`` until every axis is within
        ``_ARRIVED_COUNTS`` of the target. A ``MOVED`` would hold the line for
        the whole move, and an :meth:`abort` with it. ``duration_s`` None: the
        move runs at the controller's SPEED. For bringing an arm up by hand
        (``spp acl move``), not for streaming.

        Raises:
            ArmFaulted: a fault is latched or the controller is not homed.
            AclAborted: :meth:`abort` was called before the arm arrived.
            AclTimeout: not there after ``duration_s + move_timeout_s``.
        """
        duration_cs = None if duration_s is None else self._duration_cs(duration_s)
        counts = self.calibration.to_counts(q_rad)
        name = self.config.move_point
        aborts = self._aborts  # an abort() from now on ends this move
        async with self._exclusive():
            self._refuse_motion("move")
            if not self._move_point_defined:
                vector = dialect.dimp(name, self._move_ring.vector_length)
                await self._transact([vector], retry=True, aborts=aborts)
                self._move_point_defined = True
                self._move_ring.forget()
            plan = self._move_ring.plan_slot(1, counts, duration_cs)
            plan = await self._store_verified(self._move_ring, plan, aborts, "move")
            self._refuse_motion("move")
            await self._send_move(plan.move, (), aborts)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + (duration_s or 0.0) + self.config.move_timeout_s
        while True:
            self._check_not_aborted(aborts, f"move to counts {list(counts)}")
            async with self._exclusive():
                replies = await self._transact(
                    [dialect.listpv_position()], retry=True, aborts=aborts
                )
                reading = self._reading(replies[0])
            if all(
                abs(c - t) <= _ARRIVED_COUNTS for c, t in zip(reading.counts, counts, strict=True)
            ):
                return
            if loop.time() > deadline:
                raise AclTimeout(
                    f"the arm did not reach counts {list(counts)} within "
                    f"{(duration_s or 0.0) + self.config.move_timeout_s:.1f} s "
                    f"(at {list(reading.counts)})",
                    self.history,
                )
            await asyncio.sleep(_ARRIVAL_POLL_S)

    async def abort(self) -> None:
        """``A``: stop all motion now; never waits for the lock or the exchange in flight.

        If an exchange is in flight (or the link is out of step, or a connect
        is under way), it is abandoned (its caller gets :class:`AclAborted`),
        output not yet sent is discarded and ``CR A CR A CR`` is written at
        once (the CR ends any half command the controller holds; the second
        ``A`` stops the arm when a byte of the first is garbled on the way);
        when idle, ``A CR A CR``. Queued waypoints are dropped and the ring's
        slots forgotten. Calls started before the abort and still waiting for
        the lock are abandoned too, so no MOVE follows the ``A``. Then the abort
        is confirmed: one ``A`` answered ``Done.`` (after a resync when the
        replies cannot be matched). During a connect, the connect confirms it.
        :attr:`last_abort` records the timing.

        With the link down nothing can be written: the ``A`` stays owed
        (:attr:`abort_pending`) and is the first thing written when the port
        opens again. During a (re)connect the call returns at once (the
        connect writes it first and confirms it); otherwise it raises at once.

        Raises:
            DriverUnavailable: the link is down (a ``link_lost`` fault is latched).
            AclTimeout: the controller did not answer after the ``A`` (a dead
                line: a ``no_answer`` fault is latched).
            AclIOError: the write failed (a ``link_lost`` fault is latched).
        """
        started, self._abort_started = self._abort_started, None
        if started is not None:
            await self._finish_abort(started)
            return
        requested = time.monotonic()
        self._aborts += 1
        if self._closed:
            raise DriverUnavailable("the driver is closed", self.history)
        self._ring.forget()
        self._move_ring.forget()
        self._open_tick = None
        self._gap = None  # the queue is dropped: the caller reads where the arm stopped
        self._abort_pending = True
        self._abort_requested_at = requested
        transport = self._transport
        if transport is None and self._connecting:
            self._retry_now.set()  # a reconnect backing off tries the port again now
            return  # the port is opening: the A is its first write, confirmed by the connect
        if transport is None or self._link_error is not None:
            self._set_fault(
                "link_lost",
                "abort could not be sent: the link is down (it goes out first when the port opens)",
                latch=True,
            )
            self._event.set()
            raise DriverUnavailable(f"abort: serial link {self.url!r} is down", self.history)
        await self._finish_abort(self._begin_abort(requested, transport))

    def abort_now(self) -> None:
        """Write the abort's ``A`` at once, from this call, when the port takes it
        without waiting (no ordinary write holds the line, a plain device or pty);
        the :meth:`abort` that must follow confirms it (and writes what the port did
        not take). Does nothing when the link is down, a connect runs or an abort
        began already (then :meth:`abort` alone does it all). Never raises: a
        failed write is :meth:`abort`'s to report. It saves the abort the wait
        for a task of its own to start on a busy event loop."""
        transport = self._transport
        if (
            self._abort_started is not None
            or self._closed
            or transport is None
            or self._link_error is not None
            or self._connecting
        ):
            return
        requested = time.monotonic()
        self._aborts += 1
        self._ring.forget()
        self._move_ring.forget()
        self._open_tick = None
        self._gap = None
        self._abort_pending = True
        self._abort_requested_at = requested
        self._abort_started = self._begin_abort(requested, transport, write_now=True)

    def _begin_abort(
        self, requested: float, transport: SerialTransport, *, write_now: bool = False
    ) -> _AbortStart:
        """The abort's bytes, the session put out of step or the reply awaited, and
        (``write_now``) the urgent write tried at once."""
        session = self._session
        preempt = session.state is not SessionState.READY or self._connecting
        first, second = dialect.abort(), dialect.abort()
        if preempt:
            session.lose_step("aborted")
            session.note_sent("<cr> A <cr> A (abort)")
            data = b"\r" + dialect.encode(first) + dialect.encode(second)
        else:
            data = session.send([first, second], background=True)
        self._event.set()  # an exchange waiting for its reply sees the abort now
        waiter: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        if not preempt:
            self._abort_reply = (second, waiter)
        written: tuple[float, str | None, bytes] | None = None
        if write_now:
            with contextlib.suppress(AclIOError):  # the abort that follows writes it all
                written = transport.write_urgent_now(data)
        return _AbortStart(requested, data, preempt, waiter, self._syncs, written)

    async def _finish_abort(self, start: _AbortStart) -> None:
        """Write what is left of the abort's bytes, then confirm it (see :meth:`abort`)."""
        transport = self._transport
        data, session = start.data, self._session
        try:
            if transport is None:
                raise AclIOError("the port is closed")
            if start.written is None:
                written_at, flush_error = await transport.write_urgent(data)
            else:
                written_at, flush_error, rest = start.written
                if rest:
                    written_at, _ = await transport.write_urgent(rest)
        except AclIOError as exc:
            self._link_error = exc
            session.fail(str(exc))
            self._set_fault("link_lost", f"abort could not be written: {exc}", latch=True)
            raise AclIOError(f"abort: {exc.message}", self.history) from exc
        requested, preempt = start.requested, start.preempt
        self._tx_count += len(data)
        self._stats.count_bytes(out=len(data))
        self._stats.aborts_sent += 2
        self.last_abort = AbortReport(requested, written_at, preempt, False, flush_error)
        if self._connecting:
            return  # the connect under way sends a confirming A after its sync
        confirmed = False
        if not preempt:
            confirmed = await self._await_abort_reply(start.waiter, len(data))
        if confirmed:
            self._abort_pending = False
        else:
            await self._confirm_by_sync(start.syncs)
        self.last_abort = AbortReport(requested, written_at, preempt, True, flush_error)

    async def _await_abort_reply(self, waiter: asyncio.Future[Reply], sent: int) -> bool:
        """True if the second ``A``'s own reply is ``Done.`` within the reply timeout."""
        timeout = self.config.timeout_s + (sent + _REPLY_BYTES_PER_COMMAND) * self.config.byte_s
        try:
            reply = await asyncio.wait_for(asyncio.shield(waiter), timeout)
            check_reply(reply, self._session.history)
        except (TimeoutError, AclIOError, ControllerError) as exc:
            _log.info("acl.abort_reply_missing", error=str(exc))
            self._session.lose_step("no reply to the abort")
            return False
        finally:
            self._abort_reply = None
            waiter.cancel()
        return True

    async def _confirm_by_sync(self, syncs_before: int) -> None:
        """Confirm an abort: resync (unless another call did since), then one ``A``
        answered ``Done.`` -- so an ``A`` garbled on the way cannot pass for one run."""
        async with self._exclusive():
            try:
                if self._syncs <= syncs_before or self._session.state is SessionState.NEEDS_SYNC:
                    self._stats.resyncs += 1
                    await self._sync(max(2.0 * self.config.timeout_s, 0.5))
                if self._abort_pending:
                    await self._deliver_abort()
            except (AclTimeout, AclIOError) as exc:
                self._set_fault("no_answer", f"abort not confirmed: {exc.message}", latch=True)
                raise AclTimeout(
                    f"abort: the controller did not answer after A ({exc.message})", self.history
                ) from exc

    async def _deliver_abort(self) -> None:
        """Send ``A`` until one is answered ``Done.`` (lock held, session in step).

        Raises:
            AclTimeout: three tries without a clean answer.
            AclIOError: the link failed.
        """
        last: AclError | None = None
        for _ in range(3):
            try:
                replies = await self._send_and_wait([dialect.abort()], 0.0)
                self._stats.aborts_sent += 1
                check_reply(replies[0], self._session.history)
            except (AclTimeout, AclIOError, ControllerError) as exc:
                if self._link_error is not None:
                    raise
                last = exc
                self._session.lose_step("abort not confirmed")
                await self._sync(max(2.0 * self.config.timeout_s, 0.5))
                continue
            self._abort_pending = False
            return
        raise AclTimeout(f"no A answered Done. after 3 tries ({last})", self.history) from last

    async def gripper(self, open: bool) -> None:
        """``OPEN`` / ``CLOSE`` the gripper (refused while a fault is latched)."""
        aborts = self._aborts
        self._refuse_if_latched("gripper")
        command = dialect.open_gripper() if open else dialect.close_gripper()
        await self._simple(command, retry=True, aborts=aborts)

    async def reconnect(self) -> None:
        """Close and re-open the link with capped exponential backoff.

        Keeps latched faults; sends no ``CON`` and no ``HOME``.

        Raises:
            DriverUnavailable: every attempt failed (the last error is the cause).
        """
        async with self._exclusive():
            await self._reconnect()

    # --- internals: refusals and faults -------------------------------------------------------

    def _refuse_if_latched(self, what: str) -> None:
        fault = self._fault
        if fault is not None and fault.latched:
            raise ArmFaulted(
                f"{what} refused: a {fault.kind} fault is latched ({fault.detail}); "
                "an operator's reset (clear_fault) is needed",
                fault,
                self.history,
            )

    def _refuse_motion(self, what: str) -> None:
        self._refuse_if_latched(what)
        if self._homed is False:
            fault = Fault(
                self._home_kind, "the controller is not homed: home() first", latched=True
            )
            raise ArmFaulted(f"{what} refused: {fault.detail}", fault, self.history)

    def _check_not_aborted(self, aborts: int | None, what: str = "the exchange") -> None:
        if aborts is not None and aborts != self._aborts:
            raise AclAborted(f"{what} aborted: abort() was called", self.history)

    def _set_fault(
        self, kind: FaultKind, detail: str, line: str | None = None, *, latch: bool = False
    ) -> None:
        latched = latch or kind in LATCHING_KINDS
        current = self._fault
        if current is not None and current.latched:
            return  # keep the first latched cause until an operator's reset
        if kind == "control_disabled" and current is not None and current.kind == "impact":
            return  # the servo is off because of the impact: keep the cause
        if current is None or current.kind != kind or latched != current.latched:
            _log.warning("acl.fault", kind=kind, detail=detail, line=line, latched=latched)
            # whatever went wrong, moves the controller still has queued must not run on
            # unwatched: an A goes out before the next command (or first on a new link)
            self._abort_pending = True
        self._fault = Fault(kind, detail, line, latched)

    def _clear_unlatched(self, *kinds: FaultKind) -> None:
        fault = self._fault
        if fault is not None and not fault.latched and fault.kind in kinds:
            self._fault = None

    def _on_controller_error(self, exc: ControllerError, command: Command | None = None) -> None:
        detail = f"controller answered {exc.command!r}"
        if exc.kind is ErrorKind.IMPACT:
            self._set_fault("impact", detail, exc.line)
        elif exc.kind is ErrorKind.CONTROL_DISABLED:
            self._set_fault("control_disabled", detail, exc.line)
        elif exc.kind is ErrorKind.NOT_HOMED:
            self._homed = False
            self._home_kind = "not_homed"
            self._set_fault("not_homed", detail, exc.line)

    def _on_restart(self, detail: str, line: str | None = None, *, resync: bool = True) -> None:
        """The controller restarted: servo off, points lost, not homed; resync."""
        self._ring_defined = False
        self._move_point_defined = False
        self._points_defined_here = False
        self._ring.undefine()
        self._move_ring.undefine()
        self._homed = False
        self._home_kind = "controller_restarted"
        self._jump_ref = self._jump_candidate = None
        self._echo_off = False  # echo is on after a restart, until the next sync
        if resync:
            self._session.lose_step("the controller restarted")
        self._set_fault("controller_restarted", detail, line)

    def _on_timeout(self, exc: AclTimeout) -> None:
        self._stats.timeouts += 1
        if isinstance(exc, _StallError):
            # bytes came, then stopped: a prompt or a line end was garbled; the
            # controller answers, so this is no step toward "no answer"
            self._note_garbled(exc)
            return
        self._consecutive_timeouts += 1
        if self._consecutive_timeouts >= self.config.faulted_after_timeouts:
            self._set_fault("no_answer", exc.message)

    def _note_garbled(self, exc: AclError) -> None:
        """A garbled reply: the leaky count goes up by one; at ``garbled_fault_after``
        the line is taken as unusable (a latched ``garbled`` fault)."""
        self._stats.garbled += 1
        self._consecutive_garbled += 1.0
        if self._consecutive_garbled >= self.config.garbled_fault_after:
            self._set_fault(
                "garbled",
                f"the line garbles more than it answers ({self._consecutive_garbled:.0f} "
                f"garbled replies net of the clean ones; last: {exc.message})",
            )

    def _note_clean(self) -> None:
        """A clean reply: the garbled count goes down by ``garbled_credit``."""
        self._consecutive_garbled = max(0.0, self._consecutive_garbled - self.config.garbled_credit)

    def _on_signals(self) -> None:
        for signal in self._session.pop_signals():
            if isinstance(signal, BannerSeen):
                if self._connected_once:
                    self._on_restart("the controller printed its banner again", signal.line)
                else:
                    # switched on just now (or while the driver was away): not homed,
                    # whatever the servo does; motion waits for home()
                    self.banner_seen = True
                    self._homed = False
                    self._home_kind = "controller_restarted"
            elif isinstance(signal, ErrorLine):
                if signal.kind is ErrorKind.IMPACT:
                    self._set_fault("impact", "impact protection reported", signal.line)
                elif signal.kind is ErrorKind.NOT_HOMED:
                    self._homed = False
                    self._set_fault("not_homed", "the controller reported not homed", signal.line)

    # --- internals: exchanges ---------------------------------------------------------------

    def _duration_cs(self, duration_s: float) -> int:
        if not isinstance(duration_s, int | float) or not math.isfinite(duration_s):
            raise AclValueError(f"duration_s = {duration_s!r} must be a finite number")
        if not _MIN_DURATION_S <= duration_s <= _MAX_DURATION_S:
            raise AclValueError(
                f"duration_s = {duration_s} is outside {_MIN_DURATION_S}..{_MAX_DURATION_S} s"
            )
        return max(1, round(duration_s * 100))

    async def _simple(
        self, command: Command, *, retry: bool, aborts: int | None, extra_s: float = 0.0
    ) -> Reply:
        async with self._exclusive():
            replies = await self._transact([command], retry=retry, extra_s=extra_s, aborts=aborts)
            return replies[0]

    async def _transact(
        self,
        commands: Sequence[Command],
        *,
        retry: bool,
        aborts: int | None,
        extra_s: float = 0.0,
        check: bool = True,
        background: Sequence[Command] = (),
    ) -> list[Reply]:
        """Run ``commands`` (lock held): ready the link, send, wait, retry, check.

        ``background`` commands are written after ``commands`` in the same write
        and not waited for (their replies go to :meth:`_on_background_reply`).
        ``aborts``: the abort count when the public call began; an abort since
        then raises :class:`AclAborted` (None: a sync of the abort itself).
        """
        attempts = 1 + (self.config.retries if retry else 0)
        last: AclError | None = None
        for attempt in range(attempts):
            if attempt:
                self._stats.retries += 1
                _log.info("acl.retry", commands=[c.text for c in commands], error=str(last))
            try:
                await self._ensure_ready(aborts)
                replies = await self._roundtrip(commands, extra_s, background, aborts)
            except AclTimeout as exc:
                self._session.lose_step("reply timeout")
                self._on_timeout(exc)
                last = exc
                continue
            except AclAborted:
                raise
            except _OutOfStepError as exc:
                last = exc  # not the line's fault: resync and try again
                continue
            except AclIOError as exc:
                if self._link_error is None:  # else the next attempt reconnects
                    self._session.lose_step("garbled input")
                    self._note_garbled(exc)
                last = exc
                continue
            self._consecutive_timeouts = 0
            self._clear_unlatched("no_answer")
            garbled = self._garbled(replies, errors_are_garbling=retry)
            if garbled is not None:
                self._session.lose_step("garbled reply")
                self._note_garbled(garbled)
                if any(r.command.expect is dialect.Expect.POSITION for r in replies):
                    self._stats.read_errors += 1
                last = garbled
                continue
            self._note_clean()
            if check:
                self._check(replies)
            return replies
        assert last is not None
        raise last

    def _garbled(
        self, replies: list[Reply], *, errors_are_garbling: bool = False
    ) -> AclIOError | None:
        """The first reply that is neither its success nor a controller error, as an error.

        ``errors_are_garbling``: the commands are idempotent ones that name no point of
        the caller's and take no parameter a caller can get wrong (``LISTPV POSITION``,
        ``CON``, ``OPEN``, ...): an ``UNKNOWN COMMAND``, ``BAD PARAMETER`` or ``POSITION
        NOT DEFINED`` to one of them (also such a line one character off: the error
        line itself garbled) means a byte was changed on the way; so does any error
        line to ``LISTPV POSITION`` but impact, servo off or not homed.
        """
        for reply in replies:
            try:
                check_reply(reply, self._session.history)
            except ControllerError as exc:
                position = reply.command.expect is dialect.Expect.POSITION
                if errors_are_garbling and (
                    _refused_as_garbled(exc) or (position and exc.kind not in _NOT_GARBLING)
                ):
                    return AclIOError(
                        f"{reply.command.text!r} heard garbled: {exc.message}", exc.lines
                    )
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
                self._on_controller_error(exc, reply.command)
                first = first or exc
        if first is not None:
            raise first

    async def _roundtrip(
        self,
        commands: Sequence[Command],
        extra_s: float,
        background: Sequence[Command],
        aborts: int | None,
    ) -> list[Reply]:
        if self.config.pipeline:
            return await self._send_and_wait(commands, extra_s, background, aborts)
        replies: list[Reply] = []
        for i, command in enumerate(commands):
            last = i == len(commands) - 1
            replies += await self._send_and_wait(
                [command], extra_s, background if last else (), aborts
            )
        return replies

    async def _send_and_wait(
        self,
        commands: Sequence[Command],
        extra_s: float,
        background: Sequence[Command] = (),
        aborts: int | None = None,
        *,
        sync: bool = False,
    ) -> list[Reply]:
        self._check_not_aborted(aborts)
        data = self._session.send(commands, sync=sync)
        if background:
            data += self._session.send(background, background=True, sync=sync)
        try:
            await self._write(data)
            return await self._wait_replies(commands, len(data), extra_s, aborts, sync=sync)
        except asyncio.CancelledError:
            self._session.abandon()  # late replies are matched and dropped, not misread
            raise

    async def _wait_replies(
        self,
        commands: Sequence[Command],
        sent_bytes: int,
        extra_s: float,
        aborts: int | None,
        *,
        sync: bool = False,
    ) -> list[Reply]:
        """Wait for the replies of ``commands``; a pause of the process is not counted.

        Raises :class:`_OutOfStepError` when the session lost step meanwhile (e.g. the
        banner of a restart arrived): the replies will never be matched.
        """
        loop = asyncio.get_running_loop()
        cfg = self.config
        line_s = (sent_bytes + _REPLY_BYTES_PER_COMMAND * len(commands)) * cfg.byte_s
        timeout = cfg.timeout_s + extra_s + line_s
        deadline = loop.time() + timeout
        # A prompt reply (no HOME) whose bytes began and then stopped has lost its
        # prompt or a line end: waiting the whole timeout would not bring it.
        stall_s = None if extra_s else cfg.stall_s + cfg.write_ahead_bytes * cfg.byte_s
        rx_at_write = self._rx_count
        written_at = loop.time()
        # the first command's own reply: its line time each way (the rest may queue)
        silent_s = 2 * _REPLY_BYTES_PER_COMMAND * cfg.byte_s
        nudge = (
            stall_s is not None
            and not sync
            and all(c.expect is not dialect.Expect.DONE_OR_PROMPT for c in commands)
        )
        replies: list[Reply] = []
        while True:
            self._check_not_aborted(aborts)
            replies += self._session.pop_replies()
            if len(replies) >= len(commands):
                return replies
            if (
                stall_s is not None
                and self._rx_count > rx_at_write
                and loop.time() - max(self._last_rx, written_at) > stall_s
            ):
                raise _StallError(
                    f"the reply to {commands[len(replies)].text!r} stopped without its prompt",
                    self._session.history,
                )
            if (
                nudge
                and self._rx_count == rx_at_write
                and loop.time() - written_at > stall_s + silent_s  # type: ignore[operator]
            ):
                # not a byte back: the command's line end may have been lost or garbled,
                # the controller waiting for the rest of a line that never comes. A lone
                # CR ends that line (answered by an error, which the caller retries); if
                # the command was whole, the CR only adds a bare prompt, which is skipped.
                nudge = False
                self._stats.nudges += 1
                await self._write_quietly(b"\r")
            reason = self._session.out_of_step_reason
            if reason is not None and not sync:
                raise _OutOfStepError(f"the exchange lost step: {reason}", self._session.history)
            if self._closed:
                raise DriverUnavailable("the driver was closed", self._session.history)
            if self._link_error is not None:
                raise AclIOError(
                    f"serial link {self.url!r} lost: {self._link_error}", self._session.history
                ) from self._link_error
            now = loop.time()
            remaining = deadline - now
            if remaining <= 0:
                raise AclTimeout(
                    f"no reply to {commands[len(replies)].text!r} within {timeout:.2f} s",
                    self._session.history,
                )
            wait_s = min(remaining, _WAKE_S)
            self._event.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._event.wait(), wait_s)
            late = loop.time() - now - wait_s
            if late > self.config.pause_gap_s:
                # The process or its loop stood still (SIGSTOP, a stall, a clock
                # jump): that time was not the controller's. Drain and sync after.
                deadline += late
                self._stats.pauses += 1
                self._resync_pending = True
                _log.info("acl.pause_seen", late_s=round(late, 3))
                await asyncio.sleep(0)  # let the bytes read meanwhile reach the session

    async def _write(self, data: bytes) -> None:
        transport = self._transport
        if transport is None:
            raise DriverUnavailable(f"serial port {self.url!r} is not open", self.history)
        try:
            written = await transport.write(data)
        except AclIOError as exc:
            self._link_error = exc
            self._session.fail(str(exc))
            self._set_fault("link_lost", str(exc))
            raise AclIOError(
                f"serial link {self.url!r} lost: {exc.message}", self._session.history
            ) from exc
        if not written:
            raise AclAborted("the write was dropped: aborted by abort()", self.history)
        self._tx_count += len(data)
        self._stats.count_bytes(out=len(data))

    def _reading(self, reply: Reply) -> JointReading:
        position = dialect.parse_position(reply.lines)
        now = time.monotonic()
        self._check_jump(position.counts, now)
        reading = JointReading(
            q=self.calibration.to_radians(position.counts),
            counts=position.counts,
            stamp=now,
            cartesian=position.cartesian,
        )
        self._joints = reading
        self._jump_ref = (position.counts, now)
        return reading

    def _plausible(
        self, ref: tuple[tuple[int, ...], float], counts: Sequence[int], now: float
    ) -> bool:
        """Whether the joints could have gone from ``ref`` to ``counts`` by ``now``."""
        cfg = self.config
        reach_deg = cfg.max_joint_speed_deg_s * max(0.0, now - ref[1]) + cfg.jump_margin_deg
        axes = self.calibration.axes
        return all(
            abs(c - r) <= abs(axes[a].counts_per_deg) * reach_deg
            for a, (c, r) in enumerate(zip(counts, ref[0], strict=True))
        )

    def _garbled_reference(
        self, ref: tuple[tuple[int, ...], float], counts: Sequence[int], now: float
    ) -> bool:
        """Whether ``ref`` is beyond reach of ``counts`` in one axis only, and one
        character of that axis's number changed would bring it within reach: a
        digit or sign garbled in the reference (the arm may have moved since)."""
        if _garbled_copy(ref[0], counts):
            return True
        beyond = [a for a in range(len(counts)) if not self._plausible_axis(ref, a, counts[a], now)]
        if len(beyond) != 1:
            return False
        axis = beyond[0]
        return any(
            self._plausible_axis((ref[0], ref[1]), axis, counts[axis], now, value=v)
            for v in _one_char_variants(ref[0][axis])
        )

    def _plausible_axis(
        self,
        ref: tuple[tuple[int, ...], float],
        axis: int,
        count: int,
        now: float,
        *,
        value: int | None = None,
    ) -> bool:
        """Whether axis ``axis`` (0-based) could have gone from ``ref`` (or ``value``,
        in its place) to ``count`` by ``now``."""
        cfg = self.config
        reach_deg = cfg.max_joint_speed_deg_s * max(0.0, now - ref[1]) + cfg.jump_margin_deg
        start = ref[0][axis] if value is None else value
        return abs(count - start) <= abs(self.calibration.axes[axis].counts_per_deg) * reach_deg

    def _check_jump(self, counts: Sequence[int], now: float) -> None:
        """An encoder jump: a reading the joints cannot have reached since the last one.

        Held (raises :class:`_JumpError`) until the next reading: one that agrees
        with the last accepted one drops it (digits garbled into digits); one that
        agrees with it confirms a jump -- the controller restarted and its encoders
        count from its power-up pose (a latched restart; the reading is kept) --
        unless the last accepted reading was never confirmed by a next one and
        one character of it changed (one axis: a garbled digit or sign in the
        reference itself) puts it within reach of the two that agree, the arm
        moving or not; the reference is then replaced.
        """
        ref = self._jump_ref
        if ref is None or self._plausible(ref, counts, now):
            self._jump_candidate = None
            # the new reading vouches for the last one only if within the reach of a
            # short time: after a long stand any digits are within reach
            self._jump_ref_confirmed = ref is not None and self._plausible(
                ref, counts, min(now, ref[1] + _VOUCH_WITHIN_S)
            )
            return
        candidate = self._jump_candidate
        if candidate is not None and self._plausible(candidate, counts, now):
            self._jump_candidate = None
            if not self._jump_ref_confirmed and self._garbled_reference(ref, counts, now):
                # the reference was a one-off: read once, one character off the two
                # readings that agree since (a digit garbled into a digit or a sign)
                _log.info("acl.reading_garbled_reference", ref=list(ref[0]), now=list(counts))
                self._jump_ref_confirmed = True
                return
            self._on_restart(f"the encoders jumped from {list(ref[0])} to {list(counts)}")
            return
        self._jump_candidate = (tuple(counts), now)
        raise _JumpError(
            f"reading {list(counts)} is beyond reach of {list(ref[0])}: held until the next",
            self._session.history,
        )

    # --- internals: link ----------------------------------------------------------------------

    def _on_data(self, data: bytes) -> None:
        self._rx_count += len(data)
        self._stats.count_bytes(into=len(data))
        self._last_rx = asyncio.get_running_loop().time()
        prompts, state = self._session.prompts, self._session.state
        echoes = self._session.echoes
        answer = self._session.receive(data)
        if self._session.echoes != echoes and self._echo_off and self._connected_once:
            # NOECHO was answered, and now commands come back echoed: the controller
            # was switched on again (echo is on at power-up), its banner lost
            self._echo_off = False
            self._on_restart("the controller echoes commands again: it was switched on")
        if not self._session.pending and self._transport is not None:
            self._transport.note_line_drained()
        for reply in self._session.pop_background():
            if reply.command.verb == "A":  # an abort's own replies (the first of two is unused)
                pending_abort = self._abort_reply
                if (
                    pending_abort is not None
                    and reply.command is pending_abort[0]
                    and not pending_abort[1].done()
                ):
                    pending_abort[1].set_result(reply)
                continue
            self._on_background_reply(reply)
        if answer and self._transport is not None:
            self._session.note_sent("<cr> (page)")
            task = asyncio.get_running_loop().create_task(
                self._write_quietly(answer), name="scorbot-acl-page"
            )
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        self._on_signals()
        self._session.unsolicited.clear()
        # Wake the waiting exchange only when a reply closed or the exchange changed
        # state: a reply arrives in a few dozen chunks, and a wake-up per chunk would
        # cost more than the tick's planning.
        if self._session.prompts != prompts or self._session.state is not state:
            self._event.set()

    async def _write_quietly(self, data: bytes) -> None:
        try:
            await self._write(data)
        except AclError as exc:  # the waiting exchange sees the link error
            _log.warning("acl.page_write_failed", error=str(exc))

    def _on_error(self, exc: BaseException) -> None:
        self._link_error = exc
        self._session.fail(f"serial link failed: {exc}")
        self._set_fault("link_lost", f"serial link {self.url!r} failed: {exc}")
        self._event.set()

    async def _open(self) -> None:
        self._link_error = None
        self._echo_off = False
        self._session.reset()
        self._transport = await SerialTransport.open(
            self.url,
            baud=self.config.baud,
            xonxoff=self.config.xonxoff,
            write_timeout_s=self.config.timeout_s + 1.0,
            on_data=self._on_data,
            on_error=self._on_error,
            write_ahead_bytes=self.config.write_ahead_bytes,
        )
        if self._closed:  # closed while the port was opening (e.g. during a reconnect)
            await self._close_transport()
            raise DriverUnavailable("the driver was closed", self.history)
        if self._abort_pending:
            await self._write_pending_abort()
        # what the controller printed before the port opened arrives now: the
        # first sync waits for the line to be quiet after the open
        self._last_rx = asyncio.get_running_loop().time()

    async def _write_pending_abort(self) -> None:
        """The first bytes on a new link: the ``A`` owed since the link went down.

        ``CR A CR A CR`` before the sync, so that the arm stops the moment a byte
        can be written; the sync that follows sends one more ``A`` and waits for
        its ``Done.`` (:meth:`_open_and_prepare`).
        """
        transport = self._transport
        assert transport is not None
        data = b"\r" + dialect.encode(dialect.abort()) + dialect.encode(dialect.abort())
        self._session.note_sent("<cr> A <cr> A (owed abort, new link)")
        try:
            written_at, flush_error = await transport.write_urgent(data)
        except AclIOError as exc:
            self._link_error = exc
            self._session.fail(str(exc))
            raise
        self._tx_count += len(data)
        self._stats.count_bytes(out=len(data))
        self._stats.aborts_sent += 2
        requested = self._abort_requested_at or written_at
        self.last_abort = AbortReport(requested, written_at, True, False, flush_error)

    async def _open_and_prepare(self) -> None:
        await self._open()
        try:
            await self._sync(self.config.connect_timeout_s)
            if self._abort_pending:
                await self._deliver_abort()
                report = self.last_abort
                if report is not None and not report.confirmed:
                    self.last_abort = AbortReport(
                        report.requested_at,
                        report.written_at,
                        report.preempted,
                        True,
                        report.flush_error,
                    )
            await self._define_ring()
        except BaseException:
            await self._close_transport()
            raise
        self._clear_unlatched("link_lost", "no_answer")

    async def _close_transport(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            await transport.close()

    async def _ensure_ready(self, aborts: int | None) -> None:
        if self._closed:
            raise DriverUnavailable("the driver is closed", self.history)
        self._check_not_aborted(aborts)
        if self._transport is None or self._link_error is not None:
            if not self._connected_once:
                raise DriverUnavailable("not connected: call connect() first", self.history)
            if not self.config.auto_reconnect:
                raise DriverUnavailable(f"serial link {self.url!r} is down", self.history)
            await self._reconnect()
        if self._resync_pending:
            self._resync_pending = False
            self._session.lose_step("the process was paused")
        if self._session.state is SessionState.NEEDS_SYNC:
            self._stats.resyncs += 1
            await self._sync(max(2.0 * self.config.timeout_s, 0.5))
            self._check_not_aborted(aborts)
        if self._abort_pending:
            await self._deliver_abort()  # an A owed (a fault, an abort not confirmed) first
        if not self._ring_defined:
            await self._define_ring()

    async def _reconnect(self) -> None:
        self._connecting = True  # an abort meanwhile is written first on the new link
        try:
            await self._reconnect_with_backoff()
        finally:
            self._connecting = False

    async def _reconnect_with_backoff(self) -> None:
        cfg = self.config
        delay = cfg.backoff_initial_s
        last: AclError | None = None
        for attempt in range(cfg.reconnect_attempts):
            if attempt:
                # an owed abort does not back off: the A goes out when the port opens
                wait = cfg.owed_abort_retry_s if self._abort_pending else delay
                self._retry_now.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._retry_now.wait(), wait)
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
        """Find the prompt: NOECHO until it is answered, then once more cleanly.

        ``Done.`` or a bare prompt both answer NOECHO (controllers vary).
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        last: BaseException | None = None
        session = self._session
        while loop.time() < deadline:
            await self._quiet(deadline)
            if session.state is SessionState.ERROR:
                raise AclIOError(f"serial link {self.url!r} lost", self.history)
            session.begin_sync()
            try:
                first = await self._send_and_wait([dialect.noecho()], 0.0, sync=True)
                check_reply(first[0], session.history)
                if not first[0].lines:  # a bare prompt: maybe a stale one; let the line settle
                    await self._quiet(deadline)
                    session.begin_sync()
                second = await self._send_and_wait([dialect.noecho()], 0.0, sync=True)
                if not second[0].lines:  # nothing may follow a bare-prompt answer
                    received = self._rx_count
                    await self._quiet(deadline)
                    if self._rx_count != received:
                        raise AclIOError("more input after the NOECHO answer: out of step")
            except (AclTimeout, ControllerError) as exc:
                last = exc
                continue
            except AclAborted as exc:  # another abort dropped our write: sync again
                last = exc
                continue
            except AclIOError as exc:
                if self._link_error is not None:
                    raise
                last = exc
                continue
            if second[0].lines in (("Done.",), ()):
                session.synced()
                self._syncs += 1
                self._echo_off = True
                return
            last = AclIOError(f"unexpected reply to NOECHO: {second[0].lines!r}")
        raise AclTimeout(
            f"no prompt from the controller on {self.url!r} within {timeout_s:.1f} s"
            + (f" ({last})" if last else ""),
            session.history,
        ) from last

    async def _define_ring(self) -> None:
        """``DIMP W[44]`` (lock held, in step): the ring's vector, and what it says.

        ``Done.`` means the controller did not hold the vector: :attr:`points_created`
        at the first connect; a restart (latched) once this driver had defined it.
        A reply garbled on the way (or a command the controller could not read) is
        tried again, twice.
        """
        cfg = self.config
        command = dialect.dimp(cfg.point_name, self._ring.vector_length)
        last: AclError | None = None
        for _ in range(3):
            replies = await self._send_and_wait([command], 0.0)
            try:
                check_reply(replies[0], self._session.history)
            except ControllerError as exc:
                if exc.kind in _NOT_GARBLING:
                    self._on_controller_error(exc, command)
                    raise
                last = exc
                continue
            except AclIOError as exc:
                self._note_garbled(exc)
                last = exc
                continue
            created = any(dialect.is_done(line) for line in replies[0].lines)
            self._ring_defined = True
            if created and self._points_defined_here and self._ring.full_slots:
                # a DIMP garbled on the way can define another vector: ask a slot
                if await self._points_lost(self._ring, self._aborts):
                    self._ring_defined = True  # the DIMP above defined it anew
            elif created and self._points_defined_here:
                self._on_restart(
                    "the controller no longer held the driver's points (DIMP defined them anew)",
                    resync=False,
                )
                self._ring_defined = True
            elif created:
                self.points_created = True
            self._points_defined_here = True
            self._ring.forget()
            return
        assert last is not None
        raise last


def describe(driver: ScorbotDriver) -> dict[str, Any]:
    """A JSON-ready summary of the driver's state (for status commands and logs)."""
    fault = driver.fault
    joints = driver.joints
    return {
        "url": driver.url,
        "connected": driver.connected,
        "banner_seen": driver.banner_seen,
        "state": driver.state.value,
        "homed": driver.homed,
        "needs_home": driver.needs_home,
        "points_created": driver.points_created,
        "abort_pending": driver.abort_pending,
        "fault": None
        if fault is None
        else {
            "kind": fault.kind,
            "detail": fault.detail,
            "line": fault.line,
            "latched": fault.latched,
        },
        "q": None if joints is None else list(joints.q),
        "counts": None if joints is None else list(joints.counts),
        "stats": driver.stats.as_dict(),
    }
