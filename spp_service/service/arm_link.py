"""The service's hold on its arm: one driver at a time, exchanges that can be abandoned.

:class:`ArmLink` owns the current :class:`~spp_service.service.arm.Arm` (a new
one after each reconnect), the lock that orders the tick's exchanges against
a reconnect or a reset, and the exchange in flight. The e-stop never takes
that lock: :meth:`ArmLink.abort_soon` abandons the exchange in flight (its
task is cancelled, which frees the driver) and sends the abort in a task of
its own, so ``A`` goes out at once (an arm that can, :class:`~.arm.StopsAtOnce`,
writes it from the call itself: a busy loop does not delay it until that task
starts). With no arm at all (a reconnect gap: the old one closed, no new one
yet) the abort is owed: a task of its own opens the line as soon as it can
(every arm writes ``A`` first when it opens; the port is tried every 10 ms,
never backing off) and reports where the arm stopped; an arm being opened is
aborted without waiting for its open.

Reconnects are bounded: every exchange that fails counts, a good one resets
the count. After ``max_failures`` in a row the next failing exchange raises a
latched ``ArmFaultError(kind="line_unusable")`` and automatic reconnects
(``connect(servo_on=False)``) are refused until an operator's reset (a
connect with the servo on); reconnects back off (``backoff_initial_s``
doubling to ``backoff_max_s``) from the second failure on.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

import structlog

from spp_service.service.arm import Arm, ArmFaultError, Opened, Reading, StopsAtOnce

log = structlog.get_logger(__name__)

T = TypeVar("T")


class ArmLink:
    """The arm made by ``factory``, opened by :meth:`connect`, closed by :meth:`close`."""

    def __init__(
        self,
        factory: Callable[[], Arm],
        *,
        max_failures: int = 6,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        owed_abort_poll_s: float = 0.01,
    ) -> None:
        self._factory = factory
        self._max_failures = max_failures
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._owed_abort_poll_s = owed_abort_poll_s
        self._failures = 0  # failed exchanges and opens since the last good exchange
        self._courier: asyncio.Task[None] | None = None  # delivers an abort owed in a gap
        self._arm: Arm | None = None
        self._opening: Arm | None = None  # being opened (maybe homing): an abort reaches it
        self._lock = asyncio.Lock()
        self._io: asyncio.Task[object] | None = None
        self._aborting: asyncio.Task[None] | None = None
        self._abandons = 0  # counts abandon() calls: an exchange knows it was abandoned

    @property
    def connected(self) -> bool:
        return self._arm is not None

    @property
    def aborting(self) -> bool:
        """Whether an abort is still on its way (the arm's position is not known yet)."""
        return self._aborting is not None or self._courier is not None

    @property
    def failures(self) -> int:
        """Failed exchanges and opens in a row (a good exchange resets it)."""
        return self._failures

    @property
    def exhausted(self) -> bool:
        """Whether automatic reconnects are refused (``max_failures`` reached) until a
        connect with the servo on (an operator's reset)."""
        return self._failures >= self._max_failures

    async def connect(self, servo_on: bool, home: bool) -> Opened:
        """Close the current arm (if any) and open a new one; ArmFaultError if it fails.

        ``servo_on`` (the start, an operator's reset) tries at once and clears the
        failure count. Otherwise (an automatic reconnect) it backs off after
        repeated failures, and once :attr:`exhausted` it raises a latched
        ``line_unusable`` fault without touching the line.
        """
        if servo_on:
            self._failures = 0
        elif self.exhausted:
            raise ArmFaultError(
                f"the line failed {self._failures} times in a row: no more reconnects "
                "until an operator's reset",
                "line_unusable",
                latched=True,
            )
        elif self._failures > 1:
            delay = self._backoff_initial_s * 2.0 ** (self._failures - 2)
            await asyncio.sleep(min(delay, self._backoff_max_s))
        try:
            return await self._connect(servo_on, home)
        except ArmFaultError:
            self._failures += 1
            raise

    async def _connect(self, servo_on: bool, home: bool) -> Opened:
        async with self._lock:
            old, self._arm = self._arm, None
            if old is not None:
                await old.close()
            arm = self._factory()
            self._opening = arm
            try:
                opened = await arm.open(servo_on=servo_on, home=home)
            except BaseException:
                await arm.close()
                raise
            finally:
                self._opening = None
            self._arm = arm
            return opened

    async def exchange(self, make: Callable[[Arm], Awaitable[T]]) -> T | None:
        """Run one exchange (``make(arm)``) as the abandonable task; None when it was
        abandoned (:meth:`abandon`) or not run because an abort is on the line.
        Raises ArmFaultError."""
        arm = self._arm
        if arm is None:
            raise ArmFaultError("arm not connected", "link_lost")
        if self._aborting is not None:
            return None  # an abort is on the line; it reads where the arm stopped

        async def run() -> T:
            async with self._lock:
                return await make(arm)

        abandons = self._abandons
        io = asyncio.create_task(run(), name="arm-io")
        self._io = io
        try:
            await asyncio.wait({io})
        except asyncio.CancelledError:
            io.cancel()
            raise
        finally:
            self._io = None
        if io.cancelled() or self._abandons != abandons:
            # abandoned: whatever it ended with (the driver may end it with an "aborted"
            # error) is no fault; the abort's own outcome says how the line is
            if not io.cancelled():
                io.exception()  # retrieved: an abandoned exchange's error is expected
            return None
        exc = io.exception()
        if isinstance(exc, ArmFaultError):
            self._failures += 1
            if self.exhausted and not exc.latched:
                raise ArmFaultError(
                    f"{exc} (the line failed {self._failures} times in a row: held until "
                    "an operator's reset)",
                    "line_unusable",
                    latched=True,
                    needs_home=exc.needs_home,
                ) from exc
            raise exc
        self._failures = 0
        return io.result()

    def abandon(self) -> None:
        """Abandon the exchange in flight (its task ends with CancelledError)."""
        self._abandons += 1
        io = self._io
        if io is not None and not io.done():
            io.cancel()

    def abort_soon(
        self,
        tasks: asyncio.TaskGroup,
        why: str,
        stopped: Callable[[Reading | None], None],
        failed: Callable[[ArmFaultError], None],
    ) -> None:
        """Abandon the exchange in flight and send the abort in its own task; then
        ``stopped(reading)`` with where the arm stands (None: the abort went through
        but the reading after it failed), or ``failed(fault)`` (a dead line). An arm
        still being opened (homing, say) is aborted too; with no arm at all it does
        nothing (a new one aborts on open)."""
        self.abandon()
        if self._arm is None and self._opening is not None:
            # being opened: its first write is the A (the open aborts first); aborting it
            # now stops a homing sweep and never waits for the open to finish
            self._aborting = tasks.create_task(
                self._abort_opening(self._opening, why), name="abort"
            )
            return
        arm = self._arm
        if arm is None:
            if self._courier is None:
                self._courier = tasks.create_task(
                    self._deliver_owed_abort(why, stopped), name="abort-owed"
                )
            return
        if isinstance(arm, StopsAtOnce):
            try:
                arm.stop_now()  # the A goes out now, not when the abort's task starts
            except Exception as exc:  # the abort's task below writes it again anyway
                log.warning("driver.stop_now_failed", why=why, error=str(exc))
        self._aborting = tasks.create_task(
            self._abort(arm, why, stopped, failed, tasks), name="abort"
        )

    async def _abort_opening(self, arm: Arm, why: str) -> None:
        try:
            await arm.stop()  # returns at once while the port opens (its first write is A)
            log.info("driver.aborted", why=why, during="open")
        except ArmFaultError as exc:  # the open under way writes the A first anyway
            log.info("driver.abort_owed", why=why, error=str(exc))
        finally:
            if self._aborting is asyncio.current_task():  # not a newer abort's task
                self._aborting = None

    async def _deliver_owed_abort(
        self, why: str, stopped: Callable[[Reading | None], None], dead: Arm | None = None
    ) -> None:
        """No arm (a reconnect gap): open one as soon as the line lets us (its first
        write is ``A``), then report where the arm stopped. Ends when an arm is open
        (this one or the service's own reconnect: every open aborts first).

        The port is tried every ``owed_abort_poll_s`` (10 ms), with no backoff: the
        stop must reach the arm within a poll of the line's return, however long the
        outage (a failed open of a missing device costs microseconds). ``dead``: the
        current arm, whose line failed: it is closed and replaced, as a reconnect
        would."""
        tries = 0
        try:
            while True:
                async with self._lock:
                    if self._arm is not None and self._arm is not dead:
                        return  # opened meanwhile: its open wrote the A first
                    if self._arm is not None:
                        old, self._arm = self._arm, None
                        await old.close()
                    arm = self._factory()
                    self._opening = arm
                    try:
                        opened = await arm.open(servo_on=False, home=False)
                    except ArmFaultError as exc:
                        await arm.close()
                        if not tries:  # once per gap: the port is tried every 10 ms
                            log.info("driver.abort_owed", why=why, error=str(exc))
                        tries += 1
                        opened = None
                    finally:
                        self._opening = None
                    if opened is not None:
                        self._arm = arm
                        log.info("driver.aborted", why=why, during="reconnect gap", tries=tries)
                        stopped(opened.reading)
                        return
                await asyncio.sleep(self._owed_abort_poll_s)
        finally:
            self._courier = None

    async def _abort(
        self,
        arm: Arm,
        why: str,
        stopped: Callable[[Reading | None], None],
        failed: Callable[[ArmFaultError], None],
        tasks: asyncio.TaskGroup,
    ) -> None:
        stood = False
        try:
            await arm.stop()
            log.info("driver.aborted", why=why)
            stood = True
            async with self._lock:
                if self._arm is arm:
                    stopped(await arm.read())
        except ArmFaultError as exc:
            if stood and exc.kind is None and not exc.latched and not exc.needs_home:
                # the A was confirmed; only the reading after it failed (a garbled
                # reply, or a newer abort cut it short): no line fault -- where the arm
                # stands is confirmed afresh by readings before anything moves
                log.warning("driver.read_after_abort_failed", why=why, error=str(exc))
                stopped(None)
                return
            failed(exc)
            if exc.kind == "link_lost" and self._courier is None and self._arm is arm:
                # the arm's line is gone (a reconnect not tried yet): the abort is owed
                # to whichever arm opens next, and a courier opens one the moment it can
                self._courier = tasks.create_task(
                    self._deliver_owed_abort(why, stopped, dead=arm), name="abort-owed"
                )
        finally:
            if self._aborting is asyncio.current_task():  # not a newer abort's task
                self._aborting = None

    async def stop(self) -> None:
        """Abandon the exchange in flight and abort motion (at shutdown); a failure is
        logged (the line may be gone already)."""
        self.abandon()
        arm = self._arm
        if arm is None:
            return
        try:
            await arm.stop()
        except ArmFaultError as exc:
            log.warning("driver.stop_failed", error=str(exc))

    async def close(self) -> None:
        """Release the line (idempotent)."""
        arm, self._arm = self._arm, None
        if arm is not None:
            await arm.close()

    def take_usage(self) -> tuple[int, float]:
        """Bytes and seconds on the line since the last call ((0, 0.0) when unconnected)."""
        return self._arm.take_usage() if self._arm is not None else (0, 0.0)
