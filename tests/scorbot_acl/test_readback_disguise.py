"""A SETPV digit repeated on the way in and the same digit lost on the way back.

The controller stores ``172655`` for the ``17265`` sent; its read-back ``1:172655``
loses one ``5`` on the way back and shows ``1:17265``, the waypoint. The read-back
compares the joint line only, so the slot passes for verified and the MOVE runs to
2.47 rad. The read-back's Cartesian line, computed from what the slot holds, shows
it (X is negative). Known open: the test is expected to fail until the read-back is
checked against more than its joint line.
"""

from __future__ import annotations

import asyncio

import pytest
from scorbot_acl import ScorbotDriver

from sim_backend import SimController


@pytest.mark.xfail(strict=True, reason="a read-back compares its joint line only")
async def test_a_digit_repeated_in_and_lost_back_does_not_pass_for_the_waypoint(
    arm: ScorbotDriver, sim: SimController
) -> None:
    await arm.servo(True)
    q = list(arm.calibration.to_radians((17265, 39339, -100386, -36254, 0)))
    sim.garble_next_input(b"SETPV W[11] 1 17265", b"SETPV W[11] 1 172655")
    sim.garble_next(b" 1:172655 ", b" 1:17265 ")
    moves = len(sim.move_log())
    await arm.send_waypoint(q, 0.2)
    await arm.settle()
    assert await asyncio.to_thread(sim.wait_for, lambda s: s.idle, 5.0)
    targets = [target for _, target in sim.move_log()[moves:]]
    assert (172655, 39339, -100386, -36254, 0) not in targets, targets
