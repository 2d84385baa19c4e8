"""docs/design.md §7 (the ACL dialect) checked from outside, against the driver and the emulator.

Two independent peers, written from docs/design.md §7 alone (not from either
side's code):

* :class:`ContractController` -- a minimal controller on a real pty
  (``os.openpty``), run on one thread. The real ``scorbot_acl.ScorbotDriver``
  talks to it through its public API (docs/acl.md): connect with and without
  a banner, servo, home, read joints, stream waypoints, gripper, abort,
  ``***`` errors, CRLF or CR-only line ends, LISTPV in odd spacing, paging.
* :class:`ContractClient` -- a minimal host over plain pyserial
  (``serial.serial_for_url``) talking to the real emulator: in process
  (``sim_backend.SimController``, its public API) and as ``spp
  sim-controller --link PATH``. It checks the banner, the prompt, echo, each
  command's reply of the §7 table, warnings and errors, the LISTPV format,
  case-insensitivity and MOVE timing (polled with LISTPV).

Only public names are imported: from ``scorbot_acl`` the driver, its config,
the calibration models and ``ControllerError``; from ``sim_backend``
``SimController`` and ``SimConfig``. The arithmetic the tests check
(counts <-> radians, hundredths of a second, SPEED) is recomputed here.

Where §7 is silent, the reading chosen is stated at the test: whether the CR
of ``NOECHO`` is still echoed (either accepted), what ``CLRBUF`` does to the
move already running (it finishes: ``A`` is the command that stops motion).

Timing bounds are loose on purpose (the emulator is paced at 9600 baud and
the machine is shared): they separate hundredths of a second from tenths or
milliseconds and SPEED 50 from SPEED 100, nothing finer.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import re
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest
import serial
from scorbot_acl import ArmFaulted, Calibration, ControllerError, DriverConfig, ScorbotDriver

from sim_backend import SimConfig, SimController

CR = 0x0D
LF = 0x0A
N_AXES = 5


# --- leak checks (threads and ptys are checked suite-wide by tests/conftest.py) -----------


@pytest.fixture(autouse=True)
async def _no_leaked_tasks(no_leaked_tasks: None) -> AsyncIterator[None]:
    yield


# --- an independent calibration (deliberately not the §7 defaults) -------------------------

#: (counts per degree, zero offset counts, sign) per axis; signs and offsets exercised.
CAL_SPEC: tuple[tuple[float, float, int], ...] = (
    (1000.0, 500.0, 1),
    (1500.0, -300.0, -1),
    (800.0, 0.0, 1),
    (1200.0, 1000.0, -1),
    (600.0, 50.0, 1),
)
CAL = Calibration.model_validate(  # the calibration file's JSON form (docs/acl.md)
    {"axes": [{"counts_per_deg": c, "zero_offset_counts": z, "sign": s} for c, z, s in CAL_SPEC]}
)


def exact_counts(q_rad: Sequence[float]) -> list[float]:
    """counts_i = zero_i + sign_i * counts_per_deg_i * degrees(q_i) (not rounded)."""
    return [z + s * c * math.degrees(q) for (c, z, s), q in zip(CAL_SPEC, q_rad, strict=True)]


def expected_q(counts: Sequence[int]) -> list[float]:
    """q_i = radians(sign_i * (counts_i - zero_i) / counts_per_deg_i)."""
    return [math.radians(s * (n - z) / c) for (c, z, s), n in zip(CAL_SPEC, counts, strict=True)]


def assert_counts_of(sent: Sequence[int], q_rad: Sequence[float]) -> None:
    """``sent`` must be the nearest integers to the exact counts of ``q_rad``."""
    exact = exact_counts(q_rad)
    for axis, (n, x) in enumerate(zip(sent, exact, strict=True), start=1):
        assert abs(n - x) <= 0.5 + 1e-9, f"axis {axis}: sent {n} counts for {x:.3f}"


# ============================================================================================
# Part 1: an independent controller, and the real driver against it
# ============================================================================================

BANNER = ("SCORBOT-ER IX (contract test controller)", "ACL firmware stand-in", "SYSTEM READY!")
TABLE_VERBS = {
    "CON", "COFF", "ECHO", "NOECHO", "HOME", "DIMP", "DEFP", "SETPV", "MOVE", "MOVED",
    "CLRBUF", "A", "SPEED", "OPEN", "CLOSE", "LISTPV",
}  # fmt: skip
_VECTOR_RE = re.compile(r"([A-Z][A-Z0-9_]*)\[(\d+)\]")
_NAME_RE = re.compile(r"[A-Z][A-Z0-9_]*")
_INT_RE = re.compile(r"[+-]?\d+")


@dataclass(frozen=True)
class MoveRecord:
    """A MOVE/MOVED the controller accepted: the point's counts when queued, dur (1/100 s)."""

    verb: str
    point: str
    counts: tuple[int, ...]
    duration_cs: int | None


