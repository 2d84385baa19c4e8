"""``spp reproduce alone``: the field's tasks alone in the cell, each missed one with its cause."""

from __future__ import annotations

import pytest

from spp_service.errors import ConfigError
from spp_service.model.cell import load_cell
from spp_service.reproduce_alone import diagnose_alone, summary
from spp_service.sim.field_time import alone_outcomes
from spp_service.sim.simulation import PlannerKind, SimSpec
from spp_service.sim.tables import table2_rows


def _central(tasks: int, angles: str = "absolute") -> SimSpec:
    cell = load_cell("paper-1.1").with_angles(angles)  # type: ignore[arg-type]
    rows = table2_rows(cell, tasks, field_tasks=tasks)
    (row,) = [r for r in rows if r.spec.planner is PlannerKind.POTENTIAL_FIELDS_CENTRAL]
    return row.spec


def test_the_counts_are_the_rows_alone_counts_and_a_miss_is_a_minimum_over_the_back() -> None:
    spec = _central(3)
    tasks = diagnose_alone(spec, 31337)
    row = alone_outcomes(spec, 31337)
    assert [(t.robot_id, t.index, t.ok) for t in tasks] == [
        (o.robot_id, o.index, o.within_line_deadline) for o in row
    ]
    missed = {(t.robot_id, t.index): t for t in tasks if not t.ok}
    assert ("r1", 2) in missed  # the mirror about the waist axis: a minimum of either well
    t = missed[("r1", 2)]
    assert t.cause == "local-minimum" and not t.arrived and t.over_back
    assert 1 in t.at_limits and 3 in t.at_limits  # shoulder and pitch at their limits
    assert t.hand_error_m > 0.1 and t.waist_travel_rad > 2.4
    counts = summary(tasks)
    assert counts["ok"] == sum(o.within_line_deadline for o in row)
    assert counts["causes"] == {"local-minimum": len(missed)}


def test_an_unknown_well_is_refused_and_the_per_robot_field_has_none() -> None:
    spec = _central(1)
    with pytest.raises(ConfigError, match="well must be one of"):
        diagnose_alone(spec, 1, "elbow")
    per_robot = table2_rows(load_cell("paper-1.1"), 1)[-1].spec
    assert per_robot.planner is PlannerKind.POTENTIAL_FIELDS
    assert diagnose_alone(per_robot, 1, "elbow-wrist-tip") == diagnose_alone(per_robot, 1)


@pytest.mark.slow
def test_with_the_elbow_in_the_well_seed_31337_misses_fewer_tasks() -> None:
    spec = _central(50)
    hand = summary(diagnose_alone(spec, 31337, "wrist-tip"))
    elbow = summary(diagnose_alone(spec, 31337))  # the default: elbow, wrist and tool tip
    assert hand["ok"] == 94 and elbow["ok"] == 98
