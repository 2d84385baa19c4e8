"""What Zenoh delivers, as robot-controller events (the bridge's handlers of one service).

:func:`bridge_handlers` maps every receiver of
:class:`~spp_service.service.zenoh_bridge.BridgeHandlers` to one controller
event, stamped with the loop time, and hands the actions the controller
returns to the executor. A peer's state also feeds the latency metric. The
handlers run on the event loop (the bridge hands every sample over to it).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from spp_service.service.controller import RobotController
from spp_service.service.executor import Executor
from spp_service.service.zenoh_bridge import BridgeHandlers, Request
from spp_service.wire import messages as msg


def bridge_handlers(
    ctl: RobotController,
    run: Executor,
    wall: Callable[[], float],
    tick_stats: Callable[[], msg.TickStats | None],
) -> BridgeHandlers:
    """The handlers of a service whose decisions are ``ctl``'s and whose actions ``run``
    carries out; ``wall`` is Unix time (s, for the peer-state latency) and
    ``tick_stats`` the tick's figures for ``status`` replies."""
    loop = asyncio.get_running_loop()

    def estop_from(identity: str, payload: bytes) -> None:
        run.do(ctl.estop(payload, identity))

    def peer_state(robot: str, payload: bytes, at: float) -> None:
        run.do(ctl.peer_state(robot, payload, at))
        run.peer_received(robot, at, wall())

    def status(r: Request) -> None:
        run.do(ctl.status(r, r.identity, loop.time(), tick_stats()))

    return BridgeHandlers(
        peer_state=peer_state,
        liveliness=lambda robot, alive: run.do(ctl.liveliness(robot, alive, loop.time())),
        estop=lambda payload: estop_from(msg.BARE_ESTOP_IDENTITY, payload),
        estop_from=estop_from,
        jobs=lambda r: run.do(ctl.job_request(r, r.identity, r.payload, loop.time())),
        status=status,
        reset=lambda r: run.do(ctl.reset(r, r.identity, r.payload)),
        cancel=lambda r: run.do(ctl.cancel(r, r.identity, r.payload)),
        robot_estop=lambda robot, payload: run.do(ctl.robot_estop(robot, payload)),
    )
