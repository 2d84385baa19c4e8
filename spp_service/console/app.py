"""The console's ASGI application (Starlette): the page, its WebSocket, the actions.

Routes:

- ``GET /`` the page; ``GET /static/...`` its script and style (shipped in
  the package); ``GET /login`` its login page, ``POST /api/login``
  ``{"token"}`` and ``POST /api/logout``.
- ``WS /ws``: first ``{"type": "hello", "mode", "read_only", "scene", "period_s"}`` (a
  replay adds ``"replay"``: its duration, events and closest approach), then a
  ``{"type": "frame", ...}`` every ``period_s`` (the latest one: a slow page
  skips frames, it never queues them).
- ``GET /api/frame``: the latest frame (scripts, benchmarks).
- ``POST /api/jobs`` ``{"robot", "pick", "place"}`` → ``{"robot", "job_id", "queued"}``.
- ``POST /api/estop`` ``{"engage": true}`` engages; releasing needs
  ``{"engage": false, "confirm": true}``: the page asks the operator first.
- ``POST /api/replay`` ``{"type": "play" | "pause" | "seek" | "speed", ...}``.

Errors are ``{"error": code, "detail": text}`` with a 4xx/5xx status.

Access (:mod:`spp_service.console.access`): there is always a token (the
caller's, or a random one per run). Every request, the WebSocket included,
is refused (403 ``bad_host``) unless its ``Host`` is one of the console's own
names, and (403 ``cross_origin``) when it carries another ``Origin``: a page
elsewhere, or one reached through DNS rebinding, cannot drive the cell
through an operator's browser. Every route but the login page, the login
and the static files needs a session: the cookie ``POST /api/login`` sets
(a random id, not the token; HttpOnly, SameSite=Strict, Secure behind TLS,
expiring), or ``Authorization: Bearer <token>`` for scripts. Failed logins
(and wrong bearer tokens) are throttled per client address: 429 with
``Retry-After`` while the doubling wait runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, MutableMapping
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.applications import Starlette
from starlette.requests import HTTPConnection, Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from spp_service.console.access import (
    LOOPBACK_NAMES,
    Clock,
    LoginThrottle,
    Sessions,
    host_allowed,
    new_token,
    origin_allowed,
    token_matches,
)
from spp_service.console.live import ActionError
from spp_service.console.scene import Scene

_log = structlog.get_logger(__name__)

#: Name of the session cookie (its value is a random session id, never the token).
COOKIE = "spp_session"
#: Largest request body accepted, bytes (every action is a few dozen bytes).
MAX_BODY = 4096
#: The page's content security policy: its own script, style and WebSocket only.
_CSP = "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'"
#: Headers of every page: its policy, no caching, no referrer (the URL may hold the token).
_PAGE_HEADERS = {
    "Content-Security-Policy": _CSP,
    "Cache-Control": "no-store",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}

_Scope = MutableMapping[str, Any]
_Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
_Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]
_Asgi = Callable[[_Scope, _Receive, _Send], Awaitable[None]]


class Source(Protocol):
    """What the app shows: a live cell (:class:`.live.LiveCell`) or a trace
    (:class:`.replay.TracePlayer`). All methods run on the event loop."""

    mode: str
    scene: Scene
    read_only: bool

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def frame(self) -> dict[str, Any]: ...

    async def dispatch(self, robot: str, pick: str, place: str) -> dict[str, Any]: ...

    async def estop(self, engage: bool, reason: str) -> dict[str, Any]: ...

    async def control(self, command: dict[str, Any]) -> None: ...


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Login(_Body):
    token: str = Field(max_length=512)


class _Job(_Body):
    robot: str = Field(max_length=64)
    pick: str = Field(max_length=64)
    place: str = Field(max_length=64)


class _EStop(_Body):
    engage: bool
    confirm: bool = False


def static_dir() -> Path:
    """The folder of the page's files inside the installed package."""
    return Path(str(resources.files("spp_service.console") / "static"))


class _Broadcast:
    """The latest frame (as JSON text) and a way to wait for the next one."""

    def __init__(self) -> None:
        self.seq = 0
        self.text: str | None = None
        self._changed = asyncio.Event()

    def publish(self, text: str) -> None:
        self.seq += 1
        self.text = text
        self._changed.set()
        self._changed = asyncio.Event()

    async def after(self, seq: int) -> tuple[int, str]:
        """The first frame newer than ``seq`` (waits for it)."""
        while self.seq <= seq or self.text is None:
            await self._changed.wait()
        return self.seq, self.text


def _error(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status)


def _throttled(wait_s: float) -> JSONResponse:
    seconds = max(1, math.ceil(wait_s))
    response = _error(429, "throttled", f"too many failed logins: try again in {seconds} s")
    response.headers["Retry-After"] = str(seconds)
    return response


def _behind_tls(conn: HTTPConnection) -> bool:
    """Whether the page was reached over TLS (directly, or through a proxy that says so)."""
    proto = conn.headers.get("x-forwarded-proto", "").split(",")[0].strip().lower()
    return conn.url.scheme in ("https", "wss") or proto == "https"


