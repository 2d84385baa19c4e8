"""A small Zenoh operator client for a running cell (docs/design.md §8).

What an operator (or a script, or the cell runner's dispatcher) does to a cell:
dispatch a pick-and-place job to one robot, ask one or all robots for their
status, cancel a job, reset a fault, engage or release the cell's e-stop, and
follow the robots' states and events.

Identity-bound requests: every query goes to
``spp/<cell>/robots/<robot>/<verb>/<identity>`` (verb ``jobs``, ``status``,
``cancel``, ``reset``) and every e-stop put to ``spp/<cell>/estop/<identity>``
with ``"by": <identity>`` in its payload. The identity is ``--as`` (the
certificate's name in a secured cell), else ``<tool>-<pid>``
(:attr:`ConnectOptions.requester`), so two tools never share a rate-limit
bucket. A service that declares only the bare keys of the first contract
(``robots/<robot>/<verb>``) answers nothing on the suffixed key: a query that
gets no reply at all there (no queryable matched, which Zenoh says at once)
is asked again on the bare key, with the identity as the query's attachment.
The e-stop is put on both keys, the suffixed one last (a service that hears
both records the last engage's source); an engage or a release received
twice is the same stop.

The payloads and key expressions are those of
:mod:`spp_service.wire.messages`. Replies are read strictly; one robot whose
reply is refused (over 16 KiB, malformed, an error) never hides the others:
:meth:`OperatorClient.status_report` returns the good replies and names the
broken robots. Error replies are raised as :class:`ServiceReplyError`
carrying the service's own ``error`` code and ``detail``; Zenoh's own
``Timeout`` error reply (a queryable matched and did not answer in time) is a
:class:`NoReplyError`, like no reply at all.

Connecting: by default a Zenoh *client* session to ``tcp/127.0.0.1:7447``
(what ``spp cell --insecure`` opens). With a PKI folder and an identity
(``ConnectOptions.pki`` and ``identity``, ``--pki DIR --as NAME``) the session
runs mutual TLS and the cell's access control
(:mod:`spp_service.security.zenoh_security`) on ``tls/`` endpoints. In *peer*
mode the session also learns the other peers through gossip. Multicast
scouting is always off.

The API is synchronous (Zenoh's Python API blocks on replies); callbacks given
to the ``subscribe_*`` methods run on Zenoh's threads and must only hand the
message over (a ``queue.Queue.put`` or ``loop.call_soon_threadsafe``).
"""

from __future__ import annotations

import json
import math
import os
import queue
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, TypeVar

import structlog
import zenoh
from pydantic import BaseModel

from spp_service.errors import ConfigError, ServiceError
from spp_service.security.pki import Pki, Role
from spp_service.security.zenoh_security import ZenohSecurity, check_endpoints
from spp_service.wire import messages as msg
from spp_service.wire import zenoh_config

_log = structlog.get_logger(__name__)

#: Where ``spp cell --insecure`` listens for outside clients (docs/design.md §10).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Where ``spp cell`` listens for outside clients (mutual TLS).
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"

#: The request verbs of the identity-bound keys (CONTRACT: robots/<robot>/<verb>/<identity>).
Verb = Literal["jobs", "status", "cancel", "reset"]
#: Verbs an observer may not send (its identity may ask for status only).
_OPERATOR_VERBS = frozenset({"jobs", "cancel", "reset"})
#: Longest e-stop reason sent, characters (the payload stays far below 16 KiB).
MAX_REASON = 500

ZenohMode = Literal["client", "peer"]
_M = TypeVar("_M", bound=BaseModel)

#: Engine source locations in Zenoh's error texts (``at /root/.cargo/.../x.rs:447.``).
_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+(?::\d+)?\.?|\S+\.rs:\d+(?::\d+)?")


def clean_zenoh_error(exc: BaseException) -> str:
    """Zenoh's error text without the engine's (Rust) source paths."""
    text = _RUST_SOURCE.sub("", str(exc)).strip()
    return re.sub(r"\s{2,}", " ", text) or type(exc).__name__


class ServiceReplyError(ServiceError):
    """A service answered with an error reply; ``code`` and ``detail`` are as it sent them.

    ``payload`` is the raw reply text (what the service put on the wire).
    """

    def __init__(self, robot: str, code: str, detail: str, payload: str) -> None:
        super().__init__(f"{robot} refused: {detail} ({code})")
        self.robot = robot
        self.code = code
        self.detail = detail
        self.payload = payload


class NoReplyError(ServiceError, TimeoutError):
    """Nobody answered a query within the timeout (robot down, wrong cell or endpoint)."""


class UnknownRobotError(NoReplyError):
    """The robot named is not in the cell (no liveliness token, no queryable).

    ``known`` lists the robots that are alive in the cell (may be empty). A
    robot whose service restarts looks the same for a moment, so it is a
    kind of :class:`NoReplyError` (what a retrying caller retries).
    """

    def __init__(self, message: str, robot: str, known: list[str]) -> None:
        super().__init__(message)
        self.robot = robot
        self.known = known


