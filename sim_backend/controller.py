"""The emulated ACL controller as a pure state machine (bytes and time in, bytes out).

:class:`ControllerModel` knows the docs/design.md §7 dialect and nothing about
ptys or threads: the I/O shell (:mod:`sim_backend.pty_controller`) feeds it
the bytes that have crossed the line (:meth:`feed`), calls :meth:`step` with
the current monotonic time and sends what it returns.

Behaviour (what a driver sees):

* Power-up prints the banner (last line ``SYSTEM READY!``) then the prompt
  ``>``; echo is on. Every received character is echoed while echo is on
  (CR as CRLF); LF is ignored; BS/DEL erase the last character.
* A command line ends with CR. Its output lines end in CRLF, then the
  prompt. An empty line gives just the prompt. Commands are case-insensitive.
* While HOME or MOVED runs, input waits in the buffer (typed-ahead commands
  run afterwards, in order).
* The command table of docs/design.md §7: CON, COFF, ECHO, NOECHO, HOME,
  DIMP name[n], DEFP name, SETPV name[i] axis counts, MOVE / MOVED name[i]
  [dur], CLRBUF, A, SPEED n, OPEN, CLOSE, LISTPV POSITION (and LISTPV of a
  defined point).
* Errors: ``*** UNKNOWN COMMAND`` (also for over-long lines and garbage),
  ``*** POSITION NOT DEFINED`` (unknown point, index out of its vector, or a
  point with an axis never set), ``*** OUT OF RANGE AXIS n`` (MOVE target
  outside the joint limits), ``*** CONTROL DISABLED`` (MOVE/MOVED/HOME with
  servo off), ``*** IMPACT PROTECTION AXIS n`` (after :meth:`inject_impact`),
  plus two of our own: ``*** BAD PARAMETER`` (a malformed or out-of-range
  argument, e.g. ``SPEED 500``) and ``*** MOVE BUFFER FULL``; with
  ``config.require_home``, ``*** HOME NOT DONE`` for MOVE/MOVED before HOME.
* :attr:`command_log` keeps the last command lines with the time each ran
  (for measuring when a command reached the controller); :attr:`move_log`
  the target (counts) of every move it queued, with the time; :attr:`trace`
  (a tap on the line for long soaks, the last million events) every move
  queued with where the arm was and whether it stood, every ``A`` run, every
  homing completed and every power-up (:class:`TraceEvent`).
* MOVE copies the point's counts when it is queued (later SETPVs do not
  change a queued move).

Not modelled: dynamics (moves are linear in joints, instantaneous start and
stop), the gripper's travel time and the axis-6 encoder, Cartesian moves,
ACL programs and variables, axis groups, controller-side homing-switch search
(HOME is a timed move to encoder zero), persistence across power cycles.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from sim_backend.config import SimConfig
from sim_backend.motion import Motion

N_AXES = 5
CRLF = b"\r\n"
BS = (0x08, 0x7F)
XON = 0x11
XOFF = 0x13

#: Events kept in :attr:`ControllerModel.trace`.
_TRACE = 1_000_000


@dataclass(frozen=True)
class TraceEvent:
    """One event of :attr:`ControllerModel.trace`.

    ``kind``: ``"move"`` (a MOVE/MOVED queued: ``target`` its counts,
    ``position`` the true joint counts when it was queued, ``standing`` no
    move was running or queued then), ``"abort"`` (an ``A`` ran), ``"homed"``
    (a HOME completed), ``"power_up"`` (the controller was switched on). ``t``:
    the clock time (s).
    """

    t: float
    kind: str
    target: tuple[int, ...] = ()
    position: tuple[float, ...] = ()
    standing: bool = False


#: Command lines kept in :attr:`ControllerModel.command_log`.
_COMMAND_LOG = 2000

_POINT_RE = re.compile(r"([A-Z][A-Z0-9_]{0,9})(?:\[(\d{1,4})\])?")
_INT_RE = re.compile(r"[+-]?\d{1,9}")

ERR_UNKNOWN = "*** UNKNOWN COMMAND"
ERR_NOT_DEFINED = "*** POSITION NOT DEFINED"
ERR_DISABLED = "*** CONTROL DISABLED"
ERR_BAD_PARAMETER = "*** BAD PARAMETER"
ERR_BUFFER_FULL = "*** MOVE BUFFER FULL"
ERR_NOT_HOMED = "*** HOME NOT DONE"
WARN_EXISTS = "*** WARNING *** point already exists."
DONE = "Done."
HOMED = "Homing complete(robot)."


class _CommandError(Exception):
    def __init__(self, line: str) -> None:
        super().__init__(line)
        self.line = line


@dataclass
class _Busy:
    until: float
    reply: list[str]
    on_done: Callable[[], None] | None = None


class ControllerModel:
    """The emulated controller's state and command interpreter."""

    def __init__(self, config: SimConfig, now: float) -> None:
        self.config = config
        cal = config.calibration
        initial = [
            cal.axis_counts(i + 1, math.radians(d)) for i, d in enumerate(config.initial_deg)
        ]
        speed = [v * cal.axes[i].counts_per_deg for i, v in enumerate(config.max_speed_deg_s)]
        self.motion = Motion(initial, speed)
        self._limits_counts = []
        for i, (low, high) in enumerate(config.limits_deg):
            a = cal.axis_counts(i + 1, math.radians(low))
            b = cal.axis_counts(i + 1, math.radians(high))
            self._limits_counts.append((min(a, b), max(a, b)))
        self.echo = config.echo_at_power_up
        self.servo = False
        self.homed = False
        self.gripper_open = True
        self.speed_percent = config.speed_percent
        self.points: dict[str, list[list[int | None]]] = {}
        self.commands_run = 0
        self.errors_answered = 0
        self.command_log: deque[tuple[float, str]] = deque(maxlen=_COMMAND_LOG)
        self.move_log: deque[tuple[float, tuple[int, ...]]] = deque(maxlen=_COMMAND_LOG)
        self.trace: deque[TraceEvent] = deque(maxlen=_TRACE)
        self._input: deque[int] = deque()
        self._line = bytearray()
        self._line_overflow = False
        self._out = bytearray()
        self._busy: _Busy | None = None
        self._paging: deque[str] | None = None
        self._page_tail = b""
        self._injected: deque[tuple[str, str | None]] = deque()
        self._pending_impact: str | None = None
        self._now = now

    # --- the state a test may look at ---------------------------------------------------

    def joint_counts(self, now: float) -> tuple[float, ...]:
        """True joint positions (encoder counts, floats while moving)."""
        return self.motion.position(now)

    def joint_radians(self, now: float) -> tuple[float, ...]:
        """True joint positions (radians, through the configured calibration)."""
        cal = self.config.calibration
        return tuple(cal.axis_radians(i + 1, c) for i, c in enumerate(self.joint_counts(now)))

    @property
    def has_output(self) -> bool:
        """True while output waits for the next :meth:`step` (e.g. a banner just printed)."""
        return bool(self._out)

    @property
    def busy(self) -> bool:
        """True while HOME/MOVED runs or a page waits for CR."""
        return self._busy is not None or self._paging is not None

    def wake_at(self) -> float | None:
        """When :meth:`step` has something to do without new input (end of HOME/MOVED)."""
        return self._busy.until if self._busy is not None else None

    # --- faults ---------------------------------------------------------------------------

    def power_up(self, now: float) -> None:
        """Print the banner and the prompt (call once at start and on a power cycle)."""
        self._now = now
        self.trace.append(TraceEvent(now, "power_up"))
        for line in self.config.banner:
            self._emit(line)
        self._out += b">"

    def inject_error(self, line: str, command: str | None = None) -> None:
        """Answer the next command (or the next one named ``command``) with ``line``."""
        self._injected.append((line, command.upper() if command else None))

    def inject_impact(self, axis: int, now: float) -> None:
        """Impact protection on ``axis``: motion stops, servo goes off.

        The next command other than CON is answered ``*** IMPACT PROTECTION AXIS n``
        instead of running; CON clears it and re-enables the servo.
        """
        self.motion.stop(now)
        self.servo = False
        self._pending_impact = f"*** IMPACT PROTECTION AXIS {axis}"

    # --- bytes ----------------------------------------------------------------------------

    def feed(self, data: bytes) -> None:
        """Bytes received from the host (after line pacing)."""
        self._input.extend(data)

    def step(self, now: float) -> bytes:
        """Run what can run at ``now``; return the bytes to send."""
        self._now = now
        while True:
            if self._busy is not None:
                if now < self._busy.until:
                    break
                busy, self._busy = self._busy, None
                if busy.on_done is not None:
                    busy.on_done()
                self._reply(busy.reply)
                continue
            if not self._input:
                break
            byte = self._input.popleft()
            if byte in (XON, XOFF):
                continue
            if self._paging is not None:
                if byte == 0x0D:
                    self._next_page()
                continue
            self._on_char(byte)
        out = bytes(self._out)
        self._out.clear()
        return out

    def _on_char(self, byte: int) -> None:
        if byte == 0x0A:
            return
        if byte == 0x0D:
            if self.echo:
                self._out += CRLF
            line = self._line.decode("ascii", errors="replace")
            overflow = self._line_overflow
            self._line.clear()
            self._line_overflow = False
            self._run_line(line, overflow)
            return
        if byte in BS:
            if self._line:
                self._line.pop()
                if self.echo:
                    self._out += b"\b \b"
            return
        if self.echo:
            self._out.append(byte)
        if len(self._line) < self.config.max_line:
            self._line.append(byte)
        else:
            self._line_overflow = True

    def _emit(self, line: str) -> None:
        self._out += line.encode("ascii", errors="replace") + CRLF

    def _reply(self, lines: list[str]) -> None:
        page = self.config.page_lines
        if page is None or len(lines) <= page:
            for line in lines:
                self._emit(line)
            self._out += b">"
            return
        self._paging = deque(lines)
        self._next_page()

    def _next_page(self) -> None:
        assert self._paging is not None
        page = self.config.page_lines or 1
        for _ in range(page):
            if not self._paging:
                break
            self._emit(self._paging.popleft())
        if self._paging:
            self._out += b"Type <cr>"
        else:
            self._paging = None
            self._out += b">"

    # --- commands ---------------------------------------------------------------------------

    def _run_line(self, line: str, overflow: bool) -> None:
        words = line.upper().split()
        if not words:
            self._out += b">"
            return
        self.commands_run += 1
        self.command_log.append((self._now, " ".join(words)))
        try:
            if overflow or not line.isascii() or not line.isprintable():
                raise _CommandError(ERR_UNKNOWN)
            name = words[0]
            for i, (err, only) in enumerate(self._injected):
                if only is None or only == name:
                    del self._injected[i]
                    raise _CommandError(err)
            if self._pending_impact is not None and name != "CON":
                err, self._pending_impact = self._pending_impact, None
                raise _CommandError(err)
            handler = self._HANDLERS.get(name)
            if handler is None:
                raise _CommandError(ERR_UNKNOWN)
            reply = handler(self, words[1:])
        except _CommandError as exc:
            self.errors_answered += 1
            reply = [exc.line]
        if reply is not None:
            self._reply(reply)

    def _no_args(self, args: list[str]) -> None:
        if args:
            raise _CommandError(ERR_BAD_PARAMETER)

    def _cmd_con(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self._pending_impact = None
        self.servo = True
        return [DONE]

    def _cmd_coff(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.motion.stop(self._now)
        self.servo = False
        return [DONE]

    def _cmd_echo(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.echo = True
        return [DONE] if self.config.echo_answers_done else []

    def _cmd_noecho(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.echo = False
        return [DONE] if self.config.echo_answers_done else []

    def _cmd_home(self, args: list[str]) -> None:
        self._no_args(args)
        if not self.servo:
            raise _CommandError(ERR_DISABLED)
        self.motion.stop(self._now)
        zero = [0.0] * N_AXES
        self.motion.enqueue(zero, self._now, self.config.homing_s, 1.0)
        end = self.motion.finish_time(self._now)

        def homed() -> None:
            self.homed = True
            self.trace.append(TraceEvent(self._now, "homed"))

        self._busy = _Busy(end, [HOMED], homed)
        return None

    def _parse_point(self, word: str, *, vector_len: bool = False) -> tuple[str, int | None]:
        match = _POINT_RE.fullmatch(word)
        if match is None:
            raise _CommandError(ERR_BAD_PARAMETER)
        index = int(match.group(2)) if match.group(2) is not None else None
        if vector_len and (index is None or index < 1):
            raise _CommandError(ERR_BAD_PARAMETER)
        return match.group(1), index

    def _point(self, word: str) -> list[int | None]:
        name, index = self._parse_point(word)
        vector = self.points.get(name)
        if vector is None:
            raise _CommandError(ERR_NOT_DEFINED)
        if index is None:
            if len(vector) != 1:
                raise _CommandError(ERR_NOT_DEFINED)
            return vector[0]
        if not 1 <= index <= len(vector):
            raise _CommandError(ERR_NOT_DEFINED)
        return vector[index - 1]

    def _define(self, name: str, n: int) -> list[str]:
        if name == "POSITION":
            raise _CommandError(ERR_BAD_PARAMETER)
        if name in self.points:
            return [WARN_EXISTS]
        self.points[name] = [[None] * N_AXES for _ in range(n)]
        return [DONE]

    def _cmd_dimp(self, args: list[str]) -> list[str]:
        if len(args) != 1:
            raise _CommandError(ERR_BAD_PARAMETER)
        name, n = self._parse_point(args[0], vector_len=True)
        assert n is not None
        return self._define(name, n)

    def _cmd_defp(self, args: list[str]) -> list[str]:
        if len(args) != 1:
            raise _CommandError(ERR_BAD_PARAMETER)
        name, index = self._parse_point(args[0])
        if index is not None:
            raise _CommandError(ERR_BAD_PARAMETER)
        return self._define(name, 1)

    def _int(self, word: str) -> int:
        if not _INT_RE.fullmatch(word):
            raise _CommandError(ERR_BAD_PARAMETER)
        return int(word)

    def _cmd_setpv(self, args: list[str]) -> list[str]:
        if len(args) != 3:
            raise _CommandError(ERR_BAD_PARAMETER)
        point = self._point(args[0])
        axis = self._int(args[1])
        counts = self._int(args[2])
        if not 1 <= axis <= N_AXES:
            raise _CommandError(ERR_BAD_PARAMETER)
        point[axis - 1] = counts
        return [DONE]

    def _queue_move(self, args: list[str]) -> float:
        if not 1 <= len(args) <= 2:
            raise _CommandError(ERR_BAD_PARAMETER)
        point = self._point(args[0])
        duration_s: float | None = None
        if len(args) == 2:
            cs = self._int(args[1])
            if cs < 1:
                raise _CommandError(ERR_BAD_PARAMETER)
            duration_s = cs / 100.0
        target: list[int] = []
        for value in point:
            if value is None:
                raise _CommandError(ERR_NOT_DEFINED)
            target.append(value)
        for i, (value, (low, high)) in enumerate(zip(target, self._limits_counts, strict=True)):
            if not low <= value <= high:
                raise _CommandError(f"*** OUT OF RANGE AXIS {i + 1}")
        if self.config.require_home and not self.homed:
            raise _CommandError(ERR_NOT_HOMED)
        if not self.servo:
            raise _CommandError(ERR_DISABLED)
        if self.motion.queued() >= self.config.max_queue:
            raise _CommandError(ERR_BUFFER_FULL)
        position = self.motion.position(self._now)
        standing = not self.motion.moving(self._now)
        self.motion.enqueue(target, self._now, duration_s, self.speed_percent / 100.0)
        self.move_log.append((self._now, tuple(target)))
        self.trace.append(TraceEvent(self._now, "move", tuple(target), position, standing))
        return self.motion.finish_time(self._now)

    def _cmd_move(self, args: list[str]) -> list[str]:
        self._queue_move(args)
        return [DONE]

    def _cmd_moved(self, args: list[str]) -> None:
        end = self._queue_move(args)
        self._busy = _Busy(end, [DONE])
        return None

    def _cmd_clrbuf(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.motion.clear_queue(self._now)
        return [DONE]

    def _cmd_abort(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.motion.stop(self._now)
        self.trace.append(TraceEvent(self._now, "abort"))
        return [DONE]

    def _cmd_speed(self, args: list[str]) -> list[str]:
        if len(args) != 1:
            raise _CommandError(ERR_BAD_PARAMETER)
        value = self._int(args[0])
        if not 1 <= value <= 100:
            raise _CommandError(ERR_BAD_PARAMETER)
        self.speed_percent = value
        return [DONE]

    def _cmd_open(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.gripper_open = True
        return [DONE]

    def _cmd_close(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.gripper_open = False
        return [DONE]

    def _cmd_listpv(self, args: list[str]) -> list[str]:
        if len(args) != 1:
            raise _CommandError(ERR_BAD_PARAMETER)
        if args[0] == "POSITION":
            counts = [round(c) for c in self.joint_counts(self._now)]
        else:
            point = self._point(args[0])
            if any(v is None for v in point):
                raise _CommandError(ERR_NOT_DEFINED)
            counts = [int(v) for v in point if v is not None]
        joints = " ".join(f"{i + 1}:{c}" for i, c in enumerate(counts))
        return [f" {joints}", " " + self._cartesian(counts)]

    def _cartesian(self, counts: list[int]) -> str:
        """X Y Z (mm) of the tool tip, P pitch and R roll (degrees), docs/design.md §2 chain."""
        cal = self.config.calibration
        q = [cal.axis_radians(i + 1, c) for i, c in enumerate(counts)]
        d1, a1, a2, a3, lt = self.config.link_lengths_m
        th2 = q[1]
        th3 = q[1] + q[2]
        th4 = th3 + q[3]
        reach = a1 + a2 * math.cos(th2) + a3 * math.cos(th3) + lt * math.cos(th4)
        z = d1 + a2 * math.sin(th2) + a3 * math.sin(th3) + lt * math.sin(th4)
        x = reach * math.cos(q[0])
        y = reach * math.sin(q[0])
        return (
            f"X:{x * 1000:.2f} Y:{y * 1000:.2f} Z:{z * 1000:.2f} "
            f"P:{math.degrees(th4):.2f} R:{math.degrees(q[4]):.2f}"
        )

    _HANDLERS: ClassVar[dict[str, Callable[[ControllerModel, list[str]], list[str] | None]]] = {
        "CON": _cmd_con,
        "COFF": _cmd_coff,
        "ECHO": _cmd_echo,
        "NOECHO": _cmd_noecho,
        "HOME": _cmd_home,
        "DIMP": _cmd_dimp,
        "DEFP": _cmd_defp,
        "SETPV": _cmd_setpv,
        "MOVE": _cmd_move,
        "MOVED": _cmd_moved,
        "CLRBUF": _cmd_clrbuf,
        "A": _cmd_abort,
        "SPEED": _cmd_speed,
        "OPEN": _cmd_open,
        "CLOSE": _cmd_close,
        "LISTPV": _cmd_listpv,
    }
