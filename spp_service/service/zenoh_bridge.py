"""The robot's Zenoh side: one session, its publishers, subscribers, queryables, token.

Zenoh (zenoh-python 1.x) calls back on its own threads. The callbacks here do
nothing but hand the raw data to the asyncio loop with
``loop.call_soon_threadsafe``; decoding, validation and the decisions happen on
the loop. Peer states go through a bounded mailbox
(:class:`~spp_service.service.mailbox.LatestMailbox`) that keeps the latest
sample per robot and schedules one drain at a time, so a slow tick never
works through a backlog, whatever the peers' rate.

A flood of requests never reaches the loop, and no reply ever blocks it:

- *admission* (:class:`Admission`): a ``jobs`` or ``status`` request beyond
  its identity's token bucket (the intake's own rate,
  :data:`~spp_service.service.intake.RATE_PER_S` a second, burst
  :data:`~spp_service.service.intake.RATE_BURST`, per verb and identity) is
  answered ``busy`` on the Zenoh thread that delivered it, without waking
  the loop (:attr:`ZenohBridge.refused_busy` counts them). The loop's intake
  applies the same limit again, so what passes is unchanged;
- *replies* (:class:`Replier`): a reply is sent on the bridge's reply thread,
  never on the loop. A reply takes the query's QoS (Zenoh 1.x: congestion
  control BLOCK for a ``get``), so a reply to a querier whose link is
  congested (a flooder that does not read its replies) waits, up to Zenoh's
  block timeout, before the link is closed; on the loop that wait would delay
  the e-stop and the tick by as much. A refusal made at admission is sent on
  the delivering thread itself: it slows down that querier's own link only.

What the bridge declares (keys in :mod:`spp_service.wire.messages`):

- publisher ``robots/<me>/state``: express, priority REAL_TIME, congestion DROP
  (a late state is worthless, the next one is 0.2 s away);
- publisher ``robots/<me>/events``: reliable, priority INTERACTIVE_HIGH,
  congestion DROP: a put runs on the event loop and must never block the tick
  (BLOCK would stall it while a link is congested); the journal and the
  ``status`` reply hold the truth if an event is lost;
- liveliness token ``robots/<me>/alive`` (declared after the queryables, so a
  peer that sees it can send jobs);
- one subscriber ``robots/<peer>/state`` per peer of ``peers`` (the robot's
  neighbours, :func:`spp_service.planner.neighbours.neighbours`: the peers
  whose reach envelope comes within h of its own; the others can never
  decide a step, so Zenoh does not deliver their states at all), or, when
  ``peers`` is None, one subscriber ``robots/*/state`` (own state filtered
  out); either into a mailbox that keeps the latest sample per robot
  (:mod:`.mailbox`). Every sample on a peer's key reaches the peer table, a
  second source on it included (its contradictions, :mod:`.peers`).
  Liveliness subscriber ``robots/*/alive`` with history (every robot's
  token: a peer that is no neighbour is alive without states, which the
  tick never waits for), subscribers ``estop``, ``estop/*`` (an operator's
  put naming itself) and ``robots/*/estop`` (the robots' fail-safe engage
  key: only an engage counts there);
- publisher ``robots/<me>/estop`` for this robot's own fail-safe engage;
- queryables ``robots/<me>/<verb>`` and ``robots/<me>/<verb>/*`` for the verbs
  ``jobs``, ``status``, ``reset`` and ``cancel``: the identity of a request is
  the key's last chunk (``anonymous`` on the bare key), which the cell's
  access control binds to the querier's certificate (who may use reset and
  cancel is the access control's too: only operators).

Every put and reply carries the encoding ``application/json``.

With ``zenoh.pki_dir`` set the session runs mutual TLS and the cell's access
control (:mod:`spp_service.security.zenoh_security`); without it the links
are plain and unauthenticated, which is logged as a warning at every start.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import structlog
import zenoh

from spp_service.errors import ConfigError, ServiceError
from spp_service.security.zenoh_security import (
    ZenohSecurity,
    all_robot_estops_key,
    robot_estop_key,
)
from spp_service.service.config import ZenohConfig
from spp_service.service.intake import RATE_BURST, RATE_PER_S, RateLimit
from spp_service.service.mailbox import LatestMailbox
from spp_service.wire import messages
from spp_service.wire import zenoh_config as zconfig

log = structlog.get_logger(__name__)


def zenoh_config(config: ZenohConfig, cell: str, robot: str) -> zenoh.Config:
    """The zenoh.Config of robot ``robot``'s service (mode, endpoints, scouting, TLS + ACL).

    Raises ServiceError if Zenoh refuses a value or the PKI is incomplete.
    """
    secure: dict[str, Any] = {}
    if config.pki_dir is None:
        log.warning("zenoh.insecure", detail="no pki_dir: links are plain and unauthenticated")
    else:
        try:
            # A client-mode service (behind a router) has one link, to a node that
            # filters for it already (docs/design.md §8).
            peer = config.mode == "peer"
            secure = ZenohSecurity(
                Path(config.pki_dir), config.identity or robot, cell, access_control=peer
            ).settings()
        except ConfigError as exc:
            raise ServiceError(f"zenoh security: {exc}") from exc
    try:
        return zconfig.session_config(
            config.mode,
            listen=config.listen,
            connect=config.connect,
            multicast_scouting=bool(config.multicast_scouting),
            extra=secure,
        )
    except ConfigError as exc:
        raise ServiceError(f"zenoh config rejected: {exc}") from exc


class Request:
    """A query handed to the loop: payload bytes plus a way to answer it once.

    Replies carry ``application/json``; the query is finalized (dropped) after
    the first answer so the querier's ``get`` completes. Further answers are
    ignored. With ``sender`` the send itself runs where ``sender`` puts it
    (the bridge's :class:`Replier`): :attr:`answered` is True at once.
    """

    def __init__(
        self,
        query: zenoh.Query,
        reply_key: str,
        bound: bool = False,
        sender: Callable[[Callable[[], None]], None] | None = None,
    ) -> None:
        self._query: zenoh.Query | None = query
        self.sender = sender  #: where the send runs (None: on the caller's thread)
        payload = query.payload
        self.payload: bytes = payload.to_bytes() if payload is not None else b""
        self.identity = messages.ANONYMOUS
        self.reply_key = reply_key
        if bound:  # robots/<me>/<verb>/* : the identity is the key's last chunk
            self.identity = _identity_chunk(str(query.key_expr))
            # always a concrete key of ours: a query may be robots/*/status/X
            self.reply_key = f"{reply_key}/{self.identity}"

    @property
    def answered(self) -> bool:
        return self._query is None

    def _finish(self, send: Callable[[zenoh.Query], None]) -> None:
        query, self._query = self._query, None
        if query is None:
            return

        def finish() -> None:
            try:
                send(query)
            except zenoh.ZError as exc:  # the querier went away or the session closed
                log.error("zenoh.reply_failed", key=self.reply_key, error=str(exc))
            finally:
                query.drop()  # type: ignore[no-untyped-call]

        if self.sender is None:
            finish()
        else:
            self.sender(finish)

    def reply(self, payload: bytes) -> None:
        """Answer with a data reply (``application/json``)."""
        self._finish(lambda q: q.reply(self.reply_key, payload, encoding=messages.ENCODING))

    def reply_err(self, payload: bytes) -> None:
        """Answer with a Zenoh error reply (``application/json``)."""
        self._finish(lambda q: q.reply_err(payload, encoding=messages.ENCODING))


class Replier:
    """Sends replies on a thread of its own (``spp-replies``), in the order given.

    :meth:`send` never blocks. :meth:`close` lets the thread finish what was
    given (at most ``timeout_s``), then refuses more: a send after it runs at
    once on the caller's thread (the session is closing; Zenoh refuses fast).
    """

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="spp-replies", daemon=True)
        self._thread.start()

    def send(self, fn: Callable[[], None]) -> None:
        if self._closed:
            fn()
        else:
            self._queue.put(fn)

    def _run(self) -> None:
        while (fn := self._queue.get()) is not None:
            try:
                fn()
            except Exception:  # a reply that failed must not end the thread
                log.exception("zenoh.reply_thread_error")

    def close(self, timeout_s: float = 2.0) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout_s)


class Admission:
    """Token buckets per verb and identity, checked on Zenoh's threads (thread-safe).

    :meth:`admit` returns None when a request of ``identity`` on ``verb`` may go
    on to the loop, else the seconds until that identity has a token again.
    Verbs not in ``verbs`` are always admitted. ``clock``: monotonic seconds.
    """

    def __init__(
        self,
        verbs: tuple[str, ...] = ("jobs", "status"),
        rate_per_s: float = RATE_PER_S,
        burst: float = RATE_BURST,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._limits = {v: RateLimit(rate_per_s, burst) for v in verbs}
        self._lock = threading.Lock()
        self._clock = clock

    def admit(self, verb: str, identity: str) -> float | None:
        limit = self._limits.get(verb)
        if limit is None:
            return None
        with self._lock:
            if limit.allow(identity, self._clock()):
                return None
            return limit.retry_after_s(identity)


def _identity_chunk(key: str) -> str:
    """The requester a (possibly wildcard) request key names: its last chunk when that is
    a name, else ``anonymous``."""
    chunk = key.rsplit("/", 1)[-1]
    try:
        return messages.identity_of_request_key(f"spp/c/robots/r/status/{chunk}")
    except ValueError:
        return messages.ANONYMOUS


def _not_offered(request: Request) -> None:
    request.reply_err(
        messages.error_reply(messages.ErrorCode.UNAVAILABLE, "not offered by this robot")
    )


@dataclass(frozen=True)
class BridgeHandlers:
    """Loop-side receivers of what Zenoh delivers; all run on the event loop.

    - ``peer_state(robot, payload, received)``: a peer's state bytes and the
      loop time (s) it arrived.
    - ``liveliness(robot, alive)``: a peer's token appeared or went away.
    - ``estop(payload)``: an e-stop message (used when ``estop_from`` is not given).
    - ``estop_from(identity, payload)``: an e-stop message on ``estop`` (identity
      :data:`~spp_service.wire.messages.BARE_ESTOP_IDENTITY`) or ``estop/<identity>``.
    - ``jobs(request)`` / ``status(request)`` / ``reset(request)`` /
      ``cancel(request)``: a query on this robot's queryables; the handler
      must answer it (reply or reply_err).
    - ``robot_estop(robot, payload)``: a message on a robot's fail-safe key
      ``robots/<robot>/estop`` (this robot's own included); the handler must
      honour an engage only.
    """

    peer_state: Callable[[str, bytes, float], None]
    liveliness: Callable[[str, bool], None]
    estop: Callable[[bytes], None]
    jobs: Callable[[Request], None]
    status: Callable[[Request], None]
    reset: Callable[[Request], None] = _not_offered
    cancel: Callable[[Request], None] = _not_offered
    robot_estop: Callable[[str, bytes], None] | None = None
    estop_from: Callable[[str, bytes], None] | None = None


class ZenohBridge:
    """One Zenoh session of robot ``robot`` in cell ``cell``; an async context manager.

    ``await bridge.open()`` opens the session (in a worker thread: opening can
    take a moment) and declares everything; :meth:`close` undeclares in
    reverse order and closes the session, idempotent and safe after a failed
    open. Raises ServiceError if the session cannot be opened.

    ``peers``: the robots whose states to subscribe to, one subscriber each
    (the robot's neighbours; ``robot`` itself is left out, an empty set
    subscribes to none); None subscribes to every robot's state with one
    wildcard subscriber.
    """

    def __init__(
        self,
        config: ZenohConfig,
        cell: str,
        robot: str,
        handlers: BridgeHandlers,
        *,
        peers: Iterable[str] | None = None,
    ) -> None:
        self._config = config
        self.cell = cell
        self.robot = robot
        self._handlers = handlers
        #: whose states are subscribed to (None: every robot's)
        self.peers: tuple[str, ...] | None = (
            None if peers is None else tuple(sorted(set(peers) - {robot}))
        )
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []  # in declaration order; undeclared in reverse
        self._state_pub: zenoh.Publisher | None = None
        self._events_pub: zenoh.Publisher | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._estop_pub: zenoh.Publisher | None = None
        self._closed = False
        self._mailbox: LatestMailbox | None = None
        self._replier: Replier | None = None
        self.admission = Admission()
        self.dropped_samples = 0  # samples that arrived after close or were malformed keys
        self.refused_busy = 0  #: requests answered busy at admission (never reached the loop)

    # --- life cycle -----------------------------------------------------------------

    async def open(self) -> ZenohBridge:
        if self._session is not None or self._closed:
            raise ServiceError("zenoh bridge opened twice")
        self._loop = asyncio.get_running_loop()
        self._mailbox = LatestMailbox(self._loop, self._handlers.peer_state)
        self._replier = Replier()
        zconf = zenoh_config(self._config, self.cell, self.robot)
        try:
            self._session = await asyncio.to_thread(zenoh.open, zconf)
        except zenoh.ZError as exc:
            raise ServiceError(
                f"cannot open zenoh session (mode={self._config.mode}, "
                f"listen={self._config.listen}, connect={self._config.connect}): {exc}"
            ) from exc
        try:
            self._declare(self._session)
        except BaseException:
            await self.close()
            raise
        log.info(
            "zenoh.open",
            zid=str(self._session.zid()),
            listen=self._config.listen,
            connect=self._config.connect,
            states_of="*" if self.peers is None else list(self.peers),
        )
        return self

    def _declare(self, session: zenoh.Session) -> None:
        cell, me = self.cell, self.robot
        try:
            self._state_pub = session.declare_publisher(
                messages.state_key(cell, me),
                encoding=messages.ENCODING,
                express=True,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._declared.append(self._state_pub)
            self._events_pub = session.declare_publisher(
                messages.events_key(cell, me),
                encoding=messages.ENCODING,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._declared.append(self._events_pub)
            self._estop_pub = session.declare_publisher(
                robot_estop_key(cell, me),
                encoding=messages.ENCODING,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._declared.append(self._estop_pub)
            for key in self.state_keys():
                self._declared.append(session.declare_subscriber(key, self._on_state))
            self._declared.append(
                session.declare_subscriber(messages.estop_key(cell), self._on_estop)
            )
            self._declared.append(
                session.declare_subscriber(all_robot_estops_key(cell), self._on_robot_estop)
            )
            self._declared.append(
                session.declare_subscriber(messages.all_estops_key(cell), self._on_estop)
            )
            for verb, handler in (
                ("jobs", self._handlers.jobs),
                ("status", self._handlers.status),
                ("reset", self._handlers.reset),
                ("cancel", self._handlers.cancel),
            ):
                bare = messages.request_key(cell, me, verb)
                self._declared.append(
                    session.declare_queryable(bare, self._query_handler(bare, verb, handler))
                )
                self._declared.append(
                    session.declare_queryable(
                        messages.request_selector(cell, me, verb),
                        self._query_handler(bare, verb, handler, bound=True),
                    )
                )
            self._declared.append(
                session.liveliness().declare_subscriber(
                    messages.all_alive_key(cell), self._on_alive, history=True
                )
            )
            self._token = session.liveliness().declare_token(messages.alive_key(cell, me))
        except zenoh.ZError as exc:
            raise ServiceError(f"zenoh declaration failed: {exc}") from exc

    def state_keys(self) -> tuple[str, ...]:
        """The key expressions the bridge subscribes to for peer states: each peer's
        ``robots/<peer>/state``, or ``robots/*/state`` when ``peers`` is None."""
        if self.peers is None:
            return (messages.all_states_key(self.cell),)
        return tuple(messages.state_key(self.cell, peer) for peer in self.peers)

    def withdraw_token(self) -> None:
        """Undeclare the liveliness token (peers see this robot gone); idempotent."""
        token, self._token = self._token, None
        if token is None:
            return
        try:
            token.undeclare()  # type: ignore[no-untyped-call]
        except zenoh.ZError as exc:
            log.error("zenoh.token_withdraw_failed", error=str(exc))
        log.info("zenoh.token_withdrawn")

    def _query_handler(
        self, key: str, verb: str, handler: Callable[[Request], None], bound: bool = False
    ) -> Callable[[zenoh.Query], None]:
        return lambda query: self._on_query(query, key, verb, handler, bound)

    async def close(self) -> None:
        """Undeclare everything (token first: peers see us gone), close the session."""
        if self._closed:
            return
        self.withdraw_token()
        self._closed = True
        if self._mailbox is not None:
            self._mailbox.close()
        declared, self._declared = self._declared, []
        self._state_pub = self._events_pub = self._estop_pub = None
        errors: list[str] = []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                errors.append(str(exc))
        replier, self._replier = self._replier, None
        if replier is not None:
            await asyncio.to_thread(replier.close)  # the replies given are sent first
        session, self._session = self._session, None
        if session is not None:
            try:
                await asyncio.to_thread(session.close)
            except zenoh.ZError as exc:
                errors.append(str(exc))
        if errors:
            log.error("zenoh.close_errors", errors=errors)
        log.info("zenoh.closed")

    async def __aenter__(self) -> ZenohBridge:
        return await self.open()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._closed

    @property
    def zid(self) -> str:
        if self._session is None:
            raise ServiceError("zenoh bridge is not open")
        return str(self._session.zid())

    # --- outbound (loop thread) -----------------------------------------------------

    def publish_state(self, payload: bytes) -> None:
        """Put this robot's state (express, REAL_TIME, DROP); no-op once closed."""
        if self._state_pub is not None:
            self._state_pub.put(payload, encoding=messages.ENCODING)

    def publish_event(self, payload: bytes) -> None:
        """Put an event on this robot's events key (reliable); no-op once closed."""
        if self._events_pub is not None:
            self._events_pub.put(payload, encoding=messages.ENCODING)

    def publish_estop(self, payload: bytes) -> None:
        """Put ``payload`` (an engage) on this robot's fail-safe key; no-op once closed."""
        if self._estop_pub is not None:
            self._estop_pub.put(payload, encoding=messages.ENCODING)

    def publish_estop_engage(self, reason: str) -> None:
        """Engage the cell's e-stop from this robot (fail-safe key; a robot cannot release)."""
        if self._estop_pub is not None:
            payload = messages.encode(messages.EStop(engage=True, reason=reason))
            self._estop_pub.put(payload, encoding=messages.ENCODING)

    async def ask_status(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Ask every robot's ``status`` (this one's excluded); (robot, payload) per data reply.

        Runs the query on a worker thread (it blocks until all replies or the
        timeout). Error replies and malformed keys are skipped.
        """
        session = self._session
        if session is None or self._closed:
            return []
        # identity-bound, as every robot's ACL allows (the bare key is denied in a
        # secured cell): robots/*/status/<me>
        selector = f"{messages.all_status_key(self.cell)}/{self.robot}"

        def ask() -> list[tuple[str, bytes]]:
            out: list[tuple[str, bytes]] = []
            for reply in session.get(selector, timeout=timeout_s):
                sample = reply.ok
                if sample is None:
                    continue
                try:
                    robot = messages.robot_of_key(str(sample.key_expr))
                except ValueError:
                    continue
                if robot != self.robot:
                    out.append((robot, sample.payload.to_bytes()))
            return out

        try:
            return await asyncio.to_thread(ask)
        except zenoh.ZError as exc:
            log.error("zenoh.status_query_failed", error=str(exc))
            return []

    # --- inbound (Zenoh threads: hand over, nothing else) ----------------------------

    def _hand_over(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None or self._closed:
            self.dropped_samples += 1
            return
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed while Zenoh still delivered
            self.dropped_samples += 1

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            robot = messages.robot_of_key(str(sample.key_expr))
        except ValueError:
            self.dropped_samples += 1
            return
        if robot == self.robot:
            return
        if self.peers is not None and robot not in self.peers:
            self.dropped_samples += 1  # a key that is no subscribed peer's
            return
        mailbox = self._mailbox
        if mailbox is None or self._closed:
            self.dropped_samples += 1
            return
        mailbox.put(robot, sample.payload.to_bytes())  # latest per robot, one drain at a time

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = messages.robot_of_key(str(sample.key_expr))
        except ValueError:
            self.dropped_samples += 1
            return
        if robot == self.robot:
            return
        self._hand_over(self._handlers.liveliness, robot, sample.kind == zenoh.SampleKind.PUT)

    def _on_estop(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        handler = self._handlers.estop_from
        if handler is None:
            self._hand_over(self._handlers.estop, payload)
            return
        try:
            identity = messages.identity_of_estop_key(str(sample.key_expr))
        except ValueError:
            identity = messages.BARE_ESTOP_IDENTITY  # still an e-stop: it must count
        self._hand_over(handler, identity, payload)

    def _on_robot_estop(self, sample: zenoh.Sample) -> None:
        handler = self._handlers.robot_estop
        try:
            robot = messages.robot_of_key(str(sample.key_expr))
        except ValueError:
            self.dropped_samples += 1
            return
        if handler is not None:
            self._hand_over(handler, robot, sample.payload.to_bytes())

    def _on_query(
        self,
        query: zenoh.Query,
        reply_key: str,
        verb: str,
        handler: Callable[[Request], None],
        bound: bool = False,
    ) -> None:
        request = Request(query, reply_key, bound)
        if self._loop is None or self._closed:
            request.reply_err(
                messages.error_reply(messages.ErrorCode.UNAVAILABLE, "service is shutting down")
            )
            return
        wait = self.admission.admit(verb, request.identity)
        if wait is not None:
            self.refused_busy += 1
            detail = f"more than {RATE_PER_S:g} {verb} requests/s from {request.identity}"
            refusal = messages.error_reply(
                messages.ErrorCode.BUSY, f"{detail}: retry in {wait:g} s"
            )
            # on this thread: a querier that reads no replies slows its own link only
            request.reply_err(refusal)
            return
        replier = self._replier
        request.sender = replier.send if replier is not None else None
        try:
            self._loop.call_soon_threadsafe(handler, request)
        except RuntimeError:
            request.reply_err(
                messages.error_reply(messages.ErrorCode.UNAVAILABLE, "service is shutting down")
            )