class RoleRefusedError(ServiceError):
    """The identity's role (from the PKI's ``roles.json``) does not allow this request."""


@dataclass(frozen=True)
class ConnectOptions:
    """How to reach a cell over Zenoh.

    ``endpoints``: Zenoh locators to connect to (e.g. ``tcp/127.0.0.1:7447``);
    ``mode``: ``client`` (through the peer at the endpoint) or ``peer``;
    ``timeout_s``: how long a query waits for replies, seconds (> 0);
    ``pki``/``identity``: the cell's PKI folder and the identity to act as
    (mutual TLS and access control; every endpoint must then be ``tls/``);
    ``requester``: the name this tool gives in request keys when it has no
    ``identity`` (default ``ops-<pid>``; 1-64 of ``A-Za-z0-9_.-``).
    Raises ConfigError on an empty endpoint list, a bad mode, timeout or name.
    """

    endpoints: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    mode: ZenohMode = "client"
    timeout_s: float = 5.0
    listen: tuple[str, ...] = field(default=())
    pki: Path | None = None
    identity: str | None = None
    requester: str | None = None

    def __post_init__(self) -> None:
        if not self.endpoints and not self.listen:
            raise ConfigError("connect: endpoints must not be empty")
        for ep in (*self.endpoints, *self.listen):
            if "/" not in ep or not ep.split("/", 1)[1]:
                raise ConfigError(
                    f"connect: endpoint {ep!r} is not a Zenoh locator like tcp/HOST:PORT"
                )
        if self.mode not in ("client", "peer"):
            raise ConfigError(f"connect: mode must be 'client' or 'peer', got {self.mode!r}")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ConfigError(
                f"connect: timeout_s must be a positive number, got {self.timeout_s!r}"
            )
        if (self.pki is None) != (self.identity is None):
            raise ConfigError(
                "connect: --pki and --as go together (the PKI folder and who you are in it)"
            )
        for what, name in (("--as", self.identity), ("requester", self.requester)):
            if name is not None and not re.fullmatch(msg.NAME_PATTERN, name):
                raise ConfigError(f"{what} {name!r}: must be 1-64 characters of A-Za-z0-9_.-")
        check_endpoints((*self.endpoints, *self.listen), self.pki is not None, "connect")

    @property
    def who(self) -> str:
        """The name in request keys: ``identity``, else ``requester``, else ``ops-<pid>``."""
        return self.identity or self.requester or f"ops-{os.getpid()}"

    def zenoh_config(self) -> zenoh.Config:
        """The Zenoh configuration (:func:`spp_service.wire.zenoh_config.session_config`):
        mode, explicit endpoints, multicast scouting off, a listener that fails
        loudly when its port is taken, and TLS with access control given a PKI.
        ConfigError for an incomplete PKI or a value Zenoh refuses."""
        secure: dict[str, object] = {}
        if self.pki is not None and self.identity is not None:
            # a client's one link is to a cell node that enforces the access
            # control; a peer talks to robots directly and checks them itself
            cell = Pki.open(self.pki).cell
            acl = self.mode == "peer"
            secure = ZenohSecurity(self.pki, self.identity, cell, access_control=acl).settings()
        return zenoh_config.session_config(
            self.mode,
            listen=self.listen,
            connect=self.endpoints,
            exit_on_failure=bool(self.listen),
            extra=secure,
        )


def _open_hint(options: ConnectOptions) -> str:
    """What to try when a session cannot be opened: the usual causes, by the flags given."""
    if options.pki is None:
        return (
            "; is a cell listening there? A secured cell (spp cell's default) needs "
            "--pki DIR --as NAME (its ready line names them); --insecure cells listen on tcp/"
        )
    return (
        f"; is a cell listening there, and was --pki {options.pki} made for it "
        f"(the cell's own CA, --as {options.identity} issued by it and not expired)?"
    )


def open_session(options: ConnectOptions) -> zenoh.Session:
    """Open a Zenoh session; ServiceError naming the endpoints and what to try when that fails."""
    conf = options.zenoh_config()  # ConfigError for an incomplete PKI
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(options.endpoints or options.listen)
        raise ServiceError(
            f"cannot open a Zenoh {options.mode} session to {where}: "
            f"{clean_zenoh_error(exc)}{_open_hint(options)}"
        ) from exc


def _payload_text(payload: zenoh.ZBytes | None) -> str:
    if payload is None:
        return ""
    try:
        return payload.to_string()
    except Exception:  # not UTF-8: show it as bytes, never hide that it came
        return repr(payload.to_bytes())


