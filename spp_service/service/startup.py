"""Two start-up steps of the shell: the ``/metrics`` endpoint and the peers' e-stop.

- :func:`open_metrics` serves ``/metrics`` on the loopback when ``[metrics] port``
  is set; a port that cannot be bound is logged and the robot runs on without it
  (monitoring never stops a robot).
- :func:`sync_estop_with_peers` asks the peers whether they are e-stopped (Zenoh
  keeps no messages, so a robot that starts late has heard no put): the
  controller decides (:meth:`~spp_service.service.controller.RobotController.peers_answered`);
  this only asks again, every :data:`PEERS_ASK_AGAIN_S`, while the controller
  waits for a silent peer and :data:`PEERS_ANSWER_S` have not passed.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence

import structlog

from spp_service.errors import ConfigError
from spp_service.metrics import MetricsServer, ServiceMetrics
from spp_service.service import actions as act
from spp_service.service.controller import RobotController, estop_answers
from spp_service.service.retry import Backoff
from spp_service.service.zenoh_bridge import ZenohBridge

log = structlog.get_logger(__name__)

#: How long one start-up question to the peers ("are you estopped?") waits, s.
STATUS_QUERY_S = 1.0
#: How long a latch restored from the journal waits for every peer's answer, and the
#: pause between two questions, s.
PEERS_ANSWER_S = 3.0
PEERS_ASK_AGAIN_S = 0.25


def open_metrics(
    stack: contextlib.ExitStack | contextlib.AsyncExitStack,
    metrics: ServiceMetrics,
    port: int | None,
    on_close: Callable[[], None] = lambda: None,
) -> MetricsServer | None:
    """Serve ``metrics`` on ``http://127.0.0.1:<port>/metrics`` until ``stack`` unwinds
    (then ``on_close()``, then the server closes). Port 0 or None: no endpoint. A port
    that cannot be bound: logged (``metrics.unavailable``), None returned."""
    if not port:
        return None
    try:
        server = MetricsServer(metrics, port)
    except ConfigError as exc:
        log.error("metrics.unavailable", port=port, error=str(exc))
        return None

    def close() -> None:
        on_close()
        server.close()

    stack.callback(close)
    log.info("metrics.serving", url=server.url)
    return server


async def sync_estop_with_peers(
    bridge: ZenohBridge,
    controller: RobotController,
    do: Callable[[Sequence[act.Action]], None],
    stopping: Callable[[], bool],
) -> None:
    """Ask the peers' e-stop (each question waits :data:`STATUS_QUERY_S`) and hand the
    answers to ``controller``; ``do`` carries out what it returns. Asks again while
    the controller is not settled, until :data:`PEERS_ANSWER_S` have passed or
    ``stopping()`` (then the answers are final)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + PEERS_ANSWER_S
    again = Backoff(PEERS_ASK_AGAIN_S, PEERS_ASK_AGAIN_S)
    while True:
        answers = estop_answers(await bridge.ask_status(STATUS_QUERY_S))
        final = loop.time() >= deadline or stopping()
        settled, actions = controller.peers_answered(answers, final)
        do(actions)
        if settled:
            return
        await again.wait()
