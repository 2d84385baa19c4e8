"""A robot subscribes to its neighbours' states only, on real loopback Zenoh sessions."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import pytest
import zenoh

from spp_service.model.cell import load_cell, shipped_cells
from spp_service.planner.neighbours import neighbours
from spp_service.service.config import ZenohConfig
from spp_service.service.peers import AlarmKind, PeerTable, Plausibility
from spp_service.service.zenoh_bridge import BridgeHandlers, Request, ZenohBridge
from spp_service.wire import messages as m

CELL = "t"
TICK_S = 0.2
ZERO = (0.0, 0.0, 0.0, 0.0, 0.0)


def _state(robot: str, seq: int, q: tuple[float, ...] = ZERO, stamp: float = 1.0) -> bytes:
    return m.encode(m.RobotState(robot=robot, seq=seq, stamp=stamp, q=q, q_cmd=q, mode=m.Mode.IDLE))


class Mailbox:
    """What the bridge hands to the loop: (robot, payload) per peer state, in order."""

    def __init__(self) -> None:
        self.states: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue()

    def handlers(self) -> BridgeHandlers:
        def answer(request: Request) -> None:
            request.reply(b"{}")

        return BridgeHandlers(
            peer_state=lambda robot, payload, at: self.states.put_nowait((robot, payload)),
            liveliness=lambda robot, alive: None,
            estop=lambda payload: None,
            jobs=answer,
            status=answer,
        )

    async def until(self, robot: str, seq: int) -> list[tuple[str, int]]:
        """Every state up to ``robot``'s ``seq`` (robot, seq each), that one included."""
        seen: list[tuple[str, int]] = []
        while True:
            who, payload = await asyncio.wait_for(self.states.get(), 20)
            seen.append((who, m.decode(m.RobotState, payload).seq))
            if seen[-1] == (robot, seq):
                return seen


async def _linked(session: zenoh.Session, robot: str) -> None:
    """Wait until ``session`` sees ``robot``'s liveliness token: the bridge declares its
    subscribers before the token, so from then on they are known at ``session``."""
    seen = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            loop.call_soon_threadsafe(seen.set)

    sub = session.liveliness().declare_subscriber(m.alive_key(CELL, robot), on_token, history=True)
    try:
        await asyncio.wait_for(seen.wait(), 20)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]


@pytest.mark.parametrize(
    ("peers", "delivered"), [(("r2",), ["r2"]), (None, ["r3", "r2"])], ids=["r2-only", "every"]
)
async def test_a_non_neighbours_states_are_not_delivered(
    endpoint: str,
    peer_config: Callable[[list[str], list[str]], ZenohConfig],
    client: Callable[[str], Awaitable[zenoh.Session]],
    peers: tuple[str, ...] | None,
    delivered: list[str],
) -> None:
    """r1 subscribed to r2 only: r3's states, put on one link just before r2's (so they
    would arrive first), never reach the mailbox; subscribed to every robot, they do."""
    inbox = Mailbox()
    async with ZenohBridge(
        peer_config([endpoint], []), CELL, "r1", inbox.handlers(), peers=peers
    ) as bridge:
        expected = ("spp/t/robots/r2/state",) if peers else ("spp/t/robots/*/state",)
        assert bridge.state_keys() == expected
        cell = await client(endpoint)
        await _linked(cell, "r1")
        for seq in range(1, 4):
            # the same QoS on one session and link: delivered in the order put
            cell.put(
                m.state_key(CELL, "r3"),
                _state("r3", seq),
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            cell.put(
                m.state_key(CELL, "r2"),
                _state("r2", seq),
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            seen = await inbox.until("r2", seq)
            assert [robot for robot, _ in seen] == delivered, seen
        assert inbox.states.empty()


async def test_a_second_source_on_a_neighbours_key_is_a_conflict(
    endpoint: str,
    peer_config: Callable[[list[str], list[str]], ZenohConfig],
    client: Callable[[str], Awaitable[zenoh.Session]],
) -> None:
    """A ghost publishing on the key of a neighbour the robot subscribes to reaches the peer
    table beside the real robot's states, and the table tells the two streams apart."""
    inbox = Mailbox()
    table = PeerTable("r1", Plausibility(tick_s=TICK_S))
    async with ZenohBridge(
        peer_config([endpoint], []), CELL, "r1", inbox.handlers(), peers=("r2", "r3")
    ):
        real, ghost = await client(endpoint), await client(endpoint)
        await _linked(real, "r1")
        await _linked(ghost, "r1")
        now = time.time()
        seq = int(now / TICK_S)
        alarms = []
        for session, state in (
            (real, _state("r2", seq, ZERO, now)),
            (ghost, _state("r2", seq + 1, (1.0, 0.0, 0.0, 0.0, 0.0), now + 0.01)),
        ):
            session.put(m.state_key(CELL, "r2"), state)
            robot, payload = await asyncio.wait_for(inbox.states.get(), 20)
            assert robot == "r2" and payload == state
            alarms.append(table.take(robot, payload, asyncio.get_running_loop().time()).alarm)
    assert alarms[0] is None
    assert alarms[1] is not None and alarms[1].kind is AlarmKind.CONFLICT, alarms
    assert table.conflicted() == ("r2",)


def test_every_robot_of_a_three_arm_cell_subscribes_to_both_others() -> None:
    """The shipped 3-robot cells (the paper's): every peer is a neighbour, so each robot still
    gets every other robot's state; the larger shipped cells subscribe to fewer than all."""
    for name in shipped_cells():
        cell = load_cell(name)
        ids = [r.id for r in cell.robots]
        near = neighbours(cell)
        if len(ids) == 3:
            assert near == {r: tuple(o for o in ids if o != r) for r in ids}, name
        else:
            # fewer subscriptions than every robot to every other (line-6's middle ones
            # reach all five others, its ends three; a ring's robots two)
            assert sum(map(len, near.values())) < len(ids) * (len(ids) - 1), (name, near)
    config = ZenohConfig(mode="peer", listen=[], connect=[], multicast_scouting=False)
    handlers = Mailbox().handlers()
    bridge = ZenohBridge(config, CELL, "r1", handlers, peers=["r3", "r1", "r2", "r3"])
    assert bridge.peers == ("r2", "r3")  # itself left out, each peer once
    assert bridge.state_keys() == ("spp/t/robots/r2/state", "spp/t/robots/r3/state")
    assert ZenohBridge(config, CELL, "r1", handlers, peers=()).state_keys() == ()
