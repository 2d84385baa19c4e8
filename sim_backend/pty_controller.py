"""The emulated Scorbot controller on a real pseudo-terminal (the I/O shell).

:class:`SimController` opens a pty (``os.openpty``), puts it in raw mode and
runs :class:`~sim_backend.controller.ControllerModel` on one background
thread (``sim-controller``). A driver opens the pty's slave path -- or the
symlink given as ``link`` -- with pyserial exactly as it would open
``/dev/ttyS0``::

    with SimController(SimConfig(homing_s=0.2), link=tmp_path / "scorbot") as sim:
        driver = ScorbotDriver(sim.port, ...)
        ...
        sim.joint_radians()   # the true joint state, for comparison

Line pacing: a pty has no baud rate, so the shell paces both directions at
``config.baud`` (8N1, ``baud/10`` bytes per second): it reads the host's
bytes from the pty no faster than the line could carry them -- so bytes
not yet "sent" wait in the kernel, as in a UART's output buffer, and a host
``tcflush`` (pyserial ``reset_output_buffer``) discards them -- and writes
output no faster than the line could send it. A driver that sends too much
falls visibly behind. With ``config.xonxoff`` the host's XOFF pauses output
until XON.

Fault injection (see :mod:`sim_backend.faults` for the byte-level ones):

* :attr:`faults` (:class:`LineFaults`): split, delay, drop or garble output
  bytes, mute (stop answering), one-shot drop/garble of a pattern, and a
  pymodbus-style manipulator; drop or garble the host's bytes before the
  controller hears them (``input_drop_rate``, ``input_garble_rate``,
  :meth:`garble_next_input`) -- change it with :meth:`set_faults`,
  :meth:`drop_next`, :meth:`garble_next`, :meth:`clear_faults`.
* :meth:`unplug` closes the pty and removes the link (the driver's port
  gets EIO); :meth:`replug` makes a new pty and points the link at it; the
  controller's state survives, as when a cable is pulled and pushed back.
* :meth:`power_cycle` resets the controller (servo off, echo on, points and
  moves forgotten -- ``keep_points=True`` keeps the points --, not homed,
  encoders at the power-up pose) and prints the banner again. With
  ``powered=False`` the controller starts switched off (it hears nothing and
  says nothing) and :meth:`power_cycle` switches it on: a driver that opened
  the line first then sees the whole banner while it waits.
* :meth:`inject_error` answers the next command with a given ``***`` line;
  :meth:`inject_impact` trips impact protection (motion stops, servo off).

Not modelled: anything electrical (baud mismatch, framing, parity, breaks,
modem lines), a second host on the same line, the kernel-level tty buffer
limits of a real UART. Bad input (garbage, over-long lines, unknown
commands) is answered with error lines and never stops the thread; an
unexpected exception inside the model is logged, counted in
:attr:`internal_errors` and the model keeps running.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import select
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import structlog

from sim_backend.config import SimConfig
from sim_backend.controller import ControllerModel, TraceEvent
from sim_backend.errors import SimLinkError
from sim_backend.faults import LineFaults, Manipulator

_log = structlog.get_logger(__name__)

XON = 0x11
XOFF = 0x13
#: Wake-up granularity while bytes are in flight (s): about 4 bytes at 9600 baud.
_PACE_S = 0.004
#: Longest sleep when nothing is in flight (s).
_IDLE_S = 0.1
#: Output kept while nobody reads the line (bytes); older output is dropped.
_MAX_TX_BACKLOG = 64 * 1024


class SimController:
    """An emulated ACL controller on a pty; a context manager giving :attr:`port`.

    Args:
        config: what to emulate (defaults: docs/design.md §2/§7).
        link: optional path of a symlink to the pty's slave (made on start,
            re-pointed on :meth:`replug`, removed on close).
        faults: initial line faults (none by default).
        clock: monotonic time source (s).
        powered: False to start switched off, until :meth:`power_cycle`.
    """

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        link: str | Path | None = None,
        faults: LineFaults | None = None,
        clock: Callable[[], float] = time.monotonic,
        powered: bool = True,
    ) -> None:
        self.config = config or SimConfig()
        self._link = Path(link) if link is not None else None
        self.faults = faults or LineFaults()
        self._clock = clock
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._byte_s = 10.0 / self.config.baud
        self._model = ControllerModel(self.config, clock())
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path: str | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._requests: deque[tuple[Callable[[], None], threading.Event]] = deque()
        self._rx_clock = 0.0
        self._rx_idle = True  # no byte waits: the next one starts a fresh spell
        self._tx: deque[tuple[float, bytes]] = deque()
        self._tx_clock = 0.0
        self._xoff = False
        self.bytes_in = 0
        self.bytes_ignored = 0  # heard while muted or switched off, and thrown away
        self.bytes_out = 0
        self.internal_errors = 0
        self.unplugged = False
        self._powered = powered

    # --- life cycle -----------------------------------------------------------------------

    def start(self) -> SimController:
        """Open the pty, make the link, print the banner and start the thread.

        Raises:
            SimLinkError: the pty or the link cannot be made.
        """
        if self._thread is not None:
            return self
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        try:
            self._open_pty()
        except BaseException:
            self._close_pipe()
            raise
        if self._powered:
            self._model.power_up(self._clock())
        self._thread = threading.Thread(target=self._run, name="sim-controller", daemon=True)
        self._thread.start()
        _log.info("sim_controller.started", pty=self._slave_path, link=str(self._link))
        return self

    def close(self) -> None:
        """Stop the thread, close the pty and remove the link (idempotent)."""
        thread = self._thread
        if thread is not None:
            with self._lock:
                self._stopping = True
            self._wake()
            thread.join()
            self._thread = None
        self._close_pty()
        self._close_pipe()

    def __enter__(self) -> SimController:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def port(self) -> str:
        """What a driver opens: the link if there is one, else the pty's slave path."""
        if self._link is not None:
            return str(self._link)
        if self._slave_path is None:
            raise SimLinkError("the emulator has no pty (not started, or unplugged)")
        return self._slave_path

    @property
    def slave_path(self) -> str | None:
        """The current pty slave path (None while unplugged)."""
        return self._slave_path

    # --- the truth, for tests ----------------------------------------------------------------

    def joint_counts(self) -> tuple[float, ...]:
        """The arm's true joint positions now (encoder counts)."""
        with self._lock:
            return self._model.joint_counts(self._clock())

    def joint_radians(self) -> tuple[float, ...]:
        """The arm's true joint positions now (radians)."""
        with self._lock:
            return self._model.joint_radians(self._clock())

    def state(self) -> dict[str, Any]:
        """A snapshot: servo, homed, echo, gripper_open, speed_percent, moving, queued,
        points (name -> list of 5 counts or None), commands_run, errors_answered."""
        with self._lock:
            m = self._model
            now = self._clock()
            return {
                "servo": m.servo,
                "homed": m.homed,
                "echo": m.echo,
                "gripper_open": m.gripper_open,
                "speed_percent": m.speed_percent,
                "moving": m.motion.moving(now),
                "queued": m.motion.queued(),
                "points": {k: [list(p) for p in v] for k, v in m.points.items()},
                "commands_run": m.commands_run,
                "errors_answered": m.errors_answered,
            }

    @property
    def idle(self) -> bool:
        """True when no byte waits to cross the line in either direction."""
        with self._lock:
            return not self._tx and not self._model.has_output and self._input_waiting() == 0

    def command_log(self) -> list[tuple[float, str]]:
        """The last command lines the controller ran, with the clock time each ran at
        (upper case, single spaces; e.g. ``(t, "A")``)."""
        with self._lock:
            return list(self._model.command_log)

    def move_log(self) -> list[tuple[float, tuple[int, ...]]]:
        """The target (encoder counts) of every move the controller queued, with the
        clock time it was queued at (kept across power cycles, like :meth:`command_log`)."""
        with self._lock:
            return list(self._model.move_log)

    def trace(self, since: float = -math.inf) -> list[TraceEvent]:
        """The tap on the line: the controller's moves (with where the arm stood),
        aborts, homings and power-ups from clock time ``since`` on (kept across power
        cycles; the last million events)."""
        with self._lock:
            return [e for e in self._model.trace if e.t >= since]

    def _input_waiting(self) -> int:
        """Bytes the host wrote that have not crossed the line yet (lock held)."""
        master = self._master
        if master is None:
            return 0
        try:
            raw = fcntl.ioctl(master, termios.FIONREAD, b"\0\0\0\0")
        except OSError:
            return 0
        return int.from_bytes(raw, "little")

    def wait_for(self, predicate: Callable[[SimController], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds (checked after every step); False on timeout."""
        deadline = self._clock() + timeout_s
        while True:
            if predicate(self):
                return True
            remaining = deadline - self._clock()
            if remaining <= 0:
                return False
            with self._changed:
                self._changed.wait(min(remaining, _IDLE_S))

    # --- faults ------------------------------------------------------------------------------

    def set_faults(self, **changes: Any) -> None:
        """Change :class:`LineFaults` fields, e.g. ``set_faults(split_bytes=1, delay_s=0.05)``.

        Raises:
            SimConfigError: an unknown field or an invalid value.
        """
        with self._lock:
            for name, value in changes.items():
                if name.startswith("_") or not hasattr(self.faults, name):
                    from sim_backend.errors import SimConfigError

                    raise SimConfigError(f"unknown fault {name!r}")
                setattr(self.faults, name, value)
            self.faults.validate()
            if "seed" in changes:
                self.faults._rng.seed(self.faults.seed)

    def set_manipulator(self, manipulator: Manipulator | None) -> None:
        """Apply ``manipulator(chunk) -> [chunks]`` to every output chunk (None removes it)."""
        with self._lock:
            self.faults.manipulator = manipulator

    def clear_faults(self) -> None:
        """Remove every line fault."""
        with self._lock:
            self.faults.reset()

    def drop_next(self, pattern: bytes) -> None:
        """Lose the next occurrence of ``pattern`` in the output."""
        with self._lock:
            self.faults.drop_next(pattern)

    def garble_next(self, pattern: bytes, replacement: bytes) -> None:
        """Replace the next occurrence of ``pattern`` in the output by ``replacement``."""
        with self._lock:
            self.faults.garble_next(pattern, replacement)

    def garble_next_input(self, pattern: bytes, replacement: bytes) -> None:
        """Replace the next ``pattern`` the host sends by ``replacement`` before the
        controller hears it (e.g. one digit of a SETPV value)."""
        with self._lock:
            self.faults.garble_next_input(pattern, replacement)

    def inject_error(self, line: str, command: str | None = None) -> None:
        """Answer the next command (or the next ``command``) with ``line`` (e.g. ``*** ...``)."""
        with self._lock:
            self._model.inject_error(line, command)

    def inject_impact(self, axis: int) -> None:
        """Trip impact protection on ``axis`` (1..5): stop, servo off, error on next command."""
        with self._lock:
            self._model.inject_impact(axis, self._clock())

    def power_cycle(self, *, keep_points: bool = False) -> None:
        """Reset the controller and print the banner again (the pty stays); switch
        it on if it was off.

        The servo goes off, echo on, queued moves are dropped, the arm is not
        homed and its encoders read the power-up pose (``config.initial_deg``):
        a jump for a driver that had read them before. ``keep_points``: the
        defined points survive (a controller whose battery-backed memory held);
        by default they are lost.
        """
        with self._lock:
            now = self._clock()
            old = self._model
            self._model = ControllerModel(self.config, now)
            if keep_points:
                self._model.points = old.points
            # the logs are the emulator's, not the controller's memory: they go on
            self._model.command_log.extend(old.command_log)
            self._model.move_log.extend(old.move_log)
            self._model.trace.extend(old.trace)
            self._tx.clear()
            self._model.power_up(now)
            self._powered = True
        self._wake()

    def unplug(self) -> None:
        """Close the pty and remove the link, as if the cable were pulled."""
        self._in_thread(self._close_pty)
        self.unplugged = True

    def replug(self) -> None:
        """Make a new pty (and point the link at it); the controller state is kept."""
        error: list[BaseException] = []

        def reopen() -> None:
            try:
                self._open_pty()
            except BaseException as exc:  # reported to the caller below
                error.append(exc)

        self._in_thread(reopen)
        if error:
            raise error[0]
        self.unplugged = False

    # --- internals ---------------------------------------------------------------------------

    def _in_thread(self, action: Callable[[], None]) -> None:
        """Run ``action`` on the emulator thread (fds are only opened/closed there)."""
        if self._thread is None:
            action()
            return
        done = threading.Event()
        with self._lock:
            self._requests.append((action, done))
        self._wake()
        done.wait()

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._wake_w, b"x")

    def _open_pty(self) -> None:
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise SimLinkError(f"cannot open a pseudo-terminal: {exc}") from exc
        tty.setraw(slave)
        os.set_blocking(master, False)
        path = os.ttyname(slave)
        if self._link is not None:
            tmp = self._link.with_name(self._link.name + f".tmp{os.getpid()}")
            try:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(path)
                os.replace(tmp, self._link)
            except OSError as exc:
                os.close(master)
                os.close(slave)
                raise SimLinkError(f"cannot make the link {str(self._link)!r}: {exc}") from exc
        self._master, self._slave, self._slave_path = master, slave, path
        self._tx.clear()

    def _close_pty(self) -> None:
        if self._link is not None and self._slave_path is not None:
            with contextlib.suppress(OSError):
                if os.readlink(self._link) == self._slave_path:
                    self._link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._slave_path = None
        self._tx.clear()

    def _close_pipe(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._wake_r = self._wake_w = -1

    def _run(self) -> None:
        while True:
            with self._lock:
                while self._requests:
                    action, done = self._requests.popleft()
                    try:
                        action()
                    finally:
                        done.set()
                if self._stopping:
                    return
                now = self._clock()
                try:
                    self._pump(now)
                except Exception:  # the emulator must survive anything; counted and logged
                    self.internal_errors += 1
                    _log.exception("sim_controller.internal_error")
                timeout = self._timeout(now)
                master = self._master
                if master is not None and not self._deaf() and self._rx_credit(now) < 1:
                    master = None  # the line is busy: the next byte waits in the kernel
                self._changed.notify_all()
            fds = [self._wake_r] if master is None else [self._wake_r, master]
            try:
                readable, _, _ = select.select(fds, [], [], timeout)
            except OSError:
                continue
            if self._wake_r in readable:
                with contextlib.suppress(BlockingIOError, OSError):
                    os.read(self._wake_r, 4096)
            if master is not None and master in readable:
                self._read(master)

    def _rx_credit(self, now: float) -> int:
        """Bytes the line could have delivered by ``now`` since the last one crossed."""
        if self._rx_idle:
            return 1  # an idle line saves no credit: the next byte may cross at once
        return int((now - self._rx_clock) / self._byte_s + 1e-6)

    def _read(self, master: int) -> None:
        with self._lock:
            if self._master != master:
                return
            deaf = self._deaf()
            now = self._clock()
            if self._rx_idle:
                self._rx_clock = now - self._byte_s  # the first byte after a quiet spell
                self._rx_idle = False
            credit = 4096 if deaf else self._rx_credit(now)
        if credit <= 0:
            return
        try:
            data = os.read(master, credit)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                _log.warning("sim_controller.read_error", error=str(exc))
            # EIO: no process has the slave open any more; nothing to read.
            time.sleep(0.01)
            return
        with self._lock:
            if self._master != master:
                self._rx_idle = True
                return  # unplugged or replugged meanwhile
            if self._deaf():
                self._rx_idle = True
                self.bytes_ignored += len(data)
                return  # muted or off: heard and thrown away
            self._rx_clock += len(data) * self._byte_s
            self.bytes_in += len(data)
            heard = self.faults.apply_input(data)
            self._rx_idle = self._input_waiting() == 0
            if self.config.xonxoff:
                for byte in data:
                    if byte == XOFF:
                        self._xoff = True
                    elif byte == XON:
                        self._xoff = False
            self._model.feed(heard)

    def _deaf(self) -> bool:
        """True while input is thrown away: muted, or switched off (lock held)."""
        return self.faults.mute or not self._powered

    def _pump(self, now: float) -> None:
        if not self._powered:
            return  # switched off: nothing runs, nothing is sent
        out = self._model.step(now)
        if out:
            at = now + self.faults.delay_s
            for chunk in self.faults.apply(out):
                self._tx.append((at, chunk))
                at += self.faults.split_gap_s if self.faults.split_bytes else 0.0
        self._send(now)

    def _send(self, now: float) -> None:
        master = self._master
        if master is None or self._xoff:
            return
        while self._tx and self._tx[0][0] <= now:
            at, chunk = self._tx[0]
            if self._tx_clock < at - self._byte_s:
                self._tx_clock = at - self._byte_s  # an idle line saves no credit
            budget = int((now - self._tx_clock) / self._byte_s + 1e-6)
            if budget <= 0:
                return
            piece = chunk[:budget]
            try:
                written = os.write(master, piece)
            except BlockingIOError:
                return
            except OSError as exc:
                _log.warning("sim_controller.write_error", error=str(exc))
                self._tx.clear()
                return
            self.bytes_out += written
            self._tx_clock += written * self._byte_s
            if written < len(chunk):
                self._tx[0] = (at, chunk[written:])
            else:
                self._tx.popleft()
        backlog = sum(len(c) for _, c in self._tx)
        while backlog > _MAX_TX_BACKLOG and self._tx:
            backlog -= len(self._tx.popleft()[1])

    def _timeout(self, now: float) -> float:
        waits = [_IDLE_S]
        if self._rx_credit(now) < 1:
            waits.append(max(_PACE_S, self._rx_clock + self._byte_s - now))
        if self._tx and not self._xoff:
            due = max(self._tx[0][0], self._tx_clock + self._byte_s)
            waits.append(max(_PACE_S, due - now))
        wake = self._model.wake_at()
        if wake is not None:
            waits.append(max(0.0, wake - now))
        return min(waits)
