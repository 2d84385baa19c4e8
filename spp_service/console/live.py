"""A live cell as the console sees it: latest states, job queues and history, e-stop.

Everything comes through :class:`spp_service.ops.client.OperatorClient` (the
operator tools' own client; nothing here speaks Zenoh itself): states, job
events and liveliness by subscription, queues by a status poll every
``status_period_s``, jobs by :meth:`OperatorClient.dispatch`, the e-stop by
:meth:`OperatorClient.estop`. Zenoh calls back on its own threads; those
callbacks only hand the message to the event loop
(:class:`~spp_service.handover.LoopHandOver`), so all the state below is
touched by the loop alone.

The cell counts as gone when no robot state arrived for ``stale_s`` seconds
(services publish every tick, 0.2 s): the page then says so.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import structlog

from spp_service.console.scene import Scene
from spp_service.errors import ConfigError, ServiceError
from spp_service.handover import LoopHandOver
from spp_service.ops.client import (
    NoReplyError,
    OperatorClient,
    RobotStatus,
    ServiceReplyError,
    UnknownRobotError,
)
from spp_service.wire import messages as msg

_log = structlog.get_logger(__name__)

#: Job outcomes kept per robot for the history panel.
HISTORY_LEN = 20


class ActionError(Exception):
    """An operator action the console refused or the cell answered with an error.

    ``status`` is the HTTP status to answer with, ``code`` a short machine
    word (the service's own error code when it sent one), ``detail`` the text.
    """

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.status = status
        self.code = code
        self.detail = detail


@dataclass
class _Robot:
    """What the console knows of one robot; ``received`` is loop time (s) of the last state."""

    state: msg.RobotState | None = None
    received: float | None = None
    alive: bool | None = None
    status: RobotStatus | None = None
    history: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=HISTORY_LEN))


class LiveCell:
    """The console's view of a running cell; :meth:`start` inside the event loop, then frames.

    ``client`` is an open operator client (not closed here); ``scene`` the
    cell's static description, whose robots the console shows and may send
    jobs to; ``status_period_s`` how often queues are polled (s, > 0);
    ``stale_s`` how old the newest state may be before the cell counts as gone;
    ``read_only`` for an observer's console: it shows the cell, and refuses
    jobs and the e-stop itself (the cell's access control would drop them).
    """

    mode = "live"

    def __init__(
        self,
        client: OperatorClient,
        scene: Scene,
        status_period_s: float = 0.5,
        stale_s: float = 1.0,
        read_only: bool = False,
    ) -> None:
        if not (status_period_s > 0 and stale_s > 0):
            raise ConfigError("status_period_s and stale_s must be positive")
        self.client = client
        self.scene = scene
        self.status_period_s = status_period_s
        self.stale_s = stale_s
        self.read_only = read_only
        self._robots = {a.id: _Robot() for a in scene.arms}
        self._jobs: dict[str, tuple[str, str]] = {}  # job id -> (pick, place), for the history
        self._status_error: str | None = None
        self._engaged_by: str | None = None  # this console's identity, once it engaged
        self._estop_seen = False  # a frame showed the e-stop since this console engaged
        self._started_at: float | None = None
        self._stack = contextlib.ExitStack()
        self._poller: asyncio.Task[None] | None = None

    # --- life cycle -------------------------------------------------------------------

    async def start(self) -> None:
        """Subscribe to states, events and liveliness and start the status poll."""
        loop = asyncio.get_running_loop()
        self._started_at = loop.time()

        hand = LoopHandOver(loop)  # in order, one wake-up of the loop on its way at a time

        def on_state(state: msg.RobotState, _received: float) -> None:
            hand.put(self._on_state, state)

        def on_event(event: msg.JobEvent, _received: float) -> None:
            hand.put(self._on_event, event)

        def on_alive(robot: str, alive: bool) -> None:
            hand.put(self._on_alive, robot, alive)

        self._stack.enter_context(self.client.subscribe_states(on_state))
        self._stack.enter_context(self.client.subscribe_events(on_event))
        self._stack.enter_context(self.client.subscribe_alive(on_alive))
        self._poller = loop.create_task(self._poll_status(), name="console-status-poll")

    async def close(self) -> None:
        """Stop the poll and undeclare the subscriptions (idempotent)."""
        if self._poller is not None:
            self._poller.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poller
            self._poller = None
        self._stack.close()

    # --- hand-over from Zenoh (on the loop) ------------------------------------------

    def _on_state(self, state: msg.RobotState) -> None:
        robot = self._robots.get(state.robot)
        if robot is None:
            return  # a robot of the cell this console does not show
        robot.state = state
        robot.received = asyncio.get_running_loop().time()

    def _on_event(self, event: msg.JobEvent) -> None:
        robot = self._robots.get(event.robot)
        if robot is None or event.event not in (msg.EventKind.DONE, msg.EventKind.FAILED):
            return
        pick, place = self._jobs.get(event.job_id or "", ("?", "?"))
        robot.history.appendleft(
            {
                "job_id": event.job_id,
                "pick": pick,
                "place": place,
                "event": event.event.value,
                "detail": event.detail,
                "stamp": event.stamp,
            }
        )

    def _on_alive(self, robot_id: str, alive: bool) -> None:
        robot = self._robots.get(robot_id)
        if robot is not None:
            robot.alive = alive

    async def _poll_status(self) -> None:
        while True:
            await self.poll_once()
            await asyncio.sleep(self.status_period_s)  # the poll's period

    async def poll_once(self) -> None:
        """Ask every robot's status once and keep what came (the queue view's source).

        One broken robot (refused, malformed, an error, silent) hides no
        other: it is named in the frame's note.
        """
        try:
            report = await asyncio.to_thread(
                self.client.status_report, None, self.status_period_s, ()
            )
        except ServiceError as exc:  # the query itself failed: show it, keep polling
            _log.warning("console status poll failed", error=str(exc))
            self._status_error = str(exc)
            return
        self._status_error = (
            "; ".join(f"status of {r} not read: {w}" for r, w in sorted(report.broken.items()))
            or None
        )
        for rid, status in report.robots.items():
            robot = self._robots.get(rid)
            if robot is None:
                continue
            robot.status = status
            for entry in status.reply.queue:
                self._jobs[entry.job_id] = (entry.pick, entry.place)

    # --- frames --------------------------------------------------------------------------

    def connection(self) -> tuple[bool, str | None]:
        """Whether the cell is there (a state within ``stale_s``), and if not, why not."""
        now = asyncio.get_running_loop().time()
        received = [r.received for r in self._robots.values() if r.received is not None]
        if received and now - max(received) <= self.stale_s:
            return True, None
        if not received:
            waited = now - (self._started_at or now)
            return False, f"no robot state received yet ({waited:.0f} s since start)"
        return False, f"the cell has gone: no robot state for {now - max(received):.1f} s"

    def frame(self) -> dict[str, Any]:
        """The page's frame: per robot its state, capsules, queue and history; the e-stop."""
        now = asyncio.get_running_loop().time()
        connected, why = self.connection()
        q = {rid: r.state.q for rid, r in self._robots.items() if r.state is not None}
        caps = self.scene.capsules(q)
        distances = self.scene.robot_distances(q)
        nearest: dict[str, float] = {}
        for row in distances:
            for rid in (row["a"], row["b"]):
                nearest[rid] = min(nearest.get(rid, math.inf), row["distance_m"])
        robots: dict[str, Any] = {}
        estop_reason = estop_by = None
        for rid, r in self._robots.items():
            s = r.state
            status = r.status.reply if r.status is not None else None
            if status is not None and status.estop:
                estop_reason = status.estop_reason or estop_reason
                estop_by = (r.status.estop_by if r.status is not None else None) or estop_by
            robots[rid] = {
                "alive": r.alive,
                "mode": s.mode.value if s else None,
                "job": s.job if s else None,
                "problem": s.problem.value if s and s.problem else None,
                "strategy": s.strategy if s else None,
                "clearance": s.clearance if s else None,
                "robot_clearance": nearest.get(rid),
                "seq": s.seq if s else None,
                "age_s": None if r.received is None else round(now - r.received, 3),
                "capsules": caps.get(rid),
                "queue": [e.model_dump(mode="json") for e in status.queue] if status else [],
                # a bounded status lists the first jobs only: the count is the whole queue's
                "queue_total": r.status.queue_total if r.status is not None else 0,
                "history": list(r.history),
            }
        modes = [v["mode"] for v in robots.values() if v["mode"] is not None]
        if msg.Mode.ESTOPPED.value in modes:
            self._estop_seen = True
        elif self._estop_seen:  # released since (by anyone): no longer ours to name
            self._engaged_by, self._estop_seen = None, False
        return {
            "type": "frame",
            "stamp": time.time(),
            "connected": connected,
            "note": why or self._status_error,
            "estop": msg.Mode.ESTOPPED.value in modes,
            "estop_reason": estop_reason,
            "estop_by": estop_by or self._engaged_by,
            "robots": robots,
            "robot_distances": distances,
        }

    # --- operator actions ------------------------------------------------------------

    async def dispatch(self, robot: str, pick: str, place: str) -> dict[str, Any]:
        """Send a job; the tables must be the robot's own (checked here, then by the service)."""
        self._check_may_act()
        arm = self.scene.arm(robot)
        if arm is None:
            raise ActionError(400, "unknown_robot", f"robot {robot!r} is not in this cell")
        for what, table in (("pick", pick), ("place", place)):
            if table not in arm.tables:
                raise ActionError(
                    400, "bad_table", f"{what} {table!r}: {robot} serves {list(arm.tables)}"
                )
        if pick == place:
            raise ActionError(400, "bad_table", "pick and place must be different tables")
        try:
            accepted = await asyncio.to_thread(self.client.dispatch, robot, pick, place)
        except ServiceReplyError as exc:
            raise ActionError(409, exc.code, exc.detail) from exc
        except UnknownRobotError as exc:
            raise ActionError(404, "unknown_robot", str(exc)) from exc
        except NoReplyError as exc:
            raise ActionError(504, "no_reply", str(exc)) from exc
        except (ConfigError, ServiceError) as exc:
            raise ActionError(502, "error", str(exc)) from exc
        self._jobs[accepted.job_id] = (pick, place)
        return {"robot": robot, "job_id": accepted.job_id, "queued": accepted.queued}

    async def estop(self, engage: bool, reason: str) -> dict[str, Any]:
        """Engage or release the cell's e-stop: the put goes out at once, before anything
        is asked (the frames then show the robots' modes)."""
        self._check_may_act()
        try:
            await asyncio.to_thread(self.client.estop, engage, reason)
        except ServiceError as exc:
            raise ActionError(502, "estop_failed", str(exc)) from exc
        self._engaged_by = self.client.who if engage else None
        self._estop_seen = False
        return {"engage": engage, "sent": True, "by": self.client.who}

    def _check_may_act(self) -> None:
        if self.read_only:
            raise ActionError(
                403, "read_only", "this console joins the cell as an observer: it views only"
            )

    async def control(self, command: dict[str, Any]) -> None:
        """Replay controls mean nothing for a live cell."""
        raise ActionError(400, "live", "a live cell has no time slider")