class ContractController:
    """A minimal ACL controller on a pty, from docs/design.md §7 only.

    Args:
        eol: output line end (``b"\\r\\n"`` per §7; ``b"\\r"`` to try a CR-only peer,
            which then also echoes CR as CR).
        listpv: ``plain`` (the §7 format), ``wide`` (column-padded like real ACL
            printouts), ``ragged`` (tabs, spaces around the colons, no lead space),
            ``random`` (new random spaces and tabs, 0-6 around each colon, on every reply).
        power: ``on`` (already powered up, silent), ``off_until_input`` (switched on
            by the host's first byte: the banner is printed, paced, and input during
            it is lost), ``booting`` (a long paced banner is in progress from start).
        echo: echo state of an already powered-up controller.
        stale_input: half a command already in the line buffer.
        page_listpv: page LISTPV after its first line with ``Type <cr>``.
        home_s: how long HOME takes (s).
        homing_at_start_s: a HOME from an earlier session still runs this long (s);
            input waits meanwhile.
        limits_counts: allowed counts per axis for MOVE targets.
        byte_s: pace the output at this many seconds a byte (0: as fast as the pty goes;
            0.00104 is 9600 baud, 8N1).
        xon_in_replies: put an XON byte before every prompt (a controller using XON/XOFF).
        noecho_swallows_cr: the other reading of §7 -- the CR ending ``NOECHO`` is not
            echoed any more (``NOECHODone.``).
    """

    def __init__(
        self,
        *,
        eol: bytes = b"\r\n",
        listpv: str = "plain",
        power: str = "on",
        echo: bool = True,
        stale_input: bytes = b"",
        page_listpv: bool = False,
        home_s: float = 0.3,
        homing_at_start_s: float = 0.0,
        limits_counts: Sequence[tuple[int, int]] = ((-(10**6), 10**6),) * N_AXES,
        byte_s: float = 0.0,
        xon_in_replies: bool = False,
        noecho_swallows_cr: bool = False,
    ) -> None:
        self.noecho_swallows_cr = noecho_swallows_cr
        self.byte_s = byte_s
        self.xon_in_replies = xon_in_replies
        self.eol = eol
        self.listpv_style = listpv
        self.page_listpv = page_listpv
        self.home_s = home_s
        self.limits = tuple(limits_counts)
        self._power = power
        self.powered = power == "on"
        self.echo = echo
        self.servo = False
        self.homed = False
        self.gripper_open: bool | None = None
        self.speed = 50
        self.points: dict[str, list[list[int | None]]] = {}
        self.position: list[int] = [0] * N_AXES
        # What the host did, for the tests.
        self.raw_in = bytearray()
        self.commands: list[str] = []
        self.moves: list[MoveRecord] = []
        self.listpv_answers: list[tuple[int, ...]] = []
        self.reply_sizes: list[int] = []  # bytes of each command's reply, prompt included
        self.heard_while_busy = bytearray()  # received while HOME/MOVED ran
        self._rng = random.Random(7)
        self.unknown: list[str] = []
        #: the rest of a command a power cycle cut in two (its head was lost with the power)
        self.cut_tails: list[str] = []
        self._cut = False
        self.fail_next: dict[str, str] = {}
        self._line = bytearray(stale_input)
        self._input: deque[int] = deque()
        self._busy: tuple[float, list[str], Callable[[], None] | None] | None = None
        if homing_at_start_s:  # a HOME typed by an earlier session is still running
            self.servo = True
            self._busy = (time.monotonic() + homing_at_start_s, ["Homing complete(robot)."], None)
        self._paging: list[str] | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="contract-controller")

    # --- life cycle ---

    def start(self) -> ContractController:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread.is_alive():
            self._thread.join(5.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def power_cycle(self) -> None:
        """Reset (servo off, echo on, points lost) and print the banner and the prompt."""
        with self._lock:
            self.echo, self.servo, self.homed = True, False, False
            self.points.clear()
            self._cut = bool(self._line or self._input)  # a command was coming in
            self._line.clear()
            self._input.clear()
            self._busy = None
            self._paging = None
            for line in BANNER:
                self._write(line.encode() + self.eol)
            self._write(b">")

    def impact(self, axis: int) -> None:
        """Impact protection while idle: servo off, the ``***`` line printed unasked."""
        with self._lock:
            self.servo = False
            self._write(f"*** IMPACT PROTECTION AXIS {axis}".encode() + self.eol + b">")

    # --- the thread ---

    def _run(self) -> None:
        if self._power == "booting":
            self._boot(lines=12)
        while not self._stop.is_set():
            with self._lock:
                timeout = 0.05
                if self._busy is not None:
                    timeout = max(0.0, min(timeout, self._busy[0] - time.monotonic()))
            readable, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
            data = b""
            if self._master in readable:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
            if self._stop.is_set():
                return
            if data and not self.powered:
                if self._power == "off_until_input":
                    self._boot(lines=0)
                continue  # a controller that is off hears nothing
            with self._lock:
                self.raw_in += data
                if self._busy is not None:
                    self.heard_while_busy += data
                self._input.extend(data)
                self._process()

    def _boot(self, lines: int) -> None:
        """Print the banner at about 1 ms a byte; input meanwhile is lost; then the prompt."""
        text = [f"power-up self test {i} .......... OK" for i in range(lines)]
        for line in (*text, *BANNER):
            data = line.encode() + self.eol
            for i in range(0, len(data), 8):
                if self._stop.is_set():
                    return
                os.write(self._master, data[i : i + 8])
                self._stop.wait(0.008)
        while select.select([self._master], [], [], 0)[0]:  # typed while booting: lost
            if not os.read(self._master, 4096):
                break
        with self._lock:
            self.powered = True
            self.echo = True
            self._write(b">")

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._master, view)
            view = view[n:]
        if self.byte_s:
            self._stop.wait(len(data) * self.byte_s)  # the line's pace (controller thread)

    def _emit(self, lines: Sequence[str]) -> None:
        data = b"".join(line.encode() + self.eol for line in lines)
        data += b"\x11>" if self.xon_in_replies else b">"
        self.reply_sizes.append(len(data))
        self._write(data)

    def _process(self) -> None:
        while True:
            if self._busy is not None:
                until, reply, done = self._busy
                if time.monotonic() < until:
                    return
                self._busy = None
                if done is not None:
                    done()
                self._emit(reply)
                continue
            if not self._input:
                return
            byte = self._input.popleft()
            if self._paging is not None:
                if byte == CR:
                    rest, self._paging = self._paging, None
                    self._emit(rest)
                continue
            if byte == LF:
                continue  # §7: the host ends commands with CR
            if byte == CR:
                line = self._line.decode("ascii", errors="replace")
                swallowed = self.noecho_swallows_cr and line.strip().upper() == "NOECHO"
                if self.echo and not swallowed:
                    self._write(self.eol)
                self._line.clear()
                self._run_line(line)
                continue
            if self.echo:
                self._write(bytes([byte]))
            self._line.append(byte)

    # --- commands ---

    def _run_line(self, line: str) -> None:
        words = line.upper().split()
        if not words:
            self._write(b">")
            return
        self.commands.append(" ".join(words))
        verb, args = words[0], words[1:]
        if verb in self.fail_next:
            self._emit([self.fail_next.pop(verb)])
            return
        handler = getattr(self, f"_cmd_{verb.lower()}", None) if verb in TABLE_VERBS else None
        cut, self._cut = self._cut, False
        if handler is None and cut:
            self.cut_tails.append(line)  # answered as the real controller would
            self._emit(["*** UNKNOWN COMMAND"])
            return
        if handler is None:
            self.unknown.append(line)
            self._emit(["*** UNKNOWN COMMAND"])
            return
        reply = handler(args)
        if reply is not None:
            self._emit(reply)

    def _ref(self, word: str) -> list[int | None] | None:
        match = _VECTOR_RE.fullmatch(word)
        if match:
            vector = self.points.get(match.group(1))
            index = int(match.group(2))
            if vector is None or not 1 <= index <= len(vector):
                return None
            return vector[index - 1]
        vector = self.points.get(word)
        return vector[0] if vector is not None and len(vector) == 1 else None

    def _done(self, args: list[str], action: Callable[[], None]) -> list[str]:
        if args:
            return ["*** UNKNOWN COMMAND"]
        action()
        return ["Done."]

    def _cmd_con(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "servo", True))

    def _cmd_coff(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "servo", False))

    def _cmd_echo(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "echo", True))

    def _cmd_noecho(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "echo", False))

    def _cmd_open(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "gripper_open", True))

    def _cmd_close(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: setattr(self, "gripper_open", False))

    def _cmd_clrbuf(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: None)

    def _cmd_a(self, args: list[str]) -> list[str]:
        return self._done(args, lambda: None)

    def _cmd_speed(self, args: list[str]) -> list[str]:
        if len(args) != 1 or not _INT_RE.fullmatch(args[0]) or not 1 <= int(args[0]) <= 100:
            return ["*** SPEED OUT OF RANGE"]
        self.speed = int(args[0])
        return ["Done."]

    def _cmd_home(self, args: list[str]) -> list[str] | None:
        if not self.servo:
            return ["*** CONTROL DISABLED"]

        def homed() -> None:
            self.homed = True
            self.position = [0] * N_AXES

        self._busy = (time.monotonic() + self.home_s, ["Homing complete(robot)."], homed)
        return None

    def _define(self, name: str, n: int) -> list[str]:
        if name in self.points:
            return ["*** WARNING *** point already exists."]
        self.points[name] = [[None] * N_AXES for _ in range(n)]
        return ["Done."]

    def _cmd_dimp(self, args: list[str]) -> list[str]:
        match = _VECTOR_RE.fullmatch(args[0]) if len(args) == 1 else None
        if match is None or int(match.group(2)) < 1:
            return ["*** UNKNOWN COMMAND"]
        return self._define(match.group(1), int(match.group(2)))

    def _cmd_defp(self, args: list[str]) -> list[str]:
        if len(args) != 1 or not _NAME_RE.fullmatch(args[0]):
            return ["*** UNKNOWN COMMAND"]
        return self._define(args[0], 1)

    def _cmd_setpv(self, args: list[str]) -> list[str]:
        if len(args) != 3 or not _INT_RE.fullmatch(args[1]) or not _INT_RE.fullmatch(args[2]):
            return ["*** UNKNOWN COMMAND"]
        point = self._ref(args[0])
        if point is None:
            return ["*** POSITION NOT DEFINED"]
        axis = int(args[1])
        if not 1 <= axis <= N_AXES:
            return [f"*** OUT OF RANGE AXIS {axis}"]
        point[axis - 1] = int(args[2])
        return ["Done."]

    def _move(self, verb: str, args: list[str]) -> tuple[list[str], float]:
        if not 1 <= len(args) <= 2 or (len(args) == 2 and not args[1].isdigit()):
            return ["*** UNKNOWN COMMAND"], 0.0
        point = self._ref(args[0])
        if point is None or any(v is None for v in point):
            return ["*** POSITION NOT DEFINED"], 0.0
        counts = tuple(int(v) for v in point if v is not None)
        for axis, (n, (low, high)) in enumerate(zip(counts, self.limits, strict=True), start=1):
            if not low <= n <= high:
                return [f"*** OUT OF RANGE AXIS {axis}"], 0.0
        if not self.servo:
            return ["*** CONTROL DISABLED"], 0.0
        dur = int(args[1]) if len(args) == 2 else None
        self.moves.append(MoveRecord(verb, args[0], counts, dur))
        self.position = list(counts)  # this controller's arm is instantaneous
        return ["Done."], (dur / 100.0 if dur is not None else 0.05)

    def _cmd_move(self, args: list[str]) -> list[str]:
        return self._move("MOVE", args)[0]

    def _cmd_moved(self, args: list[str]) -> list[str] | None:
        reply, seconds = self._move("MOVED", args)
        if reply != ["Done."]:
            return reply
        self._busy = (time.monotonic() + seconds, reply, None)
        return None

    def _cmd_listpv(self, args: list[str]) -> list[str] | None:
        if len(args) != 1:
            return ["*** UNKNOWN COMMAND"]
        if args[0] == "POSITION":
            c = tuple(self.position)
            self.listpv_answers.append(c)
        else:  # a point: what it holds, in the same form
            point = self._ref(args[0])
            if point is None or any(v is None for v in point):
                return ["*** POSITION NOT DEFINED"]
            c = tuple(int(v) for v in point if v is not None)
        cart = (100.0 + c[0] / 1000.0, -2.5, 504.73, -63.54, 0.0)
        if self.listpv_style == "plain":
            joints = " " + " ".join(f"{i}:{n}" for i, n in enumerate(c, start=1))
            xyz = " " + " ".join(f"{k}:{v:.2f}" for k, v in zip("XYZPR", cart, strict=True))
        elif self.listpv_style == "wide":
            joints = " " + "  ".join(f"{i}:{n:>9}" for i, n in enumerate(c, start=1))
            xyz = " " + "   ".join(f"{k}:{v:>9.2f}" for k, v in zip("XYZPR", cart, strict=True))
        elif self.listpv_style == "random":  # fresh random white space on every reply
            rng = self._rng

            def ws(least: int) -> str:
                return "".join(rng.choice(" \t") for _ in range(rng.randint(least, 6)))

            joints = ws(0) + "".join(
                f"{i}{ws(0)}:{ws(0)}{n}{ws(1) if i < N_AXES else ws(0)}"
                for i, n in enumerate(c, start=1)
            )
            xyz = ws(0) + "".join(
                f"{k}{ws(0)}:{ws(0)}{v:.2f}{ws(1)}" for k, v in zip("XYZPR", cart, strict=True)
            )
        else:  # ragged: tabs, spaces around the colon, no leading space
            seps = ["\t", "   ", " \t ", "  "]
            parts = [f"{i} :  {n}" if i % 2 else f"{i}:{n}" for i, n in enumerate(c, start=1)]
            joints = parts[0] + "".join(s + p for s, p in zip(seps, parts[1:], strict=True))
            xyz = "\t".join(f"{k}: {v:.1f}" for k, v in zip("XYZPR", cart, strict=True))
        if self.page_listpv:
            self._write(joints.encode() + self.eol + b"Type <cr>")
            self._paging = [xyz]
            return None
        return [joints, xyz]