def _robot_or_key(key: str) -> str:
    """The robot id in ``spp/<cell>/robots/<robot>/<leaf>[/<identity>]``, else the key."""
    parts = str(key).split("/")
    if (
        len(parts) in (5, 6)
        and parts[0] == "spp"
        and parts[2] == "robots"
        and re.fullmatch(msg.NAME_PATTERN, parts[3])
    ):
        return parts[3]
    return str(key)


def _short(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class RobotStatus:
    """One robot's status reply, with the extras the model does not keep.

    ``tables`` are the tables the robot serves when the service says so
    (an extra field of the reply), else ``None``.
    """

    robot: str
    reply: msg.StatusReply
    tables: tuple[str, ...] | None
    raw: dict[str, Any]

    @property
    def queue_total(self) -> int:
        """Unfinished jobs on the robot: ``queue_total`` of a bounded reply, else the list's."""
        total = self.raw.get("queue_total")
        if isinstance(total, int) and not isinstance(total, bool) and total >= 0:
            return max(total, len(self.reply.queue))
        return len(self.reply.queue)

    @property
    def queue_truncated(self) -> bool:
        """Whether the reply lists only the first jobs of a longer queue."""
        return self.raw.get("queue_truncated") is True or self.queue_total > len(self.reply.queue)

    @property
    def estop_by(self) -> str | None:
        """Who engaged the e-stop, when the service says (an extra of the reply)."""
        by = self.raw.get("estop_by")
        return by if isinstance(by, str) else None

    @property
    def idle(self) -> bool:
        """True when the robot is idle with nothing active or queued."""
        state = self.reply.state
        return (
            state is not None
            and state.mode == msg.Mode.IDLE
            and self.reply.active is None
            and self.queue_total == 0
        )


@dataclass(frozen=True)
class StatusReport:
    """The status of a cell's robots: ``robots`` the good replies, ``broken`` the rest.

    ``broken`` maps a robot id (``?`` for an error reply that named no robot)
    to why its status could not be read: refused as oversized or malformed,
    an error reply, or no reply within the timeout.
    """

    robots: dict[str, RobotStatus]
    broken: dict[str, str]


class Subscription:
    """A subscriber to undeclare; idempotent :meth:`close`, usable as a context manager."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare

    def close(self) -> None:
        if self._undeclare is not None:
            undeclare, self._undeclare = self._undeclare, None
            undeclare()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def request_key(cell: str, robot: str, verb: Verb, identity: str) -> str:
    """``spp/<cell>/robots/<robot>/<verb>/<identity>``; ValueError for a name that cannot be one.

    The wire package's helper when it has one, else the same f-string.
    """
    helper = getattr(msg, "request_key", None)
    if helper is not None:
        return str(helper(cell, robot, verb, identity))
    if not re.fullmatch(msg.NAME_PATTERN, identity):
        raise ValueError(f"identity {identity!r} is not 1-64 characters of A-Za-z0-9_.-")
    return f"{_bare_key(cell, robot, verb)}/{identity}"


def _bare_key(cell: str, robot: str, verb: Verb) -> str:
    keys = {
        "jobs": msg.jobs_key,
        "status": msg.status_key,
        "cancel": msg.cancel_key,
        "reset": msg.reset_key,
    }
    return keys[verb](cell, robot)


def _is_timeout(err: zenoh.ReplyError) -> bool:
    """Zenoh's own error reply for a query a queryable did not answer in time."""
    return str(err.encoding) != msg.ENCODING and _payload_text(err.payload).strip() == "Timeout"


class OperatorClient:
    """An operator's connection to one cell; use as a context manager.

    ``cell`` is the cell name in the key expressions (``spp/<cell>/...``);
    ConfigError if it cannot be a key chunk. ``session`` may be an already
    open session to share (it is then not closed here). Requests carry
    :attr:`who` (``options.who``) in their keys and as their attachment.
    """

    def __init__(
        self,
        cell: str,
        options: ConnectOptions | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        try:
            msg.cell_prefix(cell)
        except ValueError as exc:
            raise ConfigError(f"--cell: {exc}") from exc
        self.cell = cell
        self.options = options or ConnectOptions()
        self.who = self.options.who
        self.role: Role | None = None
        if self.options.pki is not None and self.options.identity is not None:
            self.role = Pki.open(self.options.pki).identity(self.options.identity).role
        self._owns = session is None
        self._session = session if session is not None else open_session(self.options)
        self._opened_at = time.monotonic()
        self._closed = False
        self._bare_verbs: set[str] = set()  # verbs whose suffixed key nobody declared

    @property
    def session(self) -> zenoh.Session:
        return self._session

    @property
    def is_observer(self) -> bool:
        """Whether the identity is an observer in the PKI's ``roles.json``."""
        return self.role is Role.OBSERVER

    def close(self) -> None:
        """Close the session if this client opened it (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._owns:
            self._session.close()  # type: ignore[no-untyped-call]  # untyped in zenoh's stub

    def __enter__(self) -> OperatorClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- queries ---------------------------------------------------------------

    def _query(
        self,
        selector: str,
        payload: bytes | None,
        target: zenoh.QueryTarget,
        timeout_s: float,
    ) -> list[zenoh.Reply]:
        kwargs: dict[str, Any] = {
            "target": target,
            "consolidation": zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
            "timeout": timeout_s,
            "attachment": self.who.encode(),
        }
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = zenoh.Encoding(msg.ENCODING)
        try:
            return list(self._session.get(selector, **kwargs))
        except zenoh.ZError as exc:
            raise ServiceError(f"query {selector} failed: {clean_zenoh_error(exc)}") from exc

    def check_may(self, verb: Verb) -> None:
        """RoleRefusedError when the identity's role (``roles.json``) may not send ``verb``.

        For tools that say so at once; the client itself sends what it is told
        (the cell's access control is the authority and drops what it must).
        """
        if verb in _OPERATOR_VERBS and self.is_observer:
            what = {"jobs": "dispatch jobs", "cancel": "cancel jobs", "reset": "reset faults"}
            raise RoleRefusedError(
                f"identity {self.who!r} is an observer of the cell (roles.json of "
                f"{self.options.pki}): it may not {what[verb]}, only ask for status; "
                "use an operator's --as"
            )

    def _ask(self, robot: str, verb: Verb, payload: bytes | None, timeout_s: float) -> zenoh.Reply:
        """One robot's reply to a request on its identity-bound key (bare-key fallback).

        Raises ConfigError for a name that cannot be in a key,
        UnknownRobotError when the robot is not in the cell, NoReplyError when
        it does not answer in time.
        """
        try:
            suffixed = request_key(self.cell, robot, verb, self.who)
            bare = _bare_key(self.cell, robot, verb)
        except ValueError as exc:
            raise ConfigError(f"{verb}: {exc}") from exc
        deadline = time.monotonic() + timeout_s
        target = zenoh.QueryTarget.BEST_MATCHING
        while True:
            remaining = max(deadline - time.monotonic(), 0.05)
            replies: list[zenoh.Reply] = []
            if verb not in self._bare_verbs:
                replies = self._query(suffixed, payload, target, remaining)
            if not replies:  # no queryable on the suffixed key: a service of the first contract
                replies = self._query(bare, payload, target, max(deadline - time.monotonic(), 0.05))
                if replies and verb not in self._bare_verbs:
                    self._bare_verbs.add(verb)
                    _log.info("bare request key answered", verb=verb, key=bare)
            if replies:
                return replies[0]
            # Nothing matched: an unknown robot, or a session whose routes are not
            # known yet (a peer just opened). Decide on liveliness.
            alive = self._alive_or_none()
            young = time.monotonic() - self._opened_at < 1.0
            if alive is not None and robot not in alive and not young:
                raise self._unknown(robot, alive)
            if time.monotonic() >= deadline:
                raise NoReplyError(
                    f"robot {robot!r} of cell {self.cell!r} did not answer on {suffixed} "
                    f"within {timeout_s:g} s"
                    + ("" if alive is None or robot not in alive else " (it is alive)")
                )
            time.sleep(0.1)  # routes of a just-opened session: look again shortly

    def _alive_or_none(self, timeout_s: float = 1.0) -> list[str] | None:
        try:
            return self.robots_alive(timeout_s)
        except ServiceError:
            return None

    def robots_alive_settled(self, timeout_s: float = 1.5) -> list[str] | None:
        """The robots alive; in a session opened less than 2 s ago, asked until two looks
        0.2 s apart agree (a new peer session learns the other peers' tokens by gossip).
        None when liveliness fails."""
        deadline = time.monotonic() + timeout_s
        previous = self._alive_or_none(min(timeout_s, 1.0))
        if time.monotonic() - self._opened_at > 2.0:
            return previous  # an older session has learned its peers' tokens
        while time.monotonic() < deadline:
            time.sleep(0.2)  # gossip's pace: no event says that it is complete
            now = self._alive_or_none(min(timeout_s, 1.0))
            if now == previous:
                break
            previous = now
        return previous

    def cells_seen(self, timeout_s: float = 1.0) -> list[str]:
        """Cell names with a robot alive, as far as this session sees (may be empty)."""
        try:
            replies = list(
                self._session.liveliness().get("spp/*/robots/*/alive", timeout=timeout_s)
            )
        except zenoh.ZError:
            return []
        cells = set()
        for r in replies:
            if r.ok is not None:
                parts = str(r.ok.key_expr).split("/")
                if len(parts) == 5:
                    cells.add(parts[1])
        return sorted(cells)

    def _where(self) -> str:
        return ", ".join(self.options.endpoints or self.options.listen)

    def _unknown(self, robot: str, alive: list[str]) -> UnknownRobotError:
        if alive:
            return UnknownRobotError(
                f"robot {robot!r} is not in cell {self.cell!r}: robots alive there are "
                f"{', '.join(alive)}",
                robot,
                alive,
            )
        return UnknownRobotError(self.no_cell_text(), robot, [])

    def no_cell_text(self) -> str:
        cells = [c for c in self.cells_seen() if c != self.cell]
        seen = (
            f"cells seen there: {', '.join(cells)} (--cell)"
            if cells
            else "no cell is seen there (check --connect, and --pki/--as for a secured cell)"
        )
        return f"no robot of cell {self.cell!r} is alive at {self._where()}; {seen}"

    def _reply_payload(self, robot: str, reply: zenoh.Reply, timeout_s: float) -> bytes:
        """The data reply's payload; the error reply raised (Zenoh's Timeout as no reply)."""
        if reply.err is not None:
            if _is_timeout(reply.err):
                raise NoReplyError(
                    f"robot {robot!r} of cell {self.cell!r} did not answer within {timeout_s:g} s"
                )
            self._raise_err(robot, reply.err)
        assert reply.ok is not None
        return reply.ok.payload.to_bytes()

    def _decode_ok(self, robot: str, model: type[_M], payload: bytes, key: str) -> _M:
        try:
            return msg.decode(model, payload)
        except msg.MessageError as exc:
            raise ServiceError(
                f"{robot} sent a {model.__name__} that was refused ({exc.code}) on {key}: "
                f"{_short(exc.detail)}"
            ) from exc

    @staticmethod
    def _raise_err(robot: str, err: zenoh.ReplyError) -> None:
        text = _payload_text(err.payload)
        try:
            body = msg.decode(msg.ErrorReply, text)
        except msg.MessageError:
            raise ServiceReplyError(robot, "unparsed", _short(text), text) from None
        raise ServiceReplyError(robot, body.error, _short(body.detail, 500), text)

    def _request(
        self, robot: str, verb: Verb, request: BaseModel, model: type[_M], timeout_s: float | None
    ) -> _M:
        timeout = timeout_s or self.options.timeout_s
        reply = self._ask(robot, verb, msg.encode(request), timeout)
        payload = self._reply_payload(robot, reply, timeout)
        key = str(reply.ok.key_expr) if reply.ok is not None else verb
        return self._decode_ok(robot, model, payload, key)

    def dispatch(
        self,
        robot: str,
        pick: str,
        place: str,
        job_id: str | None = None,
        timeout_s: float | None = None,
    ) -> msg.JobAccepted:
        """Send a pick-and-place job to ``robot``; returns the service's acceptance.

        Raises ConfigError for a request that cannot be sent (bad names),
        ServiceReplyError for the service's error reply (code and detail as
        sent), UnknownRobotError for a robot not in the cell, NoReplyError
        when it does not answer within the timeout. Re-sending the same job
        id with the same content is a safe retry.
        """
        try:
            request = msg.JobRequest(job_id=job_id, pick=pick, place=place)
        except ValueError as exc:
            raise ConfigError(f"dispatch: {exc}") from exc
        return self._request(robot, "jobs", request, msg.JobAccepted, timeout_s)

    def cancel(self, robot: str, job_id: str, timeout_s: float | None = None) -> msg.CancelDone:
        """Cancel ``job_id`` on ``robot`` (errors as :meth:`dispatch`)."""
        try:
            request = msg.CancelRequest(job_id=job_id)
        except ValueError as exc:
            raise ConfigError(f"cancel: {exc}") from exc
        return self._request(robot, "cancel", request, msg.CancelDone, timeout_s)

    def reset(
        self, robot: str, reason: str, home: bool = False, timeout_s: float | None = None
    ) -> msg.ResetDone:
        """Clear ``robot``'s latched fault, homing with ``home`` (errors as :meth:`dispatch`)."""
        try:
            request = msg.ResetRequest(reason=reason, home=home)
        except ValueError as exc:
            raise ConfigError(f"reset: {exc}") from exc
        return self._request(robot, "reset", request, msg.ResetDone, timeout_s)

    def robots_alive(self, timeout_s: float | None = None) -> list[str]:
        """Robot ids whose liveliness token is present, sorted."""
        try:
            replies = list(
                self._session.liveliness().get(
                    msg.all_alive_key(self.cell), timeout=timeout_s or self.options.timeout_s
                )
            )
        except zenoh.ZError as exc:
            raise ServiceError(f"liveliness query failed: {clean_zenoh_error(exc)}") from exc
        robots = {_robot_or_key(str(r.ok.key_expr)) for r in replies if r.ok is not None}
        return sorted(robots)

    def _read_status(self, reply: zenoh.Reply) -> tuple[str, RobotStatus | ServiceError]:
        """One reply of a status query: the robot (``?`` if unnamed) and its status or error."""
        if reply.err is not None:
            if _is_timeout(reply.err):
                return "?", NoReplyError("a status queryable did not answer in time")
            try:
                self._raise_err("?", reply.err)
            except ServiceReplyError as exc:
                return "?", exc
        assert reply.ok is not None
        key = str(reply.ok.key_expr)
        rid = _robot_or_key(key)
        if rid == key:  # a reply on a key that names no robot: nobody's status
            return "?", ServiceError(f"a status reply on {_short(key, 100)}, which names no robot")
        try:
            payload = reply.ok.payload.to_bytes()
            status = self._decode_ok(rid, msg.StatusReply, payload, key)
            raw = msg.parse_json(payload)
        except ServiceError as exc:
            return rid, exc
        tables_raw = raw.get("tables")
        tables = (
            tuple(str(t) for t in tables_raw)
            if isinstance(tables_raw, list) and all(isinstance(t, str) for t in tables_raw)
            else None
        )
        return rid, RobotStatus(robot=rid, reply=status, tables=tables, raw=raw)

    def _status_of(self, robot: str, timeout_s: float) -> RobotStatus:
        reply = self._ask(robot, "status", None, timeout_s)
        rid, result = self._read_status(reply)
        if isinstance(result, ServiceReplyError):
            raise ServiceReplyError(robot, result.code, result.detail, result.payload)
        if isinstance(result, NoReplyError):
            raise NoReplyError(
                f"robot {robot!r} of cell {self.cell!r} did not answer within {timeout_s:g} s"
            )
        if isinstance(result, ServiceError):
            raise result
        if rid != robot:
            raise ServiceError(f"a reply for {robot!r} came on another robot's key ({rid!r})")
        return result

    def _all_status_query(self, timeout_s: float) -> list[zenoh.Reply]:
        target = zenoh.QueryTarget.ALL
        if "status" not in self._bare_verbs:
            replies = self._query(
                f"{msg.all_status_key(self.cell)}/{self.who}", None, target, timeout_s
            )
            if replies:
                return replies
        replies = self._query(msg.all_status_key(self.cell), None, target, timeout_s)
        if replies:
            self._bare_verbs.add("status")
        return replies

    def status_report(
        self,
        robot: str | None = None,
        timeout_s: float | None = None,
        expect: Iterable[str] = (),
    ) -> StatusReport:
        """The status of one robot or of every robot that answers, and of those that do not.

        With ``robot`` None every status queryable of the cell is asked; the
        query is repeated (within the timeout) until every robot in
        ``expect`` and every robot holding a liveliness token has answered or
        is known broken. A robot whose answer is refused (too large,
        malformed), an error, or missing is asked once on its own, and is then
        in ``broken`` with the reason; the others are reported all the same.
        Raises ConfigError for a robot name that cannot be in a key.
        """
        timeout = timeout_s or self.options.timeout_s
        if robot is not None:
            try:
                return StatusReport({robot: self._status_of(robot, timeout)}, {})
            except ConfigError:
                raise
            except ServiceError as exc:
                return StatusReport({}, {robot: str(exc)})
        wanted = set(expect)
        deadline = time.monotonic() + timeout
        alive = self.robots_alive_settled(min(timeout, 1.5))
        wanted |= set(alive or ())
        found: dict[str, RobotStatus] = {}
        broken: dict[str, str] = {}
        unnamed: list[str] = []
        # A peer-mode session meets the other peers through gossip, some
        # milliseconds after it opened: ask "all" until two rounds agree.
        settle = self.options.mode == "peer"
        previous: set[str] | None = None
        while True:
            remaining = max(deadline - time.monotonic(), 0.05)
            # A short per-round timeout: replies of live robots arrive in
            # milliseconds; waiting the whole timeout for a dead one is useless.
            unnamed = []
            for reply in self._all_status_query(min(remaining, 1.0)):
                rid, result = self._read_status(reply)
                if isinstance(result, RobotStatus):
                    found[rid] = result
                    broken.pop(rid, None)
                elif rid == "?":
                    unnamed.append(str(result))
                else:
                    broken[rid] = str(result)
            missing = wanted - found.keys() - broken.keys()
            seen = found.keys() | broken.keys()
            if seen and (not missing or len(unnamed) >= len(missing)):
                if not settle or previous == set(seen):
                    break
                previous = set(seen)
            if time.monotonic() >= deadline:
                break
            if settle:
                time.sleep(0.2)  # let gossip connect the remaining peers
        for rid in sorted(wanted - found.keys() - broken.keys()):
            # each one on its own: its error reply (or its silence) gets its name
            left = min(max(deadline - time.monotonic(), 0.3), 1.0)
            try:
                found[rid] = self._status_of(rid, left)
            except ConfigError:
                broken[rid] = f"robot id {rid!r} cannot be asked"
            except ServiceError as exc:
                broken[rid] = str(exc)
        if unnamed and not broken:
            broken["?"] = "; ".join(sorted(set(unnamed)))
        for rid, why in sorted(broken.items()):
            _log.warning("status not read", robot=rid, why=why)
        return StatusReport(found, broken)

    def status(
        self,
        robot: str | None = None,
        timeout_s: float | None = None,
        expect: Iterable[str] = (),
    ) -> dict[str, RobotStatus]:
        """The good status replies of one robot or of all (:meth:`status_report`), by robot.

        For one robot its failure is raised (ServiceReplyError, NoReplyError,
        UnknownRobotError, ServiceError for a refused reply). For all robots
        the broken ones are logged and left out; NoReplyError when no robot
        answered at all or one of ``expect`` did not.
        """
        timeout = timeout_s or self.options.timeout_s
        if robot is not None:
            return {robot: self._status_of(robot, timeout)}
        report = self.status_report(None, timeout, expect)
        missing = sorted(set(expect) - report.robots.keys())
        if missing:
            raise NoReplyError(
                f"no status from {missing} of cell {self.cell!r} within {timeout:g} s: "
                + "; ".join(f"{r}: {report.broken.get(r, 'no reply')}" for r in missing)
            )
        if not report.robots:
            if report.broken:
                raise ServiceError(
                    "no robot's status could be read: "
                    + "; ".join(f"{r}: {w}" for r, w in sorted(report.broken.items()))
                )
            raise NoReplyError(self.no_cell_text())
        return report.robots

    # --- puts ------------------------------------------------------------------

    def estop(self, engage: bool, reason: str | None = None) -> None:
        """Put the cell e-stop: ``engage`` True latches every robot in ``estopped``.

        Put on the bare ``estop`` (services of the first contract hear only
        that) and on ``estop/<who>`` (the identity-bound key), each with
        ``"by": who``; a failure of one put never skips the other. A put is fire-and-forget:
        use :meth:`wait_states` to confirm. ServiceError when both puts failed.
        """
        body: dict[str, Any] = {"engage": engage, "by": self.who}
        if reason:
            body["reason"] = reason[:MAX_REASON]
        payload = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
        errors = []
        bare = msg.estop_key(self.cell)
        # The bare key first, the named one last: a service that hears both keeps
        # the last engage's source, and that is this identity.
        for key in (bare, f"{bare}/{self.who}"):
            try:
                self._session.put(
                    key,
                    payload,
                    encoding=zenoh.Encoding(msg.ENCODING),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.REAL_TIME,
                )
            except zenoh.ZError as exc:
                errors.append(f"{key}: {clean_zenoh_error(exc)}")
        if len(errors) == 2:
            raise ServiceError(f"e-stop put failed: {'; '.join(errors)}")

    # --- subscriptions ----------------------------------------------------------

    def _subscribe(
        self,
        key: str,
        model: type[_M],
        callback: Callable[[_M, float], None],
    ) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            received = time.time()
            try:
                message = msg.decode(model, sample.payload.to_bytes())
            except msg.MessageError as exc:
                _log.warning(
                    "malformed message",
                    key=str(sample.key_expr),
                    code=str(exc.code),
                    detail=exc.detail,
                )
                return
            # A robot speaks for itself only: a state or event naming another
            # robot than its key's is a forgery (or a bug), never shown.
            claimed = getattr(message, "robot", None)
            if claimed is not None and claimed != _robot_or_key(str(sample.key_expr)):
                _log.warning("message on another robot's key", key=str(sample.key_expr))
                return
            callback(message, received)

        try:
            sub = self._session.declare_subscriber(key, on_sample)
        except zenoh.ZError as exc:
            raise ServiceError(f"cannot subscribe to {key}: {exc}") from exc
        return Subscription(sub.undeclare)

    def subscribe_states(self, callback: Callable[[msg.RobotState, float], None]) -> Subscription:
        """Call ``callback(state, received_unix_s)`` for every robot state (on Zenoh's thread).

        Malformed states are logged and dropped.
        """
        return self._subscribe(msg.all_states_key(self.cell), msg.RobotState, callback)

    def subscribe_events(self, callback: Callable[[msg.JobEvent, float], None]) -> Subscription:
        """Call ``callback(event, received_unix_s)`` for every job event (on Zenoh's thread)."""
        return self._subscribe(msg.all_events_key(self.cell), msg.JobEvent, callback)

    def subscribe_alive(self, callback: Callable[[str, bool], None]) -> Subscription:
        """Call ``callback(robot, alive)`` when a robot's liveliness token appears or goes.

        Tokens present at declaration are reported too (``alive`` True).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            callback(_robot_or_key(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)

        try:
            sub = self._session.liveliness().declare_subscriber(
                msg.all_alive_key(self.cell), on_sample, history=True
            )
        except zenoh.ZError as exc:
            raise ServiceError(f"cannot subscribe to liveliness: {exc}") from exc
        return Subscription(sub.undeclare)

    # --- waiting ------------------------------------------------------------------

    def wait_states(
        self,
        robots: Iterable[str],
        accept: Callable[[msg.RobotState], bool],
        timeout_s: float,
        on_idle: Callable[[], None] | None = None,
    ) -> tuple[dict[str, msg.RobotState], list[str]]:
        """Wait until the latest state of every robot in ``robots`` satisfies ``accept``.

        ``on_idle`` (if given) is called about every 0.5 s while waiting (e.g. to
        repeat an idempotent put). Returns the latest states seen and the robots
        that never satisfied ``accept`` within ``timeout_s`` (empty on success).
        """
        wanted = set(robots)
        inbox: queue.SimpleQueue[msg.RobotState] = queue.SimpleQueue()
        latest: dict[str, msg.RobotState] = {}
        ok: set[str] = set()
        deadline = time.monotonic() + timeout_s
        next_idle = time.monotonic() + 0.5
        with self.subscribe_states(lambda state, _t: inbox.put(state)):
            while ok != wanted:
                now = time.monotonic()
                if now >= deadline:
                    break
                try:
                    state = inbox.get(timeout=max(min(deadline, next_idle) - now, 0.0))
                except queue.Empty:
                    if on_idle is not None and time.monotonic() >= next_idle:
                        on_idle()
                    next_idle = time.monotonic() + 0.5
                    continue
                if state.robot not in wanted:
                    continue
                latest[state.robot] = state
                if accept(state):
                    ok.add(state.robot)
                else:
                    ok.discard(state.robot)
        return latest, sorted(wanted - ok)

    def wait_job(
        self,
        job_id: str,
        timeout_s: float | None,
        events: queue.SimpleQueue[msg.JobEvent],
        robot: str | None = None,
    ) -> msg.JobEvent | None:
        """Wait for the ``done`` or ``failed`` event of ``job_id`` from ``events``.

        ``events`` is fed by a subscription opened *before* the job was sent
        (so that a fast job's events are not missed). Returns the final event,
        or None after ``timeout_s`` (None = wait forever). With ``robot``, only
        that robot's events count (another robot cannot finish its job).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            try:
                event = events.get(timeout=remaining)
            except queue.Empty:
                return None
            if robot is not None and event.robot != robot:
                continue
            if event.job_id == job_id and event.event in (msg.EventKind.DONE, msg.EventKind.FAILED):
                return event

    def robots_by_state(self, window_s: float) -> list[str]:
        """Robots whose state arrives within ``window_s`` (for a cell whose tokens are not seen)."""
        inbox: queue.SimpleQueue[str] = queue.SimpleQueue()
        seen: set[str] = set()
        deadline = time.monotonic() + window_s
        with self.subscribe_states(lambda state, _t: inbox.put(state.robot)):
            while (left := deadline - time.monotonic()) > 0:
                try:
                    seen.add(inbox.get(timeout=left))
                except queue.Empty:
                    break
        return sorted(seen)

    def stop(self, engage: bool, reason: str | None, timeout_s: float) -> EStopResult:
        """Engage (or release) the e-stop, then wait for the robots to say so.

        The put goes out before anything is asked (:meth:`estop`); only then
        are the robots listed (liveliness, else the states of the next second)
        and their states awaited, the put repeated every 0.5 s meanwhile (it
        is idempotent; the first one may race a new session's routes). No
        status query is made: a robot whose status is broken delays nothing.
        """
        self.estop(engage, reason)
        robots = self.robots_alive_settled() or self.robots_by_state(1.0)
        if engage:
            accept: Callable[[msg.RobotState], bool] = lambda s: s.mode == msg.Mode.ESTOPPED  # noqa: E731
        else:
            accept = lambda s: s.mode != msg.Mode.ESTOPPED  # noqa: E731
        latest, missing = self.wait_states(
            robots, accept, timeout_s, on_idle=lambda: self.estop(engage, reason)
        )
        holding = [r for r in robots if r in latest and latest[r].mode == msg.Mode.HOLDING]
        if not engage and holding:
            # Released, and finishing the stop's abort: the mode a few ticks on is the
            # one to report (confirmation needed only "not estopped").
            later, _ = self.wait_states(
                holding, lambda s: s.mode != msg.Mode.HOLDING, min(timeout_s, 1.0)
            )
            latest.update(later)
        modes = {r: (latest[r].mode.value if r in latest else None) for r in robots}
        return EStopResult(
            engage=engage,
            modes=modes,
            confirmed=[r for r in robots if r not in missing],
            missing=missing,
        )


@dataclass(frozen=True)
class EStopResult:
    """What :meth:`OperatorClient.stop` saw: each robot's last mode (None: no state seen),
    the robots that confirmed and those that did not within the timeout."""

    engage: bool
    modes: dict[str, str | None]
    confirmed: list[str]
    missing: list[str]
