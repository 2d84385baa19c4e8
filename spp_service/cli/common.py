"""Helpers shared by the subcommands: logging set-up and formats, JSON output, errors, paths."""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import json
import logging
import os
import re
import socket
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

#: The log formats of ``--log-format``.
LOG_FORMATS = ("console", "json", "journald", "journal")
#: syslog priorities of structlog's levels (sd-daemon(3) ``<N>`` prefixes).
_PRIORITY = {"critical": 2, "exception": 3, "error": 3, "warning": 4, "warn": 4, "info": 6}


class _CurrentStderr:
    """A file that writes to whatever ``sys.stderr`` is at the time of writing.

    structlog caches its logger, and with it the file object; binding the
    stream of the moment would keep writing to a stream that was replaced
    and closed since (pytest's capture, a redirected stderr). A write that
    fails (a closed stderr, EPIPE from a reader that went away) is dropped
    and counted: logging never stops the program.
    """

    dropped = 0

    def write(self, text: str) -> int:
        try:
            return sys.stderr.write(text)
        except (OSError, ValueError, AttributeError):  # closed, broken pipe, or None
            type(self).dropped += 1
            return 0

    def flush(self) -> None:
        try:
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):
            type(self).dropped += 1


def journal_stream(stream: Any = None, environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` (default stderr) is connected to the journal ($JOURNAL_STREAM).

    systemd sets ``JOURNAL_STREAM=<device>:<inode>`` for a service whose
    output goes to journald; a stream matches when its file has that device
    and inode (a redirected stderr of a child does not).
    """
    env = os.environ if environ is None else environ
    value = env.get("JOURNAL_STREAM", "")
    device, _, inode = value.partition(":")
    if not (device.isdigit() and inode.isdigit()):
        return False
    try:
        st = os.fstat((stream if stream is not None else sys.stderr).fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return st.st_dev == int(device) and st.st_ino == int(inode)


def default_log_format(stream: Any = None, environ: Mapping[str, str] | None = None) -> str:
    """journald when stderr is the journal, console on a terminal, json otherwise."""
    stream = stream if stream is not None else sys.stderr
    if journal_stream(stream, environ):
        return "journald"
    try:
        return "console" if stream.isatty() else "json"
    except (OSError, ValueError, AttributeError):
        return "json"


class JournaldRenderer:
    """A JSON line with the syslog priority in front (``<3>{...}``), as journald reads it.

    journald takes ``<N>`` at a line's start as the priority (sd-daemon(3)),
    so ``journalctl -p err`` finds errors; the rest of the line is the JSON
    event (``journalctl -o cat`` shows it).
    """

    def __init__(self) -> None:
        self._json = structlog.processors.JSONRenderer()

    def __call__(self, logger: Any, name: str, event_dict: Any) -> str:
        level = str(event_dict.get("level", name)).lower()
        text = self._json(logger, name, event_dict)
        if isinstance(text, bytes):
            text = text.decode("utf-8", "replace")
        return f"<{_PRIORITY.get(level, 7)}>{text}"


# --- the native journal (--log-format journal) ---------------------------------------------

#: journald's socket for native entries (systemd.io JOURNAL_NATIVE_PROTOCOL).
JOURNAL_SOCKET = "/run/systemd/journal/socket"
#: The environment variable that names another socket (a journald of a test's own).
JOURNAL_SOCKET_ENV = "SPP_JOURNAL_SOCKET"
#: ``SYSLOG_IDENTIFIER`` of every entry (``journalctl -t spp``).
SYSLOG_IDENTIFIER = "spp"
#: Fields spp sets itself; an event key that upper-cases to one of these (or to a name
#: journald refuses) is sent as ``SPP_<NAME>``.
_OWN_FIELDS = frozenset(
    {"MESSAGE", "PRIORITY", "SYSLOG_IDENTIFIER", "CODE_FILE", "CODE_LINE", "CODE_FUNC"}
    | {"MESSAGE_ID", "SYSLOG_FACILITY", "SYSLOG_PID", "SYSLOG_TIMESTAMP", "SYSLOG_RAW"}
    | {"ERRNO", "TID", "UNIT", "USER_UNIT", "INVOCATION_ID", "USER_INVOCATION_ID"}
    | {"DOCUMENTATION", "COREDUMP_UNIT", "OBJECT_PID"}
)
_FIELD_NAME = re.compile(r"[A-Z][A-Z0-9_]*")
#: journald keeps field names of at most 64 characters.
_FIELD_MAX = 64
#: Keys the call site adds (structlog's CallsiteParameterAdder) and their journal fields.
_CODE_KEYS = {"pathname": "CODE_FILE", "lineno": "CODE_LINE", "func_name": "CODE_FUNC"}
#: Keys left out of MESSAGE's summary (they have their own fields, or the journal's).
_NOT_IN_SUMMARY = frozenset({"event", "level", "timestamp", "exception", *_CODE_KEYS})
_SAY_EVENTS = frozenset({"spp.say", "spp.error"})
_LOGFMT = structlog.processors.LogfmtRenderer(bool_as_flag=False)


@functools.lru_cache(maxsize=1024)
def journal_field_name(key: str) -> str:
    """The journal field of an event key: upper case, ``[A-Z0-9_]``, at most 64 characters.

    ``robot`` -> ``ROBOT``, ``elapsed-s`` -> ``ELAPSED_S``; a key whose name would be
    one spp sets itself (``priority``), start with a digit or an underscore (the
    journal's trusted fields) becomes ``SPP_<NAME>``.
    """
    name = re.sub(r"[^A-Z0-9_]", "_", key.upper())
    if not _FIELD_NAME.fullmatch(name) or name in _OWN_FIELDS:
        name = f"SPP_{name}"
    return name[:_FIELD_MAX]


def _field_value(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, int | float):
        return str(value)
    return json.dumps(value, default=str)


def _summary(event: Mapping[str, Any]) -> str:
    """MESSAGE of an event: its name then ``key=value`` pairs (logfmt), the exception after.

    A message for the user (:func:`say`: ``spp.say``, ``spp.error``) is its own text.
    """
    name = str(event.get("event", ""))
    text = event.get("message")
    if name in _SAY_EVENTS and isinstance(text, str):
        line = text
    else:
        rest = {k: v for k, v in event.items() if k not in _NOT_IN_SUMMARY}
        pairs = _LOGFMT(None, "", rest)
        line = f"{name} {pairs}".strip()
    exception = event.get("exception")
    if exception:
        line = f"{line}\n{exception}"
    return line


def journal_fields(event: Mapping[str, Any]) -> list[tuple[str, str]]:
    """One event as journal fields: PRIORITY, MESSAGE, SYSLOG_IDENTIFIER, CODE_* and each key.

    PRIORITY is the level's syslog priority (error 3, warning 4, info 6, debug 7);
    MESSAGE the :func:`_summary`; CODE_FILE/CODE_LINE/CODE_FUNC the call site where
    the event has it (``pathname``, ``lineno``, ``func_name``); every other key its
    :func:`journal_field_name` (``EVENT``, ``LEVEL``, ``TIMESTAMP``, ``ROBOT``, the
    traceback as ``EXCEPTION``), with strings as they are, numbers as text and
    anything else as JSON.
    """
    level = str(event.get("level", "info")).lower()
    fields = [
        ("PRIORITY", str(_PRIORITY.get(level, 7))),
        ("MESSAGE", _summary(event)),
        ("SYSLOG_IDENTIFIER", SYSLOG_IDENTIFIER),
    ]
    for key, value in event.items():
        code = _CODE_KEYS.get(key)
        if code is not None:
            if value is not None:
                fields.append((code, _field_value(value)))
            continue
        if key == "message" and str(event.get("event")) in _SAY_EVENTS:
            continue  # MESSAGE has it
        fields.append((journal_field_name(key), _field_value(value)))
    return fields


class JournalSink:
    """Sends events to journald's native socket; an event it cannot send goes to stderr.

    The datagrams are written by ``logging_journald.JournaldTransport`` (pure
    Python, no libsystemd: the native protocol with binary values for text with
    newlines, a sealed memfd for an entry too big for a datagram; each datagram
    addressed to the socket's path, so a restarted journald gets the next entry
    again): a robot PC's install stays pure
    Python, where ``systemd-python`` needs libsystemd's headers and a compiler
    and ``cysystemd`` ships a libsystemd of its own in wheels for one glibc
    range each (2.x: glibc 2.34 and later). :meth:`open` connects to ``path``
    (default ``$SPP_JOURNAL_SOCKET`` or :data:`JOURNAL_SOCKET`) and returns None,
    or why it could not. :meth:`emit` never raises: an entry that cannot be sent
    (the socket gone, a send the system refuses) is written to stderr as a journald line
    (``<N>{json}``), and the first of a run of such failures says so in a
    warning line (``log.journal_unavailable``) before it. Thread-safe. A send
    blocks while journald's queue is full, as a write to the journal's stream does.
    """

    def __init__(self, path: str | None = None) -> None:
        self.path = path or os.environ.get(JOURNAL_SOCKET_ENV) or JOURNAL_SOCKET
        self._transport: Any = None
        self._lock = threading.Lock()
        self._failing = False
        self.sent = 0  #: entries journald took
        self.fell_back = 0  #: entries written to stderr instead

    def open(self) -> str | None:
        """Connect to the socket; None when connected, else the reason (one line)."""
        try:
            from logging_journald import (  # type: ignore[import-untyped]
                JournaldTransport,
            )
        except ImportError as exc:  # an install without the dependency
            return f"logging-journald is not installed ({exc})"
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            probe.connect(self.path)  # journald listens there
        except OSError as exc:
            return f"{self.path}: {exc.strerror or exc}"
        finally:
            probe.close()
        # addressed at each send, as sd_journal_sendv() does: a journald that comes back
        # (a new socket at the path) gets the next entry without a reconnect
        self._transport = JournaldTransport(socket_path=self.path, connected=False)
        return None

    def emit(self, event: Mapping[str, Any]) -> None:
        """Send ``event`` (a structlog event dict); on failure, stderr (class docstring)."""
        fields = journal_fields(event)
        with self._lock:
            error: OSError | None = None
            if self._transport is not None:
                try:
                    self._transport.send(fields)
                except OSError as exc:
                    error = exc
                else:
                    self.sent += 1
                    self._failing = False
                    return
            self.fell_back += 1
            if not self._failing:
                self._failing = True
                detail = f"{self.path}: {error.strerror or error}" if error else "not connected"
                _write_line(journald_line(_unavailable_event(detail, self.path)))
            rest = {k: v for k, v in event.items() if k not in _CODE_KEYS}
            _write_line(journald_line(rest))


def journald_line(event: Mapping[str, Any]) -> str:
    """``<N>{json}``: the event as one JSON line behind its syslog priority."""
    level = str(event.get("level", "info")).lower()
    return f"<{_PRIORITY.get(level, 7)}>{json.dumps(dict(event), default=str)}"


def _now_iso() -> str:
    return dt.datetime.now(dt.UTC).isoformat().replace("+00:00", "Z")


def _unavailable_event(detail: str, path: str) -> dict[str, Any]:
    return {
        "event": "log.journal_unavailable",
        "socket": path,
        "detail": detail,
        "fallback": "journald lines (<N>{json}) on stderr",
        "level": "warning",
        "timestamp": _now_iso(),
    }


def _write_line(line: str) -> None:
    stream = _CurrentStderr()
    stream.write(line + "\n")
    stream.flush()


class _JournalLogger:
    """structlog's logger for the journal format: each method hands the event to the sink."""

    def __init__(self, sink: JournalSink) -> None:
        self._sink = sink

    def msg(self, event: Mapping[str, Any]) -> None:
        self._sink.emit(event)

    debug = info = warning = warn = error = critical = exception = fatal = failure = msg


def _to_journal_logger(
    logger: Any, name: str, event_dict: Any
) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """The chain's last processor for the journal: the event dict itself, to the logger."""
    return (dict(event_dict),), {}


def _caller() -> dict[str, Any]:
    """The call site of the first frame outside this module (CODE_* for :func:`say`)."""
    frame = sys._getframe(1)
    while frame.f_back is not None and frame.f_code.co_filename == __file__:
        frame = frame.f_back
    return {
        "pathname": frame.f_code.co_filename,
        "lineno": frame.f_lineno,
        "func_name": frame.f_code.co_name,
    }


@dataclass
class _LogState:
    """The format chosen by :func:`configure_logging` (one per process), and whether
    :func:`say` writes structured events (``structured``) or plain lines."""

    format: str | None = None
    structured: bool = False
    sink: JournalSink | None = None
    #: sockets already found absent (the warning is written once a process)
    absent: set[str] = field(default_factory=set)


_STATE = _LogState()


def log_format() -> str | None:
    """The format :func:`configure_logging` chose; None before it ran (plain text)."""
    return _STATE.format


def configure_logging(
    verbosity: int = 0, fmt: str | None = None, structured: bool | None = None
) -> str:
    """Configure structlog once, on stderr; returns the format used.

    ``fmt``: "console" (key-value lines for people), "json" (one JSON object
    a line), "journald" (JSON with a ``<N>`` priority prefix), "journal"
    (each event an entry of the native journal, :class:`JournalSink`: its
    fields, PRIORITY, MESSAGE, SYSLOG_IDENTIFIER=spp, CODE_*); None =
    :func:`default_log_format`. Logs go to stderr so that stdout carries
    only results; a failing stderr never raises. When the journal's socket
    cannot be reached, "journal" falls back to journald lines on stderr after
    one ``log.journal_unavailable`` warning line (once a process), and
    "journald" is returned. ``structured``: whether the
    messages for the user (:func:`say`, :func:`fail`) are events in that
    format too; None = for journald and journal and for a format asked for by
    name, not for the json a tool falls back to off a terminal (its error
    lines stay the text scripts read, docs/design.md §10). A daemon (``spp
    service``) passes True: its stream is one format whatever runs it.
    """
    explicit = fmt is not None
    fmt = fmt or default_log_format()
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format {fmt!r}: one of {', '.join(LOG_FORMATS)}")
    level = logging.WARNING - 10 * min(verbosity, 2)
    sink: JournalSink | None = None
    if fmt == "journal":
        sink = JournalSink()
        why = sink.open()
        if why is not None:
            path, sink, fmt = sink.path, None, "journald"
            if why not in _STATE.absent:
                _STATE.absent.add(why)
                _write_line(journald_line(_unavailable_event(why, path)))
    processors: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso"),
    ]
    renderer: Any
    factory: Any = structlog.PrintLoggerFactory(file=_CurrentStderr())  # type: ignore[arg-type]
    if sink is not None:
        journal = sink
        processors.append(
            structlog.processors.CallsiteParameterAdder(
                {
                    structlog.processors.CallsiteParameter.PATHNAME,
                    structlog.processors.CallsiteParameter.LINENO,
                    structlog.processors.CallsiteParameter.FUNC_NAME,
                }
            )
        )
        renderer = _to_journal_logger

        def factory(*args: Any) -> _JournalLogger:
            return _JournalLogger(journal)

    elif fmt == "console":
        try:
            colors = sys.stderr.isatty()
        except (OSError, ValueError, AttributeError):
            colors = False
        renderer = structlog.dev.ConsoleRenderer(colors=colors)
    elif fmt == "journald":
        renderer = JournaldRenderer()
    else:
        renderer = structlog.processors.JSONRenderer()
    structlog.configure(
        processors=[*processors, structlog.processors.format_exc_info, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=factory,
        cache_logger_on_first_use=True,
    )
    _STATE.format = fmt
    _STATE.sink = sink
    if structured is None:
        structured = fmt in ("journald", "journal") or (explicit and fmt == "json")
    _STATE.structured = structured and fmt != "console"
    return fmt


def say(text: str, level: str = "info", **fields: Any) -> None:
    """A line for the user on stderr, in the stream's one format.

    Plain ``text`` unless :func:`configure_logging` made messages structured;
    then, in json or journald, an event ``{"event": "spp.say", "message":
    text, "level": level, ...}`` (``spp.error`` for errors; shown at every
    verbosity); in journal, that event as an entry whose MESSAGE is ``text``
    and whose CODE_* name the caller.
    """
    fmt = _STATE.format
    if not _STATE.structured or fmt in (None, "console"):
        print(text, file=_CurrentStderr(), flush=True)
        return
    event = {
        "event": "spp.say" if level != "error" else "spp.error",
        "message": text,
        **fields,
        "level": level,
        "timestamp": _now_iso(),
    }
    if fmt == "journal" and _STATE.sink is not None:
        _STATE.sink.emit({**event, **_caller()})
        return
    line = json.dumps(event, default=str)
    if fmt == "journald":
        line = f"<{_PRIORITY.get(level, 6)}>{line}"
    print(line, file=_CurrentStderr(), flush=True)


def add_report_flags(parser: argparse.ArgumentParser, default_seed: int = 1) -> None:
    """The flags every reporting subcommand has (docs/design.md §10)."""
    parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument("--seed", type=int, default=default_seed, help="random seed")


def print_json(document: Any) -> None:
    """Print strict JSON (no NaN/Infinity) on stdout."""
    print(json.dumps(document, allow_nan=False, indent=None))


def fail(message: str, status: int = 2) -> int:
    """Report an error for the user on stderr (:func:`say`, level error); the exit status."""
    say(f"spp: error: {message}", level="error")
    return status


def user_path(text: str) -> Path:
    """A path as the user typed it: ``~`` expanded, relative to the working directory.

    For flags like ``--pki lab-pki`` or ``--pki ~/.config/spp/pki`` (a tilde
    inside quotes reaches the program unexpanded). The result is absolute, so
    it names the same file when handed to a child in another folder.
    """
    return Path(os.path.abspath(os.path.expanduser(text)))