class ConsoleApp:
    """The console around one ``source``; :attr:`app` is the ASGI application.

    ``token``: the login token (at least 16 characters; None: a random one,
    :attr:`token`); ``period_s``: the frame period (s, 0.02..1);
    ``allowed_hosts``: the host names requests may carry in ``Host``
    (:func:`~spp_service.console.access.allowed_names`); ``clock``: monotonic
    seconds for sessions and the login throttle; ``session_ttl_s``: how long
    a login lasts (s).
    """

    def __init__(
        self,
        source: Source,
        token: str | None = None,
        period_s: float = 0.1,
        allowed_hosts: Iterable[str] = LOOPBACK_NAMES,
        clock: Clock | None = None,
        session_ttl_s: float = 8 * 3600.0,
    ) -> None:
        if not 0.02 <= period_s <= 1.0:
            raise ValueError(f"period_s must be within 0.02..1 s, got {period_s}")
        if token is not None and len(token) < 16:
            raise ValueError("a login token must have at least 16 characters")
        self.source = source
        self.token = token if token is not None else new_token()
        self.period_s = period_s
        self.allowed_hosts = frozenset(h.lower() for h in allowed_hosts)
        if clock is None:
            self.sessions = Sessions(ttl_s=session_ttl_s)
            self.throttle = LoginThrottle()
        else:
            self.sessions = Sessions(ttl_s=session_ttl_s, clock=clock)
            self.throttle = LoginThrottle(clock=clock)
        self.broadcast = _Broadcast()
        self.clients = 0
        static = static_dir()
        routes = Starlette(
            routes=[
                Route("/", self._page),
                Route("/login", self._login_page),
                Route("/api/login", self._login, methods=["POST"]),
                Route("/api/logout", self._logout, methods=["POST"]),
                Route("/api/frame", self._frame),
                Route("/api/jobs", self._jobs, methods=["POST"]),
                Route("/api/estop", self._estop, methods=["POST"]),
                Route("/api/replay", self._replay, methods=["POST"]),
                WebSocketRoute("/ws", self._ws),
                Mount("/static", StaticFiles(directory=static), name="static"),
            ],
        )
        self.app: _Asgi = self._guarded(routes)

    def _guarded(self, inner: _Asgi) -> _Asgi:
        """``inner`` behind the Host and Origin checks, for every request and WebSocket."""

        async def app(scope: _Scope, receive: _Receive, send: _Send) -> None:
            if scope["type"] not in ("http", "websocket"):
                await inner(scope, receive, send)
                return
            headers = {
                k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]
            }
            host, origin = headers.get("host"), headers.get("origin")
            refusal = None
            if not host_allowed(host, self.allowed_hosts):
                refusal = ("bad_host", f"Host {host!r} is not this console (--allow-host)")
            elif not origin_allowed(origin, host, self.allowed_hosts):
                refusal = ("cross_origin", "request from another origin refused")
            if refusal is None:
                await inner(scope, receive, send)
                return
            _log.warning("console request refused", why=refusal[0], host=host, origin=origin)
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            await _error(403, *refusal)(scope, receive, send)

        return app

    # --- life cycle ----------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def running(self) -> AsyncIterator[None]:
        """Start the source and the frame loop; stop both on the way out.

        Started here rather than in an ASGI lifespan so that a source that
        cannot start (a Zenoh error) is the caller's exception, not the server's.
        """
        await self.source.start()
        frames = asyncio.create_task(self._frames(), name="console-frames")
        try:
            yield
        finally:
            frames.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await frames
            await self.source.close()

    async def _frames(self) -> None:
        """Build one frame per period on absolute deadlines (no drift under load)."""
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while True:
            try:
                text = json.dumps(self.source.frame(), allow_nan=False, separators=(",", ":"))
            except Exception:  # one bad frame must not stop the next ones: log it whole, go on
                _log.exception("console frame failed")
            else:
                self.broadcast.publish(text)
            next_at += self.period_s
            delay = next_at - loop.time()
            if delay < 0:  # overran: start again from now rather than bursting
                next_at, delay = loop.time(), 0.0
            await asyncio.sleep(delay)

    # --- access ------------------------------------------------------------------------

    @staticmethod
    def _client(conn: HTTPConnection) -> str:
        return conn.client.host if conn.client is not None else "?"

    def _authorised(self, conn: HTTPConnection) -> bool:
        """A live session cookie, or the token as a bearer (throttled like a login)."""
        if self.sessions.valid(conn.cookies.get(COOKIE)):
            return True
        bearer = conn.headers.get("authorization", "")
        if not bearer.lower().startswith("bearer "):
            return False
        client = self._client(conn)
        if self.throttle.wait_s(client) > 0:
            return False
        if token_matches(bearer[7:].strip(), self.token):
            self.throttle.succeeded(client)
            return True
        self.throttle.failed(client)
        return False

    async def _checked_body(self, request: Request) -> bytes:
        """The body of a logged-in request of at most MAX_BODY bytes (Host and Origin
        are checked before any route)."""
        if not self._authorised(request):
            raise ActionError(401, "login", "log in first")
        body = await request.body()
        if len(body) > MAX_BODY:
            raise ActionError(413, "too_large", f"request body over {MAX_BODY} bytes")
        return body

    async def _json_body(self, request: Request, model: type[_Body]) -> Any:
        body = await self._checked_body(request)
        try:
            return model.model_validate_json(body)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "body"
            raise ActionError(400, "bad_request", f"{where}: {first['msg']}") from None

    # --- routes ------------------------------------------------------------------------

    async def _page(self, request: Request) -> Response:
        if not self._authorised(request):
            return RedirectResponse("/login", status_code=303)
        return FileResponse(static_dir() / "index.html", headers=_PAGE_HEADERS)

    async def _login_page(self, _request: Request) -> Response:
        return FileResponse(static_dir() / "login.html", headers=_PAGE_HEADERS)

    async def _login(self, request: Request) -> Response:
        client = self._client(request)
        wait = self.throttle.wait_s(client)
        if wait > 0:
            return _throttled(wait)
        try:
            body = await request.body()
            if len(body) > MAX_BODY:
                raise ActionError(413, "too_large", f"request body over {MAX_BODY} bytes")
            login = _Login.model_validate_json(body)
        except ActionError as exc:
            return _error(exc.status, exc.code, exc.detail)
        except ValidationError:
            return _error(400, "bad_request", 'expected {"token": "..."}')
        if not token_matches(login.token, self.token):
            wait = self.throttle.failed(client)
            _log.warning("console login failed", client=client, next_in_s=wait)
            return _error(401, "bad_token", f"wrong token; next attempt in {wait:g} s")
        self.throttle.succeeded(client)
        response = JSONResponse({"ok": True})
        response.set_cookie(
            COOKIE,
            self.sessions.create(),
            max_age=int(self.sessions.ttl_s),
            httponly=True,
            samesite="strict",
            secure=_behind_tls(request),
            path="/",
        )
        return response

    async def _logout(self, request: Request) -> Response:
        self.sessions.end(request.cookies.get(COOKIE))
        response = JSONResponse({"ok": True})
        response.delete_cookie(
            COOKIE, httponly=True, samesite="strict", secure=_behind_tls(request), path="/"
        )
        return response

    async def _frame(self, request: Request) -> Response:
        if not self._authorised(request):
            return _error(401, "login", "log in first")
        text = self.broadcast.text or json.dumps(self.source.frame(), allow_nan=False)
        return Response(text, media_type="application/json")

    async def _jobs(self, request: Request) -> Response:
        try:
            job: _Job = await self._json_body(request, _Job)
            return JSONResponse(await self.source.dispatch(job.robot, job.pick, job.place))
        except ActionError as exc:
            return _error(exc.status, exc.code, exc.detail)

    async def _estop(self, request: Request) -> Response:
        try:
            body: _EStop = await self._json_body(request, _EStop)
            if not body.engage and not body.confirm:
                raise ActionError(
                    400, "confirm", "releasing the e-stop needs confirm: true (ask the operator)"
                )
            reason = "operator console" if body.engage else "released from the operator console"
            return JSONResponse(await self.source.estop(body.engage, reason))
        except ActionError as exc:
            return _error(exc.status, exc.code, exc.detail)

    async def _replay(self, request: Request) -> Response:
        try:
            body = await self._checked_body(request)
            try:
                command = json.loads(body)
            except ValueError:
                raise ActionError(400, "bad_json", "the body is not JSON") from None
            if not isinstance(command, dict):
                raise ActionError(400, "bad_request", "expected a JSON object")
            await self.source.control(command)
            return JSONResponse({"ok": True})
        except ActionError as exc:
            return _error(exc.status, exc.code, exc.detail)

    async def _ws(self, ws: WebSocket) -> None:
        if not self._authorised(ws):
            await ws.close(code=1008)  # policy violation
            return
        await ws.accept()
        self.clients += 1
        hello = {
            "type": "hello",
            "mode": self.source.mode,
            "read_only": self.source.read_only,
            "scene": self.source.scene.to_json(),
            "period_s": self.period_s,
        }
        replay_info = getattr(self.source, "replay_info", None)
        if callable(replay_info):
            hello["replay"] = replay_info()
        sender = asyncio.create_task(self._send_frames(ws, hello))
        try:
            # The page sends nothing; reading only notices that it went away.
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    break
        except WebSocketDisconnect:
            pass
        finally:
            self.clients -= 1
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await sender

    async def _send_frames(self, ws: WebSocket, hello: dict[str, Any]) -> None:
        await ws.send_text(json.dumps(hello, allow_nan=False))
        seq = 0
        while True:
            seq, text = await self.broadcast.after(seq)
            await ws.send_text(text)