@pytest.fixture
def make_controller() -> Iterator[Callable[..., ContractController]]:
    made: list[ContractController] = []

    def make(**options: object) -> ContractController:
        controller = ContractController(**options)  # type: ignore[arg-type]
        made.append(controller)
        return controller.start()

    yield make
    for controller in made:
        controller.close()


# This controller's arm reaches a MOVE's target at once: no joint speed limits a reading.
DRIVER_CONFIG = DriverConfig(
    connect_timeout_s=6.0, home_timeout_s=5.0, move_timeout_s=5.0, max_joint_speed_deg_s=10_000
)


@contextlib.asynccontextmanager
async def driver_on(controller: ContractController) -> AsyncIterator[ScorbotDriver]:
    async with ScorbotDriver(controller.port, CAL, config=DRIVER_CONFIG) as arm:
        await arm.connect()
        yield arm


async def eventually(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < deadline, "condition not reached in time"
        await asyncio.sleep(0.01)


def assert_table_commands_only(controller: ContractController) -> None:
    """The driver sent only §7 table commands, ended by CR alone (no LF)."""
    assert LF not in controller.raw_in, "the host must end commands with CR (no LF)"
    assert controller.unknown == [], f"commands outside §7: {controller.unknown}"


START_COUNTS = (12_690, -45_300, 8_000, -11_000, 3_050)


@pytest.mark.parametrize(
    "start",
    [
        pytest.param({"power": "on"}, id="powered-up-echo-on"),
        pytest.param({"power": "on", "echo": False}, id="powered-up-echo-off"),
        pytest.param({"power": "on", "noecho_swallows_cr": True}, id="noecho-cr-not-echoed"),
        pytest.param({"power": "on", "stale_input": b"SETP"}, id="half-a-command-buffered"),
        pytest.param({"power": "off_until_input"}, id="switched-on-while-waiting"),
        pytest.param({"power": "booting"}, id="banner-in-progress"),
        pytest.param({"power": "on", "homing_at_start_s": 1.0}, id="still-homing"),
    ],
)
async def test_driver_connects_banner_or_not(
    make_controller: Callable[..., ContractController], start: dict[str, object]
) -> None:
    controller = make_controller(**start)
    controller.position = list(START_COUNTS)
    async with driver_on(controller) as arm:
        assert controller.powered
        assert controller.echo is False, "connect leaves the controller in NOECHO"
        assert "NOECHO" in controller.commands
        reading = await arm.read_joints()  # replies are in step after the sync
        assert reading.counts == START_COUNTS
        assert reading.q == pytest.approx(expected_q(START_COUNTS), abs=1e-12)
    if start.get("stale_input"):
        controller.unknown.clear()  # the stale half-command was answered UNKNOWN: expected
    assert_table_commands_only(controller)


@pytest.mark.parametrize("eol", [b"\r\n", b"\r"], ids=["crlf", "cr-only"])
@pytest.mark.parametrize("style", ["plain", "wide", "ragged"])
async def test_driver_reads_any_line_end_and_spacing(
    make_controller: Callable[..., ContractController], eol: bytes, style: str
) -> None:
    controller = make_controller(eol=eol, listpv=style)
    counts = (-12_345, 98_765, -4, 0, 777)
    controller.position = list(counts)
    async with driver_on(controller) as arm:
        reading = await arm.read_joints()
        assert reading.counts == counts
        assert reading.q == pytest.approx(expected_q(counts), abs=1e-12)
        await arm.servo(True)
        q = [0.1, -0.2, 0.3, -0.4, 0.5]
        await arm.send_waypoint(q, 0.2)
        await eventually(lambda: len(controller.moves) == 1)
        assert_counts_of(controller.moves[0].counts, q)
    assert_table_commands_only(controller)


@pytest.mark.parametrize("eol", [b"\r\n", b"\r"], ids=["crlf", "cr-only"])
async def test_driver_reads_listpv_in_random_spacing(
    make_controller: Callable[..., ContractController], eol: bytes
) -> None:
    controller = make_controller(eol=eol, listpv="random")
    rng = random.Random(11)
    async with driver_on(controller) as arm:
        for _ in range(40):
            counts = tuple(rng.randint(-2_000_000, 2_000_000) for _ in range(N_AXES))
            controller.position = list(counts)
            reading = await arm.read_joints()
            assert reading.counts == counts
            assert reading.q == pytest.approx(expected_q(counts), abs=1e-12)


async def test_driver_answers_a_paged_listpv(
    make_controller: Callable[..., ContractController],
) -> None:
    controller = make_controller(page_listpv=True)
    controller.position = list(START_COUNTS)
    async with driver_on(controller) as arm:
        reading = await arm.read_joints()
        assert reading.counts == START_COUNTS
        again = await arm.read_joints()  # still in step after the page break
        assert again.counts == START_COUNTS
    assert controller.commands.count("LISTPV POSITION") == 2


async def test_driver_servo_and_home(make_controller: Callable[..., ContractController]) -> None:
    controller = make_controller(home_s=0.4)
    controller.position = list(START_COUNTS)
    async with driver_on(controller) as arm:
        await arm.servo(True)
        assert controller.servo is True
        await arm.home()
        assert controller.homed, "home() returned before 'Homing complete(robot).'"
        reading = await arm.read_joints()
        assert reading.counts == (0,) * N_AXES
        await arm.servo(False)
        assert controller.servo is False
    assert controller.commands.count("HOME") == 1
    assert {"CON", "COFF"} <= set(controller.commands)
    assert_table_commands_only(controller)


@pytest.mark.parametrize("byte_s", [0.0, 10 / 9600], ids=["fast-line", "paced-9600-baud"])
async def test_driver_streams_waypoints_as_counts(
    make_controller: Callable[..., ContractController], byte_s: float
) -> None:
    controller = make_controller(byte_s=byte_s)
    every = DRIVER_CONFIG.read_every_verifying
    # every joint moves on most ticks (the worst case for the line); axis 4 sometimes stands
    waypoints = [
        [0.01 * k - 2.5, -0.02 * k, 0.5 + 0.01 * k, 0.03 * (k % 3), -0.1 + 0.015 * k]
        for k in range(10)
    ]
    readings = []
    async with driver_on(controller) as arm:
        await arm.servo(True)
        for q in waypoints:
            reading = await arm.send_waypoint(q, 0.2)
            if reading is not None:
                readings.append(reading)
        await arm.settle()
        await eventually(lambda: len(controller.moves) == len(waypoints))
        # every tick reads its slot back: the joints are read every read_every_verifying-th
        await eventually(lambda: len(controller.listpv_answers) >= len(waypoints) // every)
    moves = controller.moves
    for k, (move, q) in enumerate(zip(moves, waypoints, strict=True)):
        assert move.verb == "MOVE", f"tick {k}: streaming must queue with MOVE, got {move.verb}"
        assert move.duration_cs == 20, f"tick {k}: 0.2 s is 20 hundredths, sent {move}"
        assert_counts_of(move.counts, q)
    # the joints are read at least every read_every_verifying-th tick (docs/design.md §7)
    assert len(controller.listpv_answers) >= len(waypoints) // every
    assert readings, "no streamed reading was returned"
    for reading in readings:
        assert reading.counts in controller.listpv_answers
        assert reading.q == pytest.approx(expected_q(reading.counts), abs=1e-12)
    assert_table_commands_only(controller)
    # The line's budget, counted on the wire by this controller: what a tick sends
    # within 80 % of 192 bytes per 0.2 s tick at 9600 baud; what comes back within
    # the line's capacity on average (a slot's read-back is a LISTPV reply); a
    # LISTPV POSITION at least every read_every_verifying-th tick.
    budget = 0.8 * 9600 / 10 * 0.2
    capacity = 9600 / 10 * 0.2
    first = controller.commands.index("CON") + 1
    sent = controller.commands[first:]
    sizes = controller.reply_sizes[first : first + len(sent)]
    ticks: list[list[int]] = []
    current: list[int] = []
    for i, command in enumerate(sent):  # a tick: SETPVs, read-back, MOVE, maybe a LISTPV
        current.append(i)
        after = sent[i + 1] if i + 1 < len(sent) else ""
        if command == "LISTPV POSITION" or (
            command.startswith("MOVE") and after != "LISTPV POSITION"
        ):
            ticks.append(current)
            current = []
    assert not current, [sent[i] for i in current]
    assert len(ticks) == len(waypoints), [[sent[i] for i in t] for t in ticks]
    backs = []
    for k, tick in enumerate(ticks):
        out = sum(len(sent[i]) + 1 for i in tick)
        backs.append(sum(sizes[i] for i in tick))
        assert out <= budget, f"tick {k}: {out} out > {budget}"
        # the MOVE goes only to a slot whose read-back was the last word on it
        commands = [sent[i] for i in tick]
        move = next(c for c in commands if c.startswith("MOVE"))
        slot = move.split()[1]
        assert commands[commands.index(move) - 1] == f"LISTPV {slot}", commands
    assert sum(backs) / len(backs) <= capacity, backs
    for k in range(len(ticks) - every + 1):
        run = [sent[i] for tick in ticks[k : k + every] for i in tick]
        assert "LISTPV POSITION" in run, f"ticks {k}..{k + every - 1} read no joints"


async def test_driver_gripper_and_abort(make_controller: Callable[..., ContractController]) -> None:
    controller = make_controller()
    async with driver_on(controller) as arm:
        await arm.gripper(open=False)
        assert controller.gripper_open is False
        await arm.gripper(open=True)
        assert controller.gripper_open is True
        await arm.servo(True)
        await arm.send_waypoint([0.0, 0.1, 0.2, 0.0, 0.0], 0.2)
        await arm.abort()  # the tick's LISTPV may still be in flight: A, then a resync
        after = controller.commands[controller.commands.index("A") + 1 :]
        # A twice (in case a byte of one is garbled), a resync, an A answered "Done."
        assert set(after) <= {"NOECHO", "A"}, f"only a resync may follow the abort: {after}"
    assert 1 <= controller.commands.count("A") <= 3
    assert [c for c in controller.commands if c in ("OPEN", "CLOSE")] == ["CLOSE", "OPEN"]
    assert_table_commands_only(controller)


async def test_driver_move_to_queues_a_move_and_confirms_arrival(
    make_controller: Callable[..., ContractController],
) -> None:
    # move_to queues a MOVE and polls LISTPV until the arm is there (a MOVED would
    # hold the line, and an abort with it; abort mid-move: tests/scorbot_acl).
    controller = make_controller()
    q = [0.2, -0.1, 0.05, 0.3, -0.6]
    async with driver_on(controller) as arm:
        await arm.servo(True)
        await arm.move_to(q, 0.5)
        assert controller.moves[-1].verb == "MOVE"
        assert controller.moves[-1].duration_cs == 50
        assert_counts_of(controller.moves[-1].counts, q)
        assert controller.commands[-1] == "LISTPV POSITION", "arrival was not confirmed"
        await arm.move_to([0.0] * N_AXES, None)
        assert controller.moves[-1].duration_cs is None, "no duration: MOVE at SPEED"
    assert_table_commands_only(controller)


async def test_driver_surfaces_controller_errors_with_their_line(
    make_controller: Callable[..., ContractController],
) -> None:
    # Axis 3 may not go beyond +-40 degrees (800 counts/degree).
    limits = [(-(10**6), 10**6)] * N_AXES
    limits[2] = (-32_000, 32_000)
    controller = make_controller(limits_counts=limits)
    controller.position = list(START_COUNTS)
    async with driver_on(controller) as arm:
        # servo off: the MOVE is refused (after its slot's read-back: raised by settle)
        await arm.send_waypoint([0.0] * N_AXES, 0.2)
        with pytest.raises(ControllerError) as off:
            await arm.settle()
        assert off.value.line == "*** CONTROL DISABLED"
        assert arm.fault is not None and arm.fault.kind == "control_disabled"
        await arm.servo(True)
        assert arm.fault is None
        # beyond a joint limit
        await arm.send_waypoint([0.0, 0.0, math.radians(60.0), 0.0, 0.0], 0.2)
        with pytest.raises(ControllerError) as out:
            await arm.settle()
        assert out.value.line == "*** OUT OF RANGE AXIS 3"
        assert out.value.axis == 3
        assert any("*** OUT OF RANGE AXIS 3" in line for line in out.value.lines)
        # a refusal that can only be a command garbled on the way, to a command safe to
        # repeat: sent again (docs/design.md §7), the reading and the grip go through
        before = controller.commands.count("LISTPV POSITION")
        controller.fail_next["LISTPV"] = "*** POSITION NOT DEFINED"
        assert (await arm.read_joints()).counts == START_COUNTS
        assert controller.commands.count("LISTPV POSITION") == before + 2, "not sent again"
        opens = controller.commands.count("OPEN")
        controller.fail_next["OPEN"] = "*** UNKNOWN COMMAND"
        await arm.gripper(open=True)
        assert controller.commands.count("OPEN") == opens + 2, "not sent again"
        # still in step
        reading = await arm.read_joints()
        assert reading.counts == START_COUNTS


@pytest.mark.parametrize("flow", ["none", "xonxoff"])
async def test_driver_flow_control_selectable(
    make_controller: Callable[..., ContractController], flow: str
) -> None:
    controller = make_controller(xon_in_replies=True)
    controller.position = list(START_COUNTS)
    config = DRIVER_CONFIG.model_copy(update={"flow_control": flow})
    async with ScorbotDriver(controller.port, CAL, config=config) as arm:
        await arm.connect()
        assert (await arm.read_joints()).counts == START_COUNTS
        await arm.servo(True)
        q = [-0.3, 0.2, 0.1, -0.1, 0.05]
        await arm.send_waypoint(q, 0.2)
        await eventually(lambda: len(controller.moves) == 1)
        assert_counts_of(controller.moves[0].counts, q)
    assert_table_commands_only(controller)


async def test_driver_reports_impact_protection(
    make_controller: Callable[..., ContractController],
) -> None:
    controller = make_controller()
    async with driver_on(controller) as arm:
        await arm.servo(True)
        controller.impact(4)  # printed while the driver is idle
        await eventually(lambda: arm.fault is not None)
        assert arm.fault is not None and arm.fault.kind == "impact"
        assert arm.fault.line == "*** IMPACT PROTECTION AXIS 4"
        # latched: motion and servo-on are refused, nothing is sent, until an operator's reset
        sent = len(controller.commands)
        with pytest.raises(ArmFaulted):
            await arm.send_waypoint([0.0] * N_AXES, 0.2)
        assert arm.fault is not None and arm.fault.kind == "impact", "the cause is kept"
        with pytest.raises(ArmFaulted):
            await arm.servo(True)
        assert len(controller.commands) == sent
        assert arm.clear_fault() is not None
        await arm.servo(True)
        assert arm.fault is None
        # impact as the answer to a move
        controller.fail_next["MOVE"] = "*** IMPACT PROTECTION AXIS 2"
        await arm.send_waypoint([0.1] * N_AXES, 0.2)
        with pytest.raises(ControllerError) as hit:
            await arm.settle()
        assert hit.value.line == "*** IMPACT PROTECTION AXIS 2" and hit.value.axis == 2
        assert arm.fault is not None and arm.fault.kind == "impact"


async def test_driver_recovers_from_a_controller_power_cycle(
    make_controller: Callable[..., ContractController],
) -> None:
    controller = make_controller()
    async with driver_on(controller) as arm:
        await arm.servo(True)
        await arm.send_waypoint([0.1] * N_AXES, 0.2)
        await arm.settle()  # the tick is over: the line is idle
        controller.power_cycle()  # banner mid-session: echo on, servo off, points gone
        await eventually(lambda: arm.fault is not None)
        assert arm.fault is not None and arm.fault.kind == "controller_restarted"
        # latched, and not homed: an operator's reset, servo on, then a home
        with pytest.raises(ArmFaulted):
            await arm.servo(True)
        arm.clear_fault()
        await arm.servo(True)
        assert arm.fault is None
        assert controller.echo is False and controller.servo is True
        with pytest.raises(ArmFaulted, match="not homed"):
            await arm.send_waypoint([0.2, -0.3, 0.1, 0.0, 0.4], 0.2)
        await arm.home()
        q = [0.2, -0.3, 0.1, 0.0, 0.4]
        await arm.send_waypoint(q, 0.2)
        await arm.settle()
        await eventually(lambda: len(controller.moves) == 2)
        assert_counts_of(controller.moves[-1].counts, q)
    assert_table_commands_only(controller)


async def test_driver_connects_where_its_points_already_exist(
    make_controller: Callable[..., ContractController],
) -> None:
    controller = make_controller()
    async with driver_on(controller):
        pass
    defined = set(controller.points)
    assert defined, "connect defines the driver's ring of points"
    async with driver_on(controller) as arm:  # DIMP now answers the warning: fine
        await arm.servo(True)
        q = [0.0, 0.1, -0.1, 0.2, -0.2]
        await arm.send_waypoint(q, 0.2)
        await eventually(lambda: len(controller.moves) == 1)
        assert_counts_of(controller.moves[0].counts, q)
    assert set(controller.points) == defined


def test_cli_acl_read_and_move_against_the_independent_controller(
    make_controller: Callable[..., ContractController], tmp_path: Path
) -> None:
    limits = [(-(10**6), 10**6)] * N_AXES
    limits[2] = (-32_000, 32_000)  # axis 3: +-40 degrees at 800 counts/degree
    controller = make_controller(limits_counts=limits)
    controller.position = list(START_COUNTS)
    cal_file = tmp_path / "calibration.json"
    cal_file.write_text(
        json.dumps(
            {
                "axes": [
                    {"counts_per_deg": c, "zero_offset_counts": z, "sign": s}
                    for c, z, s in CAL_SPEC
                ]
            }
        ),
        encoding="utf-8",
    )
    spp = str(Path(sys.executable).with_name("spp"))
    base = [spp, "acl", "--port", controller.port, "--calibration", str(cal_file)]

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*base, *args], capture_output=True, text=True, timeout=60)

    read = run("read", "--json")
    assert read.returncode == 0, read.stderr
    data = json.loads(read.stdout)
    assert data["counts"] == list(START_COUNTS)
    assert data["q"] == pytest.approx(expected_q(START_COUNTS), abs=1e-12)
    move = run("move", "10", "20", "-30", "0", "5", "--duration", "0.3")
    assert move.returncode == 0, move.stderr
    assert controller.moves[-1].verb == "MOVE" and controller.moves[-1].duration_cs == 30
    assert_counts_of(controller.moves[-1].counts, [math.radians(d) for d in (10, 20, -30, 0, 5)])
    bad = run("move", "0", "0", "60", "0", "0", "--duration", "0.1")
    assert bad.returncode == 1
    assert "*** OUT OF RANGE AXIS 3" in bad.stdout + bad.stderr
    assert LF not in controller.raw_in


