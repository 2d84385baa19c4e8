"""``spp record``: a running cell recorded to MCAP by an observer (docs/recording.md).

Joins the cell over Zenoh with the operator tools' client
(:class:`~spp_service.ops.client.OperatorClient`: ``--pki DIR --as NAME``
for a secured cell; an observer identity is enough), subscribes
``spp/<cell>/robots/*/state``, ``…/events`` and the liveliness tokens, and
every ``status_every_s`` asks the robots' status for their last tick's serial
use. Zenoh's callbacks only append to a bounded deque and wake the loop
(``call_soon_threadsafe``, at most one wake-up on its way at a time); one
task on the loop writes to the :class:`~spp_service.recording.recorder.Recorder`.
When the deque is full the oldest message is dropped and counted, so memory
stays bounded however long the recording runs (the MCAP writer's own use is
bounded too, :mod:`spp_service.recording.sinks`).

It stops after ``duration_s``, or on SIGINT or SIGTERM (``loop.add_signal_handler``:
the handler runs on the loop, not inside the signal), then drains what was
received, and closes the file with its summary and index.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import structlog

from spp_service.errors import ServiceError
from spp_service.handover import OneWake
from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.recording.recorder import Recorder
from spp_service.recording.scene import CellScene
from spp_service.recording.sinks import McapSink, Sink
from spp_service.wire import messages as msg

_log = structlog.get_logger(__name__)

#: What a Zenoh callback hands over: the write to do on the loop.
_Item = Callable[["Recorder", "LiveSummary"], None]


@dataclass(frozen=True)
class LiveOptions:
    """What ``spp record`` records: a cell, how to reach it, where to write.

    ``scene`` draws the cell (None: no ``/scene`` and ``/tf``); ``duration_s``
    None records until a signal; ``queue_max`` bounds the messages waiting
    for the writer; ``status_every_s`` how often the serial use is asked
    (0: never); ``serve_port`` a loopback port for the live Foxglove view
    (None: none; 0: a free one).
    """

    cell: str
    connect: ConnectOptions
    out: Path
    scene: CellScene | None = None
    duration_s: float | None = None
    queue_max: int = 4096
    status_every_s: float = 2.0
    flush_every_s: float = 2.0
    serve_port: int | None = None


@dataclass
class LiveSummary:
    """What a live recording took: counts of states, events and drops; the file's size."""

    out: str
    states: int = 0
    events: int = 0
    alive_changes: int = 0
    dropped: int = 0
    wall_s: float = 0.0
    bytes: int = 0
    stopped_by: str = "duration"
    serve_url: str | None = None
    robots: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


