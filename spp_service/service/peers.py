"""What one robot knows about the others: the latest state per peer and its liveliness.

Lives on the event loop; the Zenoh bridge hands every state sample over and
this table keeps only the newest per peer (a repeated or older ``seq`` is
dropped: DROP congestion may lose states, never reorder what we keep).

Safety rules (DESIGN.md §8):

- a peer whose liveliness token went away is a *stopped obstacle* at the
  envelope of its last ``q`` and ``q_cmd`` (it will not move again until it
  comes back, and it may have stopped anywhere between the two);
- a peer that is alive but whose latest state is older than the stale limit
  (or that never sent one within that time after its token appeared, or that
  came back after being gone and has not sent a state since) is *stale*: we
  do not know where it is going, so the robot holds; its last known state
  stays an obstacle meanwhile.

The motion problem (DESIGN.md §5, §9) is read from the peers' modes: the
robot itself plus the live peers that are ``moving`` or ``holding`` (in a
task) make 1 → p1, 2 → p2, 3 or more → p3. Idle, faulted, estopped and gone
peers are stopped obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import structlog
from numpy.typing import NDArray

from spp_service.service.messages import MessageError, Mode, Problem, RobotState, decode

log = structlog.get_logger(__name__)

_IN_TASK = (Mode.MOVING, Mode.HOLDING)


#: Gone peers: joint spacing (rad) of the poses filling in their last q → q_cmd.
ENVELOPE_STEP_RAD = 0.05


def _between(q: tuple[float, ...], q_cmd: tuple[float, ...]) -> list[tuple[float, ...]]:
    """Poses strictly between ``q`` and ``q_cmd``, at most ENVELOPE_STEP_RAD apart per joint.

    A gone peer may have stopped anywhere on its last move: with these (and the
    planner's margin h, which covers a step of that size) the obstacle is the
    envelope of that move, not just its two ends.
    """
    a, b = np.asarray(q), np.asarray(q_cmd)
    n = int(np.ceil(float(np.max(np.abs(b - a))) / ENVELOPE_STEP_RAD))
    return [tuple(float(v) for v in a + (b - a) * i / n) for i in range(1, n)]


@dataclass
class Peer:
    """One peer as seen from here. Times are loop times (s)."""

    robot: str
    state: RobotState | None = None
    received: float | None = None
    alive: bool = True
    alive_since: float | None = None


@dataclass(frozen=True)
class PeerView:
    """The peers at one tick.

    ``obstacles`` are (k, 5) configurations (q and q_cmd of every peer with a
    known state, alive or gone, and for a gone one the poses between them);
    ``stale`` lists live peers we must wait for; ``moving`` the live peers in
    a task; ``gone`` the peers whose token went away.
    """

    obstacles: NDArray[np.float64]
    obstacle_robots: tuple[str, ...]
    moving: tuple[str, ...]
    stale: tuple[str, ...]
    gone: tuple[str, ...]

    def problem(self) -> Problem:
        """p1/p2/p3 from the number of robots in a task, this one included."""
        n = 1 + len(self.moving)
        return Problem.P1 if n == 1 else Problem.P2 if n == 2 else Problem.P3


@dataclass
class PeerTable:
    """Latest state and liveliness of every peer; all methods run on the loop."""

    me: str
    peers: dict[str, Peer] = field(default_factory=dict)
    rejected: int = 0
    out_of_order: int = 0

    def _peer(self, robot: str) -> Peer:
        peer = self.peers.get(robot)
        if peer is None:
            peer = self.peers[robot] = Peer(robot)
        return peer

    def update(self, robot: str, payload: bytes, received: float) -> bool:
        """Take a state sample from ``robot``'s key; False if rejected or not newer.

        A payload that does not decode, or whose ``robot`` field disagrees
        with the key, is rejected with a logged reason.
        """
        try:
            state = decode(RobotState, payload)
        except MessageError as exc:
            self.rejected += 1
            log.warning("peer.state_rejected", peer=robot, error=exc.code, detail=exc.detail)
            return False
        if state.robot != robot:
            self.rejected += 1
            log.warning("peer.state_rejected", peer=robot, detail=f"robot={state.robot!r}")
            return False
        peer = self._peer(robot)
        # After a comeback (received is None) the kept state is only an obstacle:
        # the restarted peer's seq may start anew.
        if peer.state is not None and peer.received is not None and state.seq <= peer.state.seq:
            self.out_of_order += 1
            return False
        if peer.alive_since is None:
            peer.alive_since = received
        peer.state = state
        peer.received = received
        return True

    def set_alive(self, robot: str, alive: bool, now: float) -> None:
        """A liveliness change of ``robot``'s token."""
        peer = self._peer(robot)
        if alive and not peer.alive:
            # Back after a restart. Its last state stays an obstacle, and the peer
            # counts as stale (the robot holds) until its first new state arrives.
            peer.received = None
        if alive and (not peer.alive or peer.alive_since is None):
            peer.alive_since = now
        peer.alive = alive
        log.info("peer.liveliness", peer=robot, alive=alive)

    def view(self, now: float, stale_after_s: float) -> PeerView:
        """The peers as the tick at loop time ``now`` must treat them."""
        obstacles: list[tuple[float, ...]] = []
        obstacle_robots: list[str] = []
        moving: list[str] = []
        stale: list[str] = []
        gone: list[str] = []
        for robot in sorted(self.peers):
            peer = self.peers[robot]
            if peer.state is not None:
                poses: list[tuple[float, ...]] = [peer.state.q, peer.state.q_cmd]
                if not peer.alive:
                    poses[1:1] = _between(peer.state.q, peer.state.q_cmd)
                obstacles.extend(poses)
                obstacle_robots.extend([robot] * len(poses))
            if not peer.alive:
                if peer.state is not None:
                    gone.append(robot)
                continue
            if peer.received is None and peer.state is not None:
                stale.append(robot)  # back after being gone, not heard from since
                continue
            if peer.state is None or peer.received is None:
                since = peer.alive_since if peer.alive_since is not None else now
                if now - since > stale_after_s:
                    stale.append(robot)
                continue
            if now - peer.received > stale_after_s:
                stale.append(robot)
            elif peer.state.mode in _IN_TASK:
                moving.append(robot)
        array = np.asarray(obstacles, dtype=np.float64).reshape(-1, 5)
        return PeerView(array, tuple(obstacle_robots), tuple(moving), tuple(stale), tuple(gone))