# ============================================================================================
# Part 2: an independent client, and the real emulator
# ============================================================================================

SIM_CAL = Calibration.model_validate({"axes": [{"counts_per_deg": 1000.0}] * N_AXES})
TOP_SPEED_DEG_S = (100.0, 50.0, 100.0, 100.0, 100.0)
SIM_CONFIG = SimConfig(
    calibration=SIM_CAL,
    homing_s=0.3,
    max_speed_deg_s=TOP_SPEED_DEG_S,
    speed_percent=50,
    limits_deg=((-150.0, 150.0), (-15.0, 130.0), (-150.0, 60.0), (-100.0, 100.0), (-180, 180)),
)
_JOINTS_RE = re.compile(r" 1:(-?\d+) 2:(-?\d+) 3:(-?\d+) 4:(-?\d+) 5:(-?\d+)")
_NUM = r"(-?\d+(?:\.\d+)?)"
_CART_RE = re.compile(rf" X:{_NUM} Y:{_NUM} Z:{_NUM} P:{_NUM} R:{_NUM}")


class ContractClient:
    """A host written from §7: pyserial, commands ended by CR, replies up to ``>``."""

    def __init__(self, url: str) -> None:
        self.port = serial.serial_for_url(url, baudrate=9600, timeout=0.05)

    def close(self) -> None:
        self.port.close()

    def write(self, data: bytes) -> None:
        self.port.write(data)
        self.port.flush()

    def read_until(self, done: Callable[[bytes], bool], timeout_s: float = 3.0) -> bytes:
        buf = b""
        deadline = time.monotonic() + timeout_s
        while not done(buf):
            assert time.monotonic() < deadline, f"no complete reply in {timeout_s} s: {buf!r}"
            buf += self.port.read(max(1, self.port.in_waiting))
        return buf

    def until_prompt(self, timeout_s: float = 3.0) -> bytes:
        return self.read_until(lambda b: b.endswith(b">") and not b.endswith(b"<cr>"), timeout_s)

    def quiet(self, window_s: float = 0.15) -> bytes:
        """What arrives within ``window_s`` (to check that nothing follows a prompt)."""
        buf = b""
        deadline = time.monotonic() + window_s
        while time.monotonic() < deadline:
            buf += self.port.read(max(1, self.port.in_waiting))
        return buf

    def drain(self) -> None:
        while self.quiet(0.1):
            pass

    def raw(self, text: str, timeout_s: float = 3.0) -> bytes:
        self.write(text.encode("ascii") + b"\r")
        return self.until_prompt(timeout_s)

    def lines(self, text: str, timeout_s: float = 3.0) -> list[str]:
        """Send with echo off; the reply's lines, each checked to end in CRLF."""
        return reply_lines(self.raw(text, timeout_s))

    def listpv(self) -> tuple[tuple[int, ...], list[str]]:
        lines = self.lines("LISTPV POSITION")
        assert len(lines) == 2, lines
        joints = _JOINTS_RE.fullmatch(lines[0])
        assert joints is not None, f"joint line not ' 1:c1 2:c2 3:c3 4:c4 5:c5': {lines[0]!r}"
        assert _CART_RE.fullmatch(lines[1]) is not None, f"not ' X:x Y:y Z:z P:p R:r': {lines[1]!r}"
        return tuple(int(g) for g in joints.groups()), lines