class _Inbox:
    """A bounded hand-over from Zenoh's threads to the loop (drops the oldest), with at
    most one wake-up on its way to the loop (:class:`~spp_service.handover.OneWake`: one
    per message would fill the loop's self-pipe and lose a SIGTERM)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, maxlen: int) -> None:
        self._items: deque[_Item] = deque(maxlen=maxlen)
        self._maxlen = maxlen
        self.wake = asyncio.Event()
        self._waker = OneWake(loop, self.wake.set)
        self.dropped = 0

    def put(self, item: _Item) -> None:
        """Called on any thread: keep ``item`` and wake the writer."""
        if len(self._items) >= self._maxlen:
            self.dropped += 1  # deque(maxlen) drops the oldest on append
        self._items.append(item)
        self._waker.poke()

    def drain(self) -> list[_Item]:
        out = []
        while self._items:
            out.append(self._items.popleft())
        return out


async def record_live(
    options: LiveOptions,
    ready: Callable[[LiveSummary], None] | None = None,
    extra_sinks: list[Sink] | None = None,
) -> LiveSummary:
    """Record the cell until ``duration_s`` or SIGINT/SIGTERM; returns the summary.

    ``ready`` is called once the subscriptions are declared (the file is open).
    Raises ConfigError for bad options or an unwritable file, ServiceError
    when the Zenoh session cannot be opened.
    """
    loop = asyncio.get_running_loop()
    start = time.monotonic()
    summary = LiveSummary(out=str(options.out))
    inbox = _Inbox(loop, options.queue_max)
    stop = asyncio.Event()
    sinks: list[Sink] = [McapSink(options.out), *(extra_sinks or [])]
    recorder = Recorder(sinks, options.scene, flush_every_s=options.flush_every_s)
    signals: list[signal.Signals] = []
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, _on_signal, stop, summary, sig)
            signals.append(sig)
        client = await asyncio.to_thread(OperatorClient, options.cell, options.connect)
        try:
            subs = [
                client.subscribe_states(lambda s, t: inbox.put(partial(_take_state, s, t))),
                client.subscribe_events(lambda e, t: inbox.put(partial(_take_event, e, t))),
                client.subscribe_alive(
                    lambda r, a: inbox.put(partial(_take_alive, r, a, time.time()))
                ),
            ]
            if ready is not None:
                ready(summary)
            async with asyncio.TaskGroup() as group:
                writer = group.create_task(
                    _write_loop(inbox, recorder, summary, stop), name="record-writer"
                )
                if options.status_every_s > 0:
                    poll = group.create_task(
                        _poll_serial(client, recorder, options.status_every_s, stop),
                        name="record-status",
                    )
                else:
                    poll = None
                try:
                    await asyncio.wait_for(stop.wait(), options.duration_s)
                except TimeoutError:
                    summary.stopped_by = "duration"
                stop.set()
                inbox.wake.set()
                await writer
                if poll is not None:
                    await poll  # ends within one status query (at most 1 s)
            for sub in subs:
                sub.close()
        finally:
            await asyncio.to_thread(client.close)
        for item in inbox.drain():  # whatever came while the subscriptions closed
            item(recorder, summary)
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)
        summary.dropped = inbox.dropped + recorder.dropped
        recorder.close()
        summary.wall_s = time.monotonic() - start
        with contextlib.suppress(OSError):
            summary.bytes = options.out.stat().st_size
    return summary


def _on_signal(stop: asyncio.Event, summary: LiveSummary, sig: signal.Signals) -> None:
    summary.stopped_by = sig.name
    stop.set()


def _take_state(
    state: msg.RobotState, received: float, recorder: Recorder, summary: LiveSummary
) -> None:
    recorder.write_state(state, received)
    summary.states += 1
    if state.robot not in summary.robots:
        summary.robots.append(state.robot)


def _take_event(
    event: msg.JobEvent, received: float, recorder: Recorder, summary: LiveSummary
) -> None:
    recorder.write_event(event, received)
    summary.events += 1


def _take_alive(
    robot: str, alive: bool, t: float, recorder: Recorder, summary: LiveSummary
) -> None:
    recorder.write_alive(robot, alive, t)
    summary.alive_changes += 1


async def _write_loop(
    inbox: _Inbox, recorder: Recorder, summary: LiveSummary, stop: asyncio.Event
) -> None:
    while True:
        await inbox.wake.wait()
        inbox.wake.clear()
        for n, item in enumerate(inbox.drain()):
            item(recorder, summary)
            if n % 256 == 255:
                await asyncio.sleep(0)  # let the loop breathe on a burst
        if stop.is_set():
            return


async def _poll_serial(
    client: OperatorClient, recorder: Recorder, every_s: float, stop: asyncio.Event
) -> None:
    """Every ``every_s``: each robot's last tick's serial use, from its status reply."""
    while not stop.is_set():
        try:
            statuses = await asyncio.to_thread(client.status, None, min(every_s, 1.0), ())
        except ServiceError as exc:  # nobody answered yet, or a malformed reply
            _log.debug("status poll", error=str(exc))
            statuses = {}
        now = time.time()
        for robot, status in statuses.items():
            tick = status.reply.tick
            if tick is not None and tick.ticks > 0:
                recorder.write_serial(
                    robot, now, tick.serial_bytes_last, tick.serial_s_last, tick.period_s
                )
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), every_s)
