"""In a ring of eight, a robot waits only for the peers that can reach its workspace."""

from __future__ import annotations

from pathlib import Path

import pytest

from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service.build import load_parts
from spp_service.service.config import parse_config
from spp_service.service.motion import StrategyLookup
from spp_service.wire import messages as m
from tests.service.test_controller import PERIOD_S, Rig, make_rig


@pytest.fixture(scope="module")
def ring(tmp_path_factory: pytest.TempPathFactory) -> tuple[Cell, StrategyLookup, StepParams]:
    config = parse_config(
        {
            "robot": "r1",
            "state_dir": str(tmp_path_factory.mktemp("ring")),
            "cell": {"name": "t", "layout": "ring-8"},
            "serial": {"port": "/dev/null", "baud": 115200},
            "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:1"]},
            "tick": {"period_s": PERIOD_S},
        }
    )
    return load_parts(config)


def _moving_with(rig: Rig, alive: str) -> None:
    rig.run(rig.ctl.liveliness(alive, True, rig.now))  # alive, and no state since
    rig.tick(12)  # longer than the stale limit (10 ticks)
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.tick(20)


def test_a_silent_robot_across_the_ring_holds_nobody(
    ring: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path
) -> None:
    rig = make_rig(ring, tmp_path)
    assert rig.ctl.planner.neighbours == ("r2", "r8")
    _moving_with(rig, "r5")
    assert rig.sent, "r1 held for a robot that cannot reach it"
    assert m.Mode.MOVING in {s.mode for s in rig.states}
    assert rig.ctl.stats.peer_holds == 0


def test_a_silent_neighbour_holds_the_robot(
    ring: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path
) -> None:
    rig = make_rig(ring, tmp_path)
    _moving_with(rig, "r2")
    assert not rig.sent
    assert rig.states[-1].mode is m.Mode.HOLDING
    assert rig.ctl.stats.peer_holds > 0