def reply_lines(raw: bytes) -> list[str]:
    """Split ``lines CRLF ... >``; fail on a missing CRLF or a stray CR/LF."""
    assert raw.endswith(b">"), raw
    body = raw[:-1]
    if not body:
        return []
    assert body.endswith(b"\r\n"), f"output lines must end in CRLF: {raw!r}"
    lines = body[:-2].split(b"\r\n")
    for line in lines:
        assert b"\r" not in line and b"\n" not in line, f"stray line end in {raw!r}"
    return [line.decode("ascii") for line in lines]


def open_client(sim: SimController) -> ContractClient:
    assert sim.wait_for(lambda s: s.idle, 5.0)  # the power-up banner has gone out
    client = ContractClient(sim.port)
    client.drain()
    return client


@pytest.fixture
def sim() -> Iterator[SimController]:
    with SimController(SIM_CONFIG) as controller:
        yield controller


@pytest.fixture
def client(sim: SimController) -> Iterator[ContractClient]:
    c = open_client(sim)
    yield c
    c.close()


@pytest.fixture
def quiet_client(client: ContractClient) -> ContractClient:
    """A client whose controller has echo off (checked)."""
    reply = client.raw("NOECHO")
    assert reply in (b"NOECHO\r\nDone.\r\n>", b"NOECHODone.\r\n>"), reply
    return client


