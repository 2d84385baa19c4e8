"""The ACL dialect of docs/design.md §7 as pure code (sans-I/O, after h11).

Three layers, none of which touches a port or a clock:

* **Commands** -- :class:`Command` values built by the functions below
  (:func:`con`, :func:`setpv`, :func:`move`, ...), validated on
  construction, encoded by :func:`encode` as ASCII ending in CR.
* **The byte parser** -- :class:`ReplyParser` is fed arbitrary chunks of
  bytes (split anywhere) and yields :class:`Line`, :class:`Prompt` and
  :class:`PageBreak` events. It accepts CRLF, CR or LF line ends (a CRLF
  split across two chunks is one end), treats ``>`` at the start of a line
  as the prompt, ``Type <cr>`` as a page break, and drops XON/XOFF/NUL.
* **The session** -- :class:`AclSession` matches replies to the commands
  sent (several may be in flight: replies come back in order, each closed by
  a prompt), removes the controller's echo when echo is on, answers page
  breaks with CR, and keeps the last raw lines for error reports.
  :func:`check_reply` turns a reply into success or a :class:`ControllerError`
  / :class:`AclIOError`. The session has an explicit state
  (:class:`SessionState`, after h11's connection states): ready, awaiting a
  reply, needs-sync (out of step: only a sync may be sent) and error (the
  link failed). It also reports what the controller said on its own
  (:meth:`AclSession.pop_signals`): the power-up banner and unsolicited
  ``***`` lines.

Fault classification: :func:`classify_error` gives the :class:`ErrorKind` of
a ``***`` line, so callers test typed values, not substrings.

Reply readers: :func:`parse_position` (strict: ``LISTPV POSITION`` must give
exactly axes 1-5 as integers and nothing but axis and Cartesian values,
else the reply is garbled), :func:`parse_stored_counts` (a point's
read-back: each axis of its joint line on its own), :func:`parse_axis_counts` (lenient, ``1:c1 2:c2
...`` in any spacing) and :func:`parse_cartesian` (``X:x Y:y Z:z P:p R:r``).
"""

from __future__ import annotations

import enum
import re
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from scorbot_acl.errors import AclIOError, AclValueError, ControllerError, ErrorKind

CR = 0x0D
LF = 0x0A
XON = 0x11
XOFF = 0x13
NUL = 0x00
PROMPT = ord(">")

#: Axes a position can carry (5 arm axes; ACL allows up to 8 with peripherals).
MAX_AXIS = 8
#: Encoder counts accepted in SETPV (well beyond any axis's travel).
MAX_ABS_COUNTS = 9_999_999
#: Longest MOVE duration, hundredths of a second (about 16 minutes).
MAX_DURATION_CS = 100_000
#: Longest line the parser accumulates before it cuts the line (bytes).
DEFAULT_MAX_LINE = 1024

_NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,9}")
_AXIS_RE = re.compile(r"(?<![A-Za-z0-9.])([1-8])\s*:\s*([+-]?\d+)(?![\d.])")
_CART_RE = re.compile(r"\b([XYZPR])\s*:\s*([+-]?(?:\d+\.?\d*|\.\d+))", re.IGNORECASE)
_AXIS_IN_ERROR_RE = re.compile(r"AXIS\s+(\d+)", re.IGNORECASE)
_PAGE_RE = re.compile(rb"type\s*<cr>", re.IGNORECASE)


class Expect(enum.Enum):
    """What a successful reply to a command looks like."""

    DONE = "done"  # a ``Done.`` line
    DONE_OR_PROMPT = "done_or_prompt"  # ``Done.`` or a bare prompt (ECHO/NOECHO vary)
    DONE_OR_EXISTS = "done_or_exists"  # ``Done.`` or the point-already-exists warning
    HOMED = "homed"  # ``Homing complete(robot).``
    POSITION = "position"  # LISTPV lines carrying axes 1-5


