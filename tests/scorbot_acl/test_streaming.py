"""Waypoint streaming at 9600 baud: one verified waypoint per 0.2 s tick, joints every 2nd."""

from __future__ import annotations

import asyncio
import math

from scorbot_acl import JointReading, ScorbotDriver

from sim_backend import SimController

TICK_S = 0.2
#: Five turns of the ring of four positions, ten LISTPV reads (the real 0.2 s pace).
TICKS = 20


def _waypoint(k: int) -> list[float]:
    """A path moving all five joints every tick (the worst case for the byte budget)."""
    t = k * TICK_S
    return [
        math.radians(40.0) * math.sin(0.4 * t),
        math.radians(30.0) + math.radians(20.0) * math.sin(0.3 * t),
        math.radians(-30.0) * math.sin(0.5 * t),
        math.radians(25.0) * math.sin(0.6 * t),
        math.radians(90.0) * math.sin(0.2 * t),
    ]


async def test_streamed_ticks_follow_the_waypoints_within_budget(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    await arm.move_to(_waypoint(0), 1.0)
    loop = asyncio.get_running_loop()
    readings: dict[int, JointReading] = {}
    deadline = loop.time()
    for k in range(1, TICKS + 1):
        reading = await arm.send_waypoint(_waypoint(k), TICK_S)
        if reading is not None:
            readings[k] = reading
        # The tick clock of a real service: absolute deadlines, no catching up after overruns.
        deadline = max(deadline + TICK_S, loop.time())
        await asyncio.sleep(deadline - loop.time())
    await arm.settle()
    assert sim.wait_for(lambda s: not s.state()["moving"], 10.0)

    # The arm ends exactly on the last waypoint (to the count).
    last = arm.calibration.to_counts(_waypoint(TICKS))
    assert tuple(round(c) for c in sim.joint_counts()) == last

    # Joints were asked for every fourth tick (every tick reads its slot back) and every
    # answer but the last one's was read (a starved process may read two answers between
    # two ticks: the newer is returned) ...
    assert [t.read for t in arm.tick_history()] == [k % 4 == 0 for k in range(TICKS)]
    assert arm.stats.readings >= TICKS // 4 - 1
    assert arm.stats.read_errors == 0
    assert len(readings) >= TICKS // 8
    # ... and each measurement lies on the commanded path, a few ticks behind at most.
    for k, reading in readings.items():
        nearest = min(
            range(max(0, k - 6), k + 1),
            key=lambda j: max(abs(a - b) for a, b in zip(reading.q, _waypoint(j), strict=True)),
        )
        error = max(abs(a - b) for a, b in zip(reading.q, _waypoint(nearest), strict=True))
        assert error < math.radians(3.0), (k, nearest, math.degrees(error))

    # Every tick fit the line. What a tick sends is the driver's to keep: at most 80 % of
    # the 192 bytes per tick. What it receives is counted when it is read, and a starved
    # process reads two ticks' replies at once: the mean must fit the line with room for
    # noise (each slot's read-back is ~85 bytes, so a five-joint tick with a LISTPV of the
    # joints takes more than a tick's share of the line back; the ticks after it less).
    stats = arm.stats
    assert stats.ticks == TICKS
    assert stats.capacity_bytes_per_tick == 192.0
    assert stats.max_bytes_out <= 0.8 * 192
    assert sum(t.bytes_in for t in arm.tick_history()) <= 0.85 * 192 * TICKS
    assert stats.last is not None and stats.last.commands >= 2
    assert stats.timeouts == 0 and stats.retries == 0
    # Every MOVE went to a slot whose read-back matched, and none was sent again.
    assert stats.readbacks == TICKS + 1  # and one for move_to
    assert stats.unverified == 0 and stats.resent_axes == 0
    # (How long the caller waits -- for the SETPVs to go out, not for the read-back --
    # is a timing: benchmarks/bench_serial.py --ticks measures it.)