def test_sim_banner_ends_with_system_ready_then_prompt(
    sim: SimController, client: ContractClient
) -> None:
    sim.power_cycle()
    raw = client.until_prompt()
    assert raw.endswith(b"SYSTEM READY!\r\n>"), raw
    assert all(line for line in reply_lines(raw)), "banner lines end in CRLF"
    assert client.quiet() == b"", "nothing after the prompt"


def test_sim_echoes_each_character_and_cr_as_crlf(client: ContractClient) -> None:
    client.write(b"CLOSE")
    echoed = client.read_until(lambda b: len(b) >= 5)
    assert echoed == b"CLOSE", "every character is echoed as it arrives"
    client.write(b"\r")
    assert client.until_prompt() == b"\r\nDone.\r\n>", "CR echoed as CRLF, then the reply"
    assert client.raw("open") == b"open\r\nDone.\r\n>"
    # typed ahead (before the prompt): both answered, in order, each echoed
    client.write(b"CON\rCOFF\r")
    both = client.read_until(lambda b: b.count(b">") == 2)
    assert both == b"CON\r\nDone.\r\n>COFF\r\nDone.\r\n>", both


def test_sim_noecho_and_echo(client: ContractClient) -> None:
    # §7 does not say whether the CR ending NOECHO is still echoed: accept both.
    reply = client.raw("NOECHO")
    assert reply in (b"NOECHO\r\nDone.\r\n>", b"NOECHODone.\r\n>"), reply
    assert client.raw("CON") == b"Done.\r\n>", "nothing echoed after NOECHO"
    assert client.raw("LISTPV POSITION").startswith(b" 1:")
    reply = client.raw("ECHO")
    assert reply in (b"Done.\r\n>", b"\r\nDone.\r\n>"), reply
    assert client.raw("COFF") == b"COFF\r\nDone.\r\n>", "echo restored"


