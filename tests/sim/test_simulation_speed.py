"""The simulator's compiled tick against the recorded outcomes of the Python tick.

``fixtures/table3_reference.json`` was written by ``fixtures/record_table3.py``
from the simulator as it was before its strategy tick was compiled (every
decision through ``Scene``, ``plan_step`` and the capsules in Python): Table
III, 12 tasks per robot, seeds 1 to 3, every row. The compiled tick must give
the same task records, overlaps, smallest distance, trajectory (SHA-256 of its
bytes) and per-tick q of r1's first tasks, bit for bit. The Python tick, kept
as the reference for the other planners and the numpy scenes, is held to the
same fixture on the strategy row.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path
from typing import Any

import pytest

from spp_service.model.cell import load_cell
from spp_service.sim import simulation
from spp_service.sim.simulation import run_batch
from spp_service.sim.tables import table3_rows

_HERE = Path(__file__).parent / "fixtures"
_spec = importlib.util.spec_from_file_location("record_table3", _HERE / "record_table3.py")
assert _spec is not None and _spec.loader is not None
_recorder = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_recorder)


def outcome(result: Any) -> Any:
    """The recorder's form of a result, through JSON as the fixture went (tuples as lists)."""
    return json.loads(json.dumps(_recorder.outcome(result)))


FIXTURE = json.loads((_HERE / "table3_reference.json").read_text())
SEEDS = sorted(int(s) for s in FIXTURE["seeds"])


def _rows() -> list[Any]:
    return table3_rows(load_cell(FIXTURE["cell"]), FIXTURE["tasks_per_robot"])


@pytest.mark.parametrize("seed", SEEDS)
def test_every_table3_row_matches_the_recorded_outcome_bit_for_bit(seed: int) -> None:
    recorded = FIXTURE["seeds"][str(seed)]
    rows = _rows()
    assert [r.name for r in rows] == [r["name"] for r in recorded]
    for row, want in zip(rows, recorded, strict=True):
        got = outcome(run_batch(dataclasses.replace(row.spec, keep_trajectory=True), seed))
        assert got == {k: v for k, v in want.items() if k != "name"}, row.name


def test_the_strategy_row_takes_the_compiled_tick_and_the_fields_do_not(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[str] = []
    fused, reference = simulation._run_compiled, simulation._run_reference

    def counted_fused(*args: Any) -> int:
        calls.append("fused")
        return fused(*args)

    def counted_reference(*args: Any) -> int:
        calls.append("reference")
        return reference(*args)

    monkeypatch.setattr(simulation, "_run_compiled", counted_fused)
    monkeypatch.setattr(simulation, "_run_reference", counted_reference)
    for row in _rows():
        run_batch(dataclasses.replace(row.spec, tasks_per_robot=1, audit=False), 1)
    assert calls == ["fused", "reference", "reference"]


def test_the_reference_tick_still_matches_the_recorded_strategy_row(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(simulation, "_fused", lambda *a: False)
    seed = SEEDS[0]
    row = _rows()[0]
    got = outcome(run_batch(dataclasses.replace(row.spec, keep_trajectory=True), seed))
    want = FIXTURE["seeds"][str(seed)][0]
    assert got == {k: v for k, v in want.items() if k != "name"}


@pytest.mark.parametrize(
    "change",
    [
        {"start": simulation.StartMode.SYNCHRONOUS},
        {"prune": False},
        {"robots": None},  # r1 and r2 alone (Problem 2's pair)
    ],
    ids=["synchronous", "unpruned", "two-robots"],
)
def test_the_compiled_tick_equals_the_python_tick_beyond_the_fixture(
    change: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = dataclasses.replace(_rows()[0].spec, tasks_per_robot=6, keep_trajectory=True)
    if "robots" in change:
        change = {"robots": spec.robots[:2]}
    spec = dataclasses.replace(spec, **change)
    fused = outcome(run_batch(spec, 11))
    monkeypatch.setattr(simulation, "_fused", lambda *a: False)
    assert fused == outcome(run_batch(spec, 11))


@pytest.mark.parametrize("seed", SEEDS)
def test_the_compiled_loop_equals_the_python_loop_around_the_compiled_tick(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 40 tasks per robot: beyond the orders drawn at a time and the first trajectory buffer
    monkeypatch.setattr(simulation, "_ORDERS_AHEAD", 97)
    spec = dataclasses.replace(_rows()[0].spec, tasks_per_robot=40, keep_trajectory=True)
    fast = run_batch(spec, seed)
    monkeypatch.setattr(simulation, "COMPILED_LOOP", False)
    slow = run_batch(spec, seed)
    assert fast.ticks > 97 and fast.tasks == slow.tasks and fast.audit == slow.audit
    assert fast.trajectory is not None and slow.trajectory is not None
    assert fast.trajectory.tobytes() == slow.trajectory.tobytes()