@dataclass(frozen=True)
class Command:
    """One ACL command line (without its CR) and the reply it expects."""

    text: str
    expect: Expect = Expect.DONE

    @property
    def normalized(self) -> str:
        """Upper case, single spaces: how the echo of this command is recognised."""
        return normalize(self.text)

    @property
    def verb(self) -> str:
        """The command word, upper case (``SETPV`` for ``SETPV W[1] 2 300``)."""
        return self.normalized.split(" ", 1)[0]


def normalize(text: str) -> str:
    """Upper-case ``text`` and collapse runs of white space (commands are case-insensitive)."""
    return " ".join(text.upper().split())


def encode(command: Command) -> bytes:
    """The bytes to send for ``command``: ASCII text followed by CR."""
    return command.text.encode("ascii") + b"\r"


def encode_all(commands: Iterable[Command]) -> bytes:
    """The bytes of several commands sent back to back."""
    return b"".join(encode(c) for c in commands)


# --- command builders ---------------------------------------------------------------


def _check_name(name: str) -> str:
    if not _NAME_RE.fullmatch(name):
        raise AclValueError(
            f"position name {name!r} is invalid: 1-10 characters, a letter then letters, "
            "digits or '_'"
        )
    return name


def _check_int(label: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise AclValueError(f"{label} must be an integer, got {value!r}")
    if not low <= value <= high:
        raise AclValueError(f"{label} = {value} is outside {low}..{high}")
    return value


def _point(name: str, index: int | None) -> str:
    _check_name(name)
    if index is None:
        return name
    _check_int("position index", index, 1, 9999)
    return f"{name}[{index}]"


def con() -> Command:
    """``CON``: servo control on."""
    return Command("CON")


def coff() -> Command:
    """``COFF``: servo control off."""
    return Command("COFF")


def echo() -> Command:
    """``ECHO``: the controller echoes what it receives (``Done.`` or a bare prompt)."""
    return Command("ECHO", Expect.DONE_OR_PROMPT)


def noecho() -> Command:
    """``NOECHO``: the controller stops echoing (``Done.`` or a bare prompt)."""
    return Command("NOECHO", Expect.DONE_OR_PROMPT)


def home() -> Command:
    """``HOME``: home all axes; answers ``Homing complete(robot).`` after seconds."""
    return Command("HOME", Expect.HOMED)


def dimp(name: str, n: int) -> Command:
    """``DIMP name[n]``: define a vector of ``n`` (1..9999) positions."""
    _check_name(name)
    _check_int("vector length", n, 1, 9999)
    return Command(f"DIMP {name}[{n}]", Expect.DONE_OR_EXISTS)


def defp(name: str) -> Command:
    """``DEFP name``: define one position."""
    return Command(f"DEFP {_check_name(name)}", Expect.DONE_OR_EXISTS)


def setpv(name: str, index: int | None, axis: int, counts: int) -> Command:
    """``SETPV name[index] axis counts``: set one axis (1..8) of a position, encoder counts."""
    _check_int("axis", axis, 1, MAX_AXIS)
    _check_int("counts", counts, -MAX_ABS_COUNTS, MAX_ABS_COUNTS)
    return Command(f"SETPV {_point(name, index)} {axis} {counts}")


def move(name: str, index: int | None = None, duration_cs: int | None = None) -> Command:
    """``MOVE name[index] [dur]``: queue a joint move; ``duration_cs`` in 1/100 s."""
    text = f"MOVE {_point(name, index)}"
    if duration_cs is not None:
        text += f" {_check_int('duration_cs', duration_cs, 1, MAX_DURATION_CS)}"
    return Command(text)


def moved(name: str, index: int | None = None, duration_cs: int | None = None) -> Command:
    """``MOVED name[index] [dur]``: like :func:`move`, but answers when arrived."""
    text = f"MOVED {_point(name, index)}"
    if duration_cs is not None:
        text += f" {_check_int('duration_cs', duration_cs, 1, MAX_DURATION_CS)}"
    return Command(text)


def clrbuf() -> Command:
    """``CLRBUF``: drop the queued moves."""
    return Command("CLRBUF")


def abort() -> Command:
    """``A``: abort all motion now."""
    return Command("A")


def speed(percent: int) -> Command:
    """``SPEED n``: speed of moves without a duration, 1..100 % of each axis's top speed."""
    return Command(f"SPEED {_check_int('speed percent', percent, 1, 100)}")


def open_gripper() -> Command:
    """``OPEN``: open the gripper."""
    return Command("OPEN")


def close_gripper() -> Command:
    """``CLOSE``: close the gripper."""
    return Command("CLOSE")


def listpv_position() -> Command:
    """``LISTPV POSITION``: the current position, joints then Cartesian."""
    return Command("LISTPV POSITION", Expect.POSITION)


def listpv(name: str, index: int | None = None) -> Command:
    """``LISTPV name[index]``: what a defined position holds, joints then Cartesian.

    The read-back of a point: the reply has the form of ``LISTPV POSITION``'s
    and is read as strictly (:func:`parse_position`); a point with an axis
    never set answers ``*** POSITION NOT DEFINED``.
    """
    return Command(f"LISTPV {_point(name, index)}", Expect.POSITION)


# --- the byte parser ----------------------------------------------------------------


@dataclass(frozen=True)
class Line:
    """One output line, stripped of surrounding white space (never empty)."""

    text: str


@dataclass(frozen=True)
class Prompt:
    """The prompt ``>``: the controller is ready for the next command."""


@dataclass(frozen=True)
class PageBreak:
    """``Type <cr>``: the controller waits for CR before printing more."""


Event = Line | Prompt | PageBreak


class ReplyParser:
    """Incremental parser of the controller's output.

    Feed it chunks of bytes as they arrive, split anywhere; it returns the
    events completed by each chunk. Blank lines are dropped. A line longer
    than ``max_line`` bytes is cut into pieces of that length, so garbage
    without line ends cannot grow memory.
    """

    def __init__(self, max_line: int = DEFAULT_MAX_LINE) -> None:
        if max_line < 16:
            raise AclValueError(f"max_line = {max_line} is too small (at least 16 bytes)")
        self._max_line = max_line
        self._buf = bytearray()
        self._after_cr = False

    @property
    def partial(self) -> bytes:
        """Bytes of the line not yet terminated (for diagnostics)."""
        return bytes(self._buf)

    def feed(self, data: bytes) -> list[Event]:
        """Consume ``data`` and return the events it completes, in order."""
        events: list[Event] = []
        buf = self._buf
        for byte in data:
            if byte == LF and self._after_cr:
                self._after_cr = False
                continue  # the LF of a CRLF, possibly split across chunks
            self._after_cr = byte == CR
            if byte in (CR, LF):
                self._flush(events)
            elif byte in (XON, XOFF, NUL):
                continue
            elif byte == PROMPT and not buf.strip():
                buf.clear()
                events.append(Prompt())
            else:
                buf.append(byte)
                if byte == ord(">") and _PAGE_RE.search(buf):
                    buf.clear()
                    events.append(PageBreak())
                elif len(buf) >= self._max_line:
                    self._flush(events)
        return events

    def _flush(self, events: list[Event]) -> None:
        text = self._buf.decode("ascii", errors="replace").strip()
        self._buf.clear()
        if text:
            events.append(Line(text))


# --- reply readers ------------------------------------------------------------------


def is_error(line: str) -> bool:
    """True for an error line: starts with ``*** `` and is not a warning."""
    return line.startswith("***") and not is_warning(line)


def is_warning(line: str) -> bool:
    """True for a warning line (``*** WARNING *** ...``)."""
    return line.startswith("***") and "WARNING" in line.upper()


def is_done(line: str) -> bool:
    """True for the ``Done.`` line (the final period optional)."""
    return line.strip().lower().rstrip(".") == "done"


def resembles_done(line: str) -> bool:
    """True for a line one garbled, lost or extra character away from ``Done.``.

    A MOVE is answered ``Done.`` or a ``***`` line, which no single changed
    character turns into this: such a reply says the MOVE was taken.
    """
    text = line.strip().lower()
    return "*" not in text and _one_edit_apart(text, "done.")


def _one_edit_apart(a: str, b: str) -> bool:
    """At most one substitution, insertion or deletion turns ``a`` into ``b``."""
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        return sum(x != y for x, y in zip(a, b, strict=True)) <= 1
    short, long = (a, b) if len(a) < len(b) else (b, a)
    return any(long[:i] + long[i + 1 :] == short for i in range(len(long)))


def is_homed(line: str) -> bool:
    """True for ``Homing complete(robot).`` (any case, any spacing)."""
    return normalize(line).startswith("HOMING COMPLETE")


def is_system_ready(line: str) -> bool:
    """True for the banner's last line ``SYSTEM READY!``."""
    return normalize(line).startswith("SYSTEM READY")


def error_axis(line: str) -> int | None:
    """The axis number an error line names (``... AXIS n``), or None."""
    match = _AXIS_IN_ERROR_RE.search(line)
    return int(match.group(1)) if match else None


#: ``***`` line fragments and what they mean, tested in order (upper case).
_ERROR_KINDS: tuple[tuple[tuple[str, ...], ErrorKind], ...] = (
    (("IMPACT",), ErrorKind.IMPACT),
    (("CONTROL DISABLED",), ErrorKind.CONTROL_DISABLED),
    (("NOT HOMED",), ErrorKind.NOT_HOMED),
    (("HOME NOT DONE",), ErrorKind.NOT_HOMED),
    (("HOME", "FIRST"), ErrorKind.NOT_HOMED),
    (("NOT DEFINED",), ErrorKind.NOT_DEFINED),
    (("OUT OF RANGE",), ErrorKind.OUT_OF_RANGE),
    (("UNKNOWN COMMAND",), ErrorKind.UNKNOWN_COMMAND),
    (("BAD PARAMETER",), ErrorKind.BAD_PARAMETER),
    (("BUFFER FULL",), ErrorKind.BUFFER_FULL),
)


def classify_error(line: str) -> ErrorKind:
    """What an error line means: ``*** IMPACT PROTECTION AXIS 2`` -> ``ErrorKind.IMPACT``.

    ``NOT HOMED``, ``HOME NOT DONE`` and ``HOME ... FIRST`` all mean "not
    homed" (controllers word it differently); anything unknown is ``OTHER``.
    """
    text = normalize(line)
    for fragments, kind in _ERROR_KINDS:
        if all(f in text for f in fragments):
            return kind
    return ErrorKind.OTHER


def controller_error(line: str, command: str, lines: Iterable[str] = ()) -> ControllerError:
    """The :class:`ControllerError` for error ``line`` answering ``command``, classified."""
    return ControllerError(line, command, lines, axis=error_axis(line), kind=classify_error(line))


@dataclass(frozen=True)
class Position:
    """A checked ``LISTPV POSITION`` reply: ``counts`` of axes 1-5, Cartesian values."""

    counts: tuple[int, int, int, int, int]
    cartesian: tuple[tuple[str, float], ...]


def parse_position(lines: Sequence[str]) -> Position:
    """The joints of a ``LISTPV POSITION`` reply, checked strictly.

    The reply must hold each of axes 1-5 exactly once as an integer, and
    nothing else but further axes (6-8, peripherals), Cartesian values and
    white space; so a garbled byte that breaks a token is never read as a
    position. (A digit garbled into another digit cannot be seen here: the
    caller compares readings with each other and with its commands.)

    A reply of two lines whose first line alone is such a position (the
    joints, read strictly) and whose second line is garbled (the Cartesian
    line: a byte changed in it) gives the joints without Cartesian values:
    the joints are read from their own line only, so a byte changed in the
    other line cannot change them.

    Raises:
        AclIOError: the reply is not such a position (garbled or incomplete).
    """
    try:
        return _parse_position(lines)
    except AclIOError:
        if len(lines) != 2:
            raise
        try:
            joints = _parse_position(lines[:1])
        except AclIOError:
            raise AclIOError(f"garbled LISTPV reply: {list(lines)!r}") from None
        if joints.cartesian:
            raise
        return joints


def _parse_position(lines: Sequence[str]) -> Position:
    text = " ".join(lines).replace("\t", " ")
    if not text.isascii() or not text.isprintable():
        raise AclIOError(f"LISTPV reply with non-printable bytes: {list(lines)!r}")
    without_cart = _CART_RE.sub(" ", text)
    axes = _AXIS_RE.findall(without_cart)
    leftover = _AXIS_RE.sub(" ", without_cart).strip()
    if leftover:
        raise AclIOError(f"LISTPV reply with unexpected text {leftover[:40]!r}: {list(lines)!r}")
    counts: dict[int, int] = {}
    for axis_text, value in axes:
        axis = int(axis_text)
        if axis in counts:
            raise AclIOError(f"LISTPV reply names axis {axis} twice: {list(lines)!r}")
        counts[axis] = int(value)
    missing = [a for a in range(1, 6) if a not in counts]
    if missing:
        raise AclIOError(f"LISTPV reply without axes {missing}: {list(lines)!r}")
    cart: dict[str, float] = {}
    for key, value in _CART_RE.findall(text):
        if key.upper() in cart:
            raise AclIOError(f"LISTPV reply names {key.upper()} twice: {list(lines)!r}")
        cart[key.upper()] = float(value)
    five = (counts[1], counts[2], counts[3], counts[4], counts[5])
    return Position(five, tuple(sorted(cart.items())))


_TOKEN_RE = re.compile(r"(?<![^\s])([1-8])[ \t]*:[ \t]*([+-]?\d{1,9})(?![^\s])")


def parse_stored_counts(lines: Sequence[str], n_axes: int = 5) -> tuple[int | None, ...]:
    """What a ``LISTPV name[i]`` read-back shows of each axis: its joint line, axis by axis.

    A read-back is compared with counts the caller knows, so only the joint
    line (the reply's first line) matters, and each axis on its own: axis k is
    known when ``k:counts`` (any spacing around the colon) stands once on the
    line as a token of its own (white space or the line's ends around it), in
    order. A token garbled out of shape, an axis named twice or out of order:
    each makes the axes it touches unknown (None), never another axis's value.
    A digit garbled into another digit passes here and is caught by the
    comparison (the caller sends that axis again). The Cartesian line is not
    read.
    """
    unknown: list[int | None] = [None] * n_axes
    if not lines:
        return tuple(unknown)
    line = lines[0].replace("\t", " ")
    if not line.isascii() or not line.isprintable() or dialect_error(line):
        return tuple(unknown)
    matches = list(_TOKEN_RE.finditer(line))
    labels = [int(m.group(1)) for m in matches]
    for i, m in enumerate(matches):
        label = labels[i]
        in_order = (i == 0 or labels[i - 1] < label) and (
            i == len(matches) - 1 or label < labels[i + 1]
        )
        if label <= n_axes and labels.count(label) == 1 and in_order:
            unknown[label - 1] = int(m.group(2))
    return tuple(unknown)


def dialect_error(line: str) -> bool:
    """True for any ``***`` line (an error or a warning)."""
    return line.lstrip().startswith("***")


def parse_axis_counts(lines: Iterable[str]) -> dict[int, int]:
    """Axis counts from LISTPV lines: ``1:c1 2:c2 ...`` in any spacing, over several lines.

    Cartesian values (``X:x`` ...) and error lines are ignored; a later value
    of an axis overrides an earlier one.
    """
    counts: dict[int, int] = {}
    for line in lines:
        if is_error(line):
            continue
        for axis, value in _AXIS_RE.findall(_CART_RE.sub(" ", line)):
            counts[int(axis)] = int(value)
    return counts


def parse_cartesian(lines: Iterable[str]) -> dict[str, float]:
    """Cartesian values from LISTPV lines: ``X Y Z`` (mm) ``P R`` (degrees), any spacing."""
    values: dict[str, float] = {}
    for line in lines:
        for key, value in _CART_RE.findall(line):
            values[key.upper()] = float(value)
    return values


# --- the session --------------------------------------------------------------------


class SessionState(enum.Enum):
    """Where the exchange stands (after h11's connection states).

    * ``READY`` -- in step, nothing pending: commands may be sent.
    * ``AWAITING_REPLY`` -- commands sent, replies pending (more may be
      pipelined behind them).
    * ``NEEDS_SYNC`` -- out of step (a timeout, a garbled reply, an abort,
      a pause, a new link, the banner): only a sync (``send(..., sync=True)``)
      may be sent until :meth:`AclSession.synced`.
    * ``ERROR`` -- the link failed: nothing may be sent; a new link calls
      :meth:`AclSession.reset`.
    """

    READY = "ready"
    AWAITING_REPLY = "awaiting_reply"
    NEEDS_SYNC = "needs_sync"
    ERROR = "error"


@dataclass(frozen=True)
class BannerSeen:
    """The controller printed its power-up banner's last line (``SYSTEM READY!``)."""

    line: str


@dataclass(frozen=True)
class ErrorLine:
    """A ``***`` line that answered no pending command (e.g. impact while idle)."""

    line: str
    kind: ErrorKind
    axis: int | None


Signal = BannerSeen | ErrorLine


@dataclass(frozen=True)
class Reply:
    """The lines a command produced before its prompt (echo removed)."""

    command: Command
    lines: tuple[str, ...]

    @property
    def error(self) -> str | None:
        """The first error line, or None."""
        return next((ln for ln in self.lines if is_error(ln)), None)

    @property
    def error_kind(self) -> ErrorKind | None:
        """What the first error line means, or None without one."""
        error = self.error
        return None if error is None else classify_error(error)

    @property
    def warnings(self) -> tuple[str, ...]:
        """The warning lines."""
        return tuple(ln for ln in self.lines if is_warning(ln))


@dataclass
class _Pending:
    command: Command
    lines: list[str] = field(default_factory=list)
    echo_seen: bool = False
    abandoned: bool = False
    background: bool = False


class AclSession:
    """Sans-I/O exchange state: commands out, replies in, matched in order.

    Use: ``data = session.send(commands)``; write ``data``; for every chunk
    read, ``reply_bytes = session.receive(chunk)`` (write ``reply_bytes`` if
    not empty: CR answering a page break); take finished replies with
    :meth:`pop_replies` and what the controller said on its own with
    :meth:`pop_signals`. :attr:`state` says what may be sent
    (:class:`SessionState`); :meth:`lose_step` / :meth:`synced` /
    :meth:`fail` / :meth:`reset` move it.

    A prompt closes the oldest pending command's reply only when that reply
    has at least one line (every command of the table prints one), or when
    the command accepts a bare prompt (``ECHO``/``NOECHO``) and this
    controller has not been seen answering them ``Done.``
    (:attr:`echo_answers_done`); any other prompt with nothing before it is an
    idle or stale prompt and is skipped. A line
    equal to the pending command (normalised) seen before any other line is
    its echo and is dropped, so the session works with echo on or off. Lines
    while nothing is pending are kept in :attr:`unsolicited`.
    """

    def __init__(self, history: int = 32, max_line: int = DEFAULT_MAX_LINE) -> None:
        self._max_line = max_line
        self._parser = ReplyParser(max_line)
        self._pending: deque[_Pending] = deque()
        self._done: deque[Reply] = deque()
        self._background: deque[Reply] = deque()
        self._signals: deque[Signal] = deque(maxlen=history)
        self._out_of_step: str | None = None
        self._error: str | None = None
        # Once the controller has answered ECHO/NOECHO with "Done.", a bare prompt
        # never closes them again (it would be a stale prompt, not an answer).
        self.echo_answers_done = False
        self.history: deque[str] = deque(maxlen=history)
        self.unsolicited: deque[str] = deque(maxlen=history)
        self.prompts = 0
        self.page_breaks = 0
        self.echoes = 0  # replies whose echo was removed (the controller echoes)

    # --- state --------------------------------------------------------------------------

    @property
    def state(self) -> SessionState:
        """The exchange's state now (see :class:`SessionState`)."""
        if self._error is not None:
            return SessionState.ERROR
        if self._out_of_step is not None:
            return SessionState.NEEDS_SYNC
        return SessionState.AWAITING_REPLY if self._pending else SessionState.READY

    @property
    def out_of_step_reason(self) -> str | None:
        """Why the session needs a sync (None when in step)."""
        return self._out_of_step

    def lose_step(self, reason: str) -> None:
        """The replies can no longer be matched (``reason``): forget pending commands
        and partial input; state NEEDS_SYNC (unless ERROR)."""
        self._clear()
        if self._out_of_step is None:
            self._out_of_step = reason

    def begin_sync(self) -> None:
        """Start a sync attempt: forget pending commands and partial input."""
        self._clear()

    def synced(self) -> None:
        """A sync succeeded: replies are in step again (NEEDS_SYNC -> READY)."""
        self._out_of_step = None

    def fail(self, reason: str) -> None:
        """The link failed: state ERROR until :meth:`reset`."""
        self._clear()
        self._error = reason

    def reset(self) -> None:
        """A new link: forget everything pending; state NEEDS_SYNC."""
        self._clear()
        self._signals.clear()
        self._error = None
        self._out_of_step = "new link"

    def _clear(self) -> None:
        self._parser = ReplyParser(self._max_line)
        self._pending.clear()
        self._done.clear()
        self._background.clear()

    # --- commands out ---------------------------------------------------------------------

    @property
    def pending(self) -> int:
        """Commands sent whose reply has not been closed by a prompt."""
        return len(self._pending)

    def send(
        self, commands: Sequence[Command], *, background: bool = False, sync: bool = False
    ) -> bytes:
        """Register ``commands`` as sent (in order) and return their bytes.

        ``background``: nobody waits for these replies; they are kept apart
        and taken with :meth:`pop_background` (e.g. a LISTPV read while the
        caller goes on). ``sync``: the commands re-synchronise the session
        (the only ones allowed in NEEDS_SYNC).

        Raises:
            AclIOError: the state forbids sending (ERROR, or NEEDS_SYNC
                without ``sync``); nothing is registered.
        """
        if self._error is not None:
            raise AclIOError(f"the link failed ({self._error}): nothing can be sent")
        if self._out_of_step is not None and not sync:
            raise AclIOError(f"the exchange is out of step ({self._out_of_step}): sync first")
        for command in commands:
            self._pending.append(_Pending(command, background=background))
            self.history.append(f"> {command.text}")
        return encode_all(commands)

    def note_sent(self, text: str) -> None:
        """Record raw bytes sent outside any command (e.g. a bare CR) in the history."""
        self.history.append(f"> {text}")

    # --- bytes in -------------------------------------------------------------------------

    def receive(self, data: bytes) -> bytes:
        """Consume received bytes; return bytes to send back at once (CR per page break)."""
        answer = bytearray()
        for event in self._parser.feed(data):
            if isinstance(event, Line):
                self._on_line(event.text)
            elif isinstance(event, Prompt):
                self.prompts += 1
                if self._pending and self._closes(self._pending[0]):
                    head = self._pending.popleft()
                    reply = Reply(head.command, tuple(head.lines))
                    if head.background:
                        self._background.append(reply)
                    elif not head.abandoned:
                        self._done.append(reply)
            else:
                self.page_breaks += 1
                self.history.append("< Type <cr>")
                answer += b"\r"
        return bytes(answer)

    def _closes(self, head: _Pending) -> bool:
        if head.lines:
            if head.command.expect is Expect.DONE_OR_PROMPT and any(map(is_done, head.lines)):
                self.echo_answers_done = True
            return True
        return head.command.expect is Expect.DONE_OR_PROMPT and not self.echo_answers_done

    def _on_line(self, text: str) -> None:
        self.history.append(f"< {text}")
        if is_system_ready(text):
            self._signals.append(BannerSeen(text))
        if not self._pending:
            self.unsolicited.append(text)
            if is_error(text):
                self._signals.append(ErrorLine(text, classify_error(text), error_axis(text)))
            return
        head = self._pending[0]
        line = normalize(text)
        if not head.lines and not head.echo_seen and line == head.command.normalized:
            head.echo_seen = True
            self.echoes += 1
            return
        if any(line == p.command.normalized for p in self._pending):
            self.echoes += 1  # an echo out of its place (replies and echoes interleaved)
        head.lines.append(text)

    def pop_replies(self) -> list[Reply]:
        """The replies completed so far, oldest first (removed from the session)."""
        replies = list(self._done)
        self._done.clear()
        return replies

    def pop_background(self) -> list[Reply]:
        """The completed replies of background commands, oldest first (removed)."""
        replies = list(self._background)
        self._background.clear()
        return replies

    def pop_signals(self) -> list[Signal]:
        """What the controller said on its own since the last call, oldest first."""
        signals = list(self._signals)
        self._signals.clear()
        return signals

    @property
    def background_pending(self) -> int:
        """Background commands whose reply has not been closed yet."""
        return sum(1 for p in self._pending if p.background)

    def abandon(self) -> None:
        """Nobody waits for the pending replies any more (the caller was cancelled).

        Their replies are still matched when they arrive, so the link stays in
        step, but they are dropped instead of being returned by :meth:`pop_replies`.
        """
        for pending in self._pending:
            pending.abandoned = True
        self._done.clear()


def check_reply(reply: Reply, history: Iterable[str] = ()) -> Reply:
    """Return ``reply`` if it is the success its command expects.

    Raises:
        ControllerError: the reply holds an error line (``*** ...``), classified.
        AclIOError: the reply is neither the expected success nor an error
            (garbled or out of step); for ``LISTPV POSITION`` also a reply
            that :func:`parse_position` refuses.
    """
    lines = tuple(history) or tuple(f"< {ln}" for ln in reply.lines)
    error = reply.error
    if error is not None:
        raise controller_error(error, reply.command.text, lines)
    expect = reply.command.expect
    ok: bool
    if expect is Expect.DONE:
        ok = any(is_done(ln) for ln in reply.lines)
    elif expect is Expect.DONE_OR_PROMPT:
        ok = not reply.lines or any(is_done(ln) for ln in reply.lines)
    elif expect is Expect.DONE_OR_EXISTS:
        ok = any(is_done(ln) or "ALREADY EXISTS" in ln.upper() for ln in reply.lines)
    elif expect is Expect.HOMED:
        ok = any(is_homed(ln) for ln in reply.lines)
    else:
        try:
            parse_position(reply.lines)
        except AclIOError as exc:
            raise AclIOError(f"garbled reply to {reply.command.text!r}: {exc}", lines) from exc
        ok = True
    if not ok:
        raise AclIOError(
            f"unexpected reply to {reply.command.text!r}: {list(reply.lines)!r}", lines
        )
    return reply