def test_sim_command_table_replies(sim: SimController, quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    assert c.lines("SPEED 50") == ["Done."]
    assert c.lines("DEFP P") == ["Done."]
    assert c.lines("DEFP P") == ["*** WARNING *** point already exists."]
    assert c.lines("DIMP V[3]") == ["Done."]
    assert c.lines("DIMP V[3]") == ["*** WARNING *** point already exists."]
    target = (5_000, 10_000, -5_000, 2_000, -3_000)
    for axis, counts in enumerate(target, start=1):
        assert c.lines(f"SETPV P {axis} {counts}") == ["Done."]
        assert c.lines(f"SETPV V[2] {axis} {counts}") == ["Done."]
    assert c.lines("MOVE P 30") == ["Done."]
    assert c.lines("MOVED V[2] 30", timeout_s=5.0) == ["Done."]
    assert c.listpv()[0] == target
    assert c.lines("CLRBUF") == ["Done."]
    assert c.lines("A") == ["Done."]
    assert c.lines("CLOSE") == ["Done."]
    assert sim.state()["gripper_open"] is False
    assert c.lines("OPEN") == ["Done."]
    assert sim.state()["gripper_open"] is True
    assert c.lines("HOME", timeout_s=10.0) == ["Homing complete(robot)."]
    assert c.listpv()[0] == (0,) * N_AXES
    assert c.lines("COFF") == ["Done."]
    assert sim.state()["servo"] is False


def test_sim_error_lines(quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("FROBNICATE 3") == ["*** UNKNOWN COMMAND"]
    c.write(b"OPEN\r\n")  # a host ending lines in CRLF: the LF is no second command
    assert c.until_prompt() == b"Done.\r\n>"
    assert c.quiet() == b""
    garbage = c.lines("\x01\x7e#!garbage")
    assert len(garbage) == 1 and garbage[0].startswith("*** "), garbage
    for bad in ("SPEED 0", "SPEED 101", "X" * 300):
        reply = c.lines(bad)
        assert len(reply) == 1 and reply[0].startswith("*** "), (bad[:12], reply)
    assert c.lines("MOVE NOWHERE") == ["*** POSITION NOT DEFINED"]
    assert c.lines("DIMP V[3]") == ["Done."]
    assert c.lines("SETPV V[4] 1 100") == ["*** POSITION NOT DEFINED"]
    assert c.lines("SETPV NOWHERE 1 100") == ["*** POSITION NOT DEFINED"]
    assert c.lines("CON") == ["Done."]
    assert c.lines("DEFP FAR") == ["Done."]
    far = (0, 140_000, 0, 0, 0)  # axis 2 is limited to 130 degrees
    for axis, counts in enumerate(far, start=1):
        assert c.lines(f"SETPV FAR {axis} {counts}") == ["Done."]
    assert c.lines("MOVE FAR 100") == ["*** OUT OF RANGE AXIS 2"]
    assert c.lines("DEFP NEAR") == ["Done."]
    for axis in range(1, N_AXES + 1):
        assert c.lines(f"SETPV NEAR {axis} 1000") == ["Done."]
    assert c.lines("COFF") == ["Done."]
    assert c.lines("MOVE NEAR 10") == ["*** CONTROL DISABLED"]
    assert c.lines("MOVED NEAR 10") == ["*** CONTROL DISABLED"]
    assert c.listpv()[0] == (0,) * N_AXES, "refused moves do not move the arm"


def test_sim_is_case_insensitive(sim: SimController, client: ContractClient) -> None:
    assert client.raw("noecho") in (b"noecho\r\nDone.\r\n>", b"noechoDone.\r\n>")
    c = client
    assert c.lines("Con") == ["Done."]
    assert sim.state()["servo"] is True
    assert c.lines("speed 40") == ["Done."]
    assert sim.state()["speed_percent"] == 40
    assert c.lines("defp PT") == ["Done."]
    assert c.lines("Defp PT") == ["*** WARNING *** point already exists."]
    assert c.lines("setpv PT 1 250") == ["Done."]
    assert c.lines("close") == ["Done."]
    assert sim.state()["gripper_open"] is False
    assert c.lines("listpv position")[0].startswith(" 1:")
    assert c.lines("LiStPv PoSiTiOn")[0].startswith(" 1:")


def _poll_arrival(
    c: ContractClient, target: tuple[int, ...], timeout_s: float
) -> tuple[float, list[tuple[float, tuple[int, ...]]]]:
    """Poll LISTPV from now until the arm is at ``target``: (arrival s, samples)."""
    t0 = time.monotonic()
    samples: list[tuple[float, tuple[int, ...]]] = []
    while True:
        counts = c.listpv()[0]
        t = time.monotonic() - t0
        samples.append((t, counts))
        if counts == target:
            return t, samples
        assert t < timeout_s, f"not at {target} after {t:.2f} s: {samples[-3:]}"


def _define(c: ContractClient, name: str, counts: Sequence[int]) -> None:
    assert c.lines(f"DEFP {name}") == ["Done."]
    for axis, n in enumerate(counts, start=1):
        assert c.lines(f"SETPV {name} {axis} {n}") == ["Done."]


def test_sim_move_duration_is_hundredths(quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    target = (20_000, 0, 0, 0, 0)  # 20 degrees: 0.2 s at top speed, asked to take 1.00 s
    _define(c, "P", target)
    assert c.lines("MOVE P 100") == ["Done."]  # at once, not on arrival
    arrival, samples = _poll_arrival(c, target, timeout_s=5.0)
    assert 0.75 <= arrival <= 2.0, f"MOVE P 100 arrived after {arrival:.2f} s, not ~1.00 s"
    partway = [s for t, s in samples if 0 < s[0] < target[0]]
    assert partway, f"no intermediate position seen: {samples}"


def test_sim_move_without_duration_runs_at_speed(quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    # axis 1: 20 deg at 100 deg/s = 0.2 s; axis 2: 40 deg at 50 deg/s = 0.8 s (the slowest)
    far = (20_000, 40_000, 0, 0, 0)
    _define(c, "FAR", far)
    _define(c, "ORIGIN", (0,) * N_AXES)
    assert c.lines("SPEED 50") == ["Done."]
    assert c.lines("MOVE FAR") == ["Done."]
    slow, samples = _poll_arrival(c, far, timeout_s=6.0)
    assert 1.2 <= slow <= 3.0, f"SPEED 50: arrived after {slow:.2f} s, expected ~1.6 s"
    for _, counts in samples:  # one straight line in joint space
        if 0 < counts[1] < far[1]:
            assert counts[0] / far[0] == pytest.approx(counts[1] / far[1], abs=0.02)
    assert c.lines("SPEED 100") == ["Done."]
    assert c.lines("MOVE ORIGIN") == ["Done."]
    fast, _ = _poll_arrival(c, (0,) * N_AXES, timeout_s=4.0)
    assert 0.55 <= fast <= 1.7, f"SPEED 100: arrived after {fast:.2f} s, expected ~0.8 s"
    # asked for 0.10 s, but axis 2 needs 0.8 s at its top speed: longer, not faster
    assert c.lines("MOVE FAR 10") == ["Done."]
    capped, _ = _poll_arrival(c, far, timeout_s=4.0)
    assert capped >= 0.55, f"a too-fast move arrived after {capped:.2f} s (needs 0.8 s)"


def test_sim_moved_answers_on_arrival(quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    target = (0, 0, 10_000, 0, 0)
    _define(c, "Q", target)
    t0 = time.monotonic()
    assert c.lines("MOVED Q 60", timeout_s=5.0) == ["Done."]
    waited = time.monotonic() - t0
    assert waited >= 0.45, f"MOVED answered after {waited:.2f} s, before the 0.6 s move ended"
    assert c.listpv()[0] == target


def test_sim_impact_protection_turns_the_servo_off(
    sim: SimController, quiet_client: ContractClient
) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    _define(c, "P", (1_000,) * N_AXES)
    sim.inject_impact(2)
    seen = c.lines("LISTPV POSITION") + c.lines("OPEN")
    assert "*** IMPACT PROTECTION AXIS 2" in seen, seen
    assert sim.state()["servo"] is False
    assert c.lines("MOVE P 10") == ["*** CONTROL DISABLED"]
    assert c.lines("CON") == ["Done."]
    assert c.lines("MOVED P 10", timeout_s=5.0) == ["Done."]


def test_sim_paces_its_replies_at_the_baud(quiet_client: ContractClient) -> None:
    c = quiet_client
    t0 = time.monotonic()
    c.write(b"OPEN\r" * 24)  # 120 bytes out, 24 x 'Done.\r\n>' = 192 bytes back
    raw = c.read_until(lambda b: b.count(b">") == 24, timeout_s=5.0)
    elapsed = time.monotonic() - t0
    assert raw == b"Done.\r\n>" * 24
    assert elapsed >= 0.15, f"192 bytes at 960 bytes/s took only {elapsed:.3f} s: not paced"


def test_sim_paces_what_it_reads_at_the_baud(quiet_client: ContractClient) -> None:
    c = quiet_client
    t0 = time.monotonic()
    c.write(b"OPEN" + b" " * 100 + b"\r")  # 105 bytes: the CR arrives 0.11 s later at 9600
    assert c.until_prompt() == b"Done.\r\n>"
    elapsed = time.monotonic() - t0
    assert elapsed >= 0.09, f"105 bytes in at 960 bytes/s answered after {elapsed:.3f} s"


@pytest.mark.parametrize("xonxoff", [False, True])
def test_sim_xon_xoff_is_selectable(xonxoff: bool) -> None:
    with SimController(SIM_CONFIG.model_copy(update={"xonxoff": xonxoff})) as flow:
        c = open_client(flow)
        try:
            assert c.raw("NOECHO").endswith(b"Done.\r\n>")
            c.write(b"\x13CLOSE\r")  # XOFF, then a command
            if xonxoff:
                assert c.quiet(0.3) == b"", "XOFF holds the controller's output"
                c.write(b"\x11")  # XON
            assert c.until_prompt() == b"Done.\r\n>"
            assert flow.state()["gripper_open"] is False
        finally:
            c.close()


def test_sim_runs_queued_moves_in_order(quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    first, second = (0, 0, 0, 10_000, 0), (0, 0, 0, 10_000, 20_000)
    _define(c, "QA", first)
    _define(c, "QB", second)
    assert c.lines("MOVE QA 50") == ["Done."]
    assert c.lines("MOVE QB 50") == ["Done."]
    arrival, samples = _poll_arrival(c, second, timeout_s=5.0)
    assert 0.7 <= arrival <= 2.2, f"two 0.50 s moves ended after {arrival:.2f} s"
    for _, counts in samples:  # axis 5 moves only once axis 4 has arrived
        if counts[4] != 0:
            assert counts[3] == first[3], samples


def test_sim_clrbuf_and_abort(sim: SimController, quiet_client: ContractClient) -> None:
    c = quiet_client
    assert c.lines("CON") == ["Done."]
    first, second = (10_000, 0, 0, 0, 0), (30_000, 0, 0, 0, 0)
    _define(c, "PA", first)
    _define(c, "PB", second)
    # CLRBUF drops the queued move; the running one ends (A is the command that stops).
    assert c.lines("MOVE PA 60") == ["Done."]
    assert c.lines("MOVE PB 60") == ["Done."]
    assert c.lines("CLRBUF") == ["Done."]
    _poll_arrival(c, first, timeout_s=4.0)
    assert sim.state()["queued"] == 0 and sim.state()["moving"] is False
    assert c.listpv()[0] == first, "the dropped move must not run"
    # A stops the arm where it is.
    assert c.lines("MOVE PB 300") == ["Done."]
    deadline = time.monotonic() + 2.0
    while c.listpv()[0][0] == first[0]:  # each LISTPV takes ~0.1 s on the line
        assert time.monotonic() < deadline, "MOVE PB 300 never started"
    assert c.lines("A") == ["Done."]
    stopped = c.listpv()[0]
    assert first[0] < stopped[0] < second[0], stopped
    assert c.listpv()[0] == stopped, "after A the arm stands still"
    assert sim.state()["moving"] is False


def test_sim_pages_long_output() -> None:
    with SimController(SIM_CONFIG.model_copy(update={"page_lines": 1})) as paged:
        c = open_client(paged)
        try:
            assert c.raw("NOECHO").endswith(b"Done.\r\n>")
            c.write(b"LISTPV POSITION\r")
            first = c.read_until(lambda b: b.endswith(b"<cr>"))
            assert first.startswith(b" 1:") and b"Type <cr>" in first, first
            assert c.quiet() == b"", "the controller waits for CR before the next page"
            c.write(b"\r")
            rest = c.until_prompt()
            assert rest.lstrip(b"\r\n").startswith(b" X:"), rest
        finally:
            c.close()


def test_cli_sim_controller_on_a_link(tmp_path: Path) -> None:
    link = tmp_path / "scorbot"
    spp = Path(sys.executable).with_name("spp")
    with (tmp_path / "stderr.log").open("wb") as log:
        proc = subprocess.Popen(
            [str(spp), "sim-controller", "--link", str(link), "--homing-s", "0.3"],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        try:
            deadline = time.monotonic() + 30.0
            while not link.exists():
                assert proc.poll() is None, (tmp_path / "stderr.log").read_text()
                assert time.monotonic() < deadline, "the link never appeared"
                time.sleep(0.02)
            c = ContractClient(str(link))
            try:
                c.drain()  # the tail of the power-up banner, if any
                reply = c.raw("NOECHO")
                assert reply in (b"NOECHO\r\nDone.\r\n>", b"NOECHODone.\r\n>"), reply
                assert c.listpv()[0] == (0,) * N_AXES
                assert c.lines("BOGUS") == ["*** UNKNOWN COMMAND"]
            finally:
                c.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=15)
    assert code == 0
    assert not link.exists(), "the link is removed on exit"
