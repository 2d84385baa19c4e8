"""The potential fields' compiled motion test against its numpy reference, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.model.scene import Scene
from spp_service.sim import potential_fields
from spp_service.sim.field_time import alone_outcomes
from spp_service.sim.potential_fields import _motion_clear, _motion_clear_numpy
from spp_service.sim.simulation import run_batch
from spp_service.sim.tables import table3_rows

CELL = load_cell("paper-1.1")


def _scene(robot_id: str) -> Scene:
    return Scene.in_cell(CELL, robot_id, boxes=tuple(CELL.boxes()))


def test_the_compiled_motion_test_agrees_with_numpy_on_random_motions() -> None:
    rng = np.random.default_rng(5)
    lower = np.asarray(CELL.robot.lower_rad)
    upper = np.asarray(CELL.robot.upper_rad)
    answers = {True: 0, False: 0}
    for robot_id in ("r1", "r2", "r3"):
        scene = _scene(robot_id)
        assert scene.compiled and scene.boxes
        spot = CELL.spot(robot_id, CELL.placement(robot_id).tables[0])
        for _ in range(400):
            # near a spot (the tool just above a table) and beyond the joint limits at times
            q = spot + rng.normal(0.0, 0.08, 5)
            q_next = q + rng.normal(0.0, 0.05, 5)
            if rng.random() < 0.05:
                q_next[rng.integers(5)] = (upper if rng.random() < 0.5 else lower)[0] * 1.5
            want = _motion_clear_numpy(scene, q, q_next)
            assert _motion_clear(scene, q, q_next) is want
            answers[want] += 1
    assert min(answers.values()) > 50  # both answers are exercised


@pytest.mark.parametrize("row", [1, 2], ids=["central", "per-robot"])
def test_the_field_rows_and_their_alone_runs_are_the_same_with_the_compiled_test(
    row: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = dataclasses.replace(table3_rows(CELL, 6)[row].spec, keep_trajectory=True)
    fast = run_batch(spec, 2), alone_outcomes(spec, 2)
    monkeypatch.setattr(potential_fields, "COMPILED_MOTION_TEST", False)
    slow = run_batch(spec, 2), alone_outcomes(spec, 2)
    assert fast[0] == slow[0]
    assert fast[0].trajectory is not None and slow[0].trajectory is not None
    assert fast[0].trajectory.tobytes() == slow[0].trajectory.tobytes()
    assert fast[1] == slow[1]
