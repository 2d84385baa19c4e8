"""Which strategy a robot uses for a motion problem (docs/design.md §5; paper Section 2.2.3).

The live service asks, at the start of every leg, for the strategy of
(problem, robot, task, case), task being ``"<from table>-><to table>"`` (or
``"*->L2"`` before the robot has been at any table) and case the peers in
its way (:func:`spp_service.planner.problems.classify`). Answers come from
a strategy table (``spp-strategy-table/1``,
:mod:`spp_service.planner.strategy_table`, made off-line by ``spp epf``):
the one the config names, else the shipped default table when the package
has one; the table's own fallback is the robot's ``"*"`` entry.

Where the table has no entry, the service uses the paper's choices
(:data:`PAPER_DEFAULTS`): go-up for Problem 1 (Fig. 4: the best a lie in
0.5–1.5 rad, the go-up family), and for the crossing problems the
strategies of Table III (fold for r1, fold-r2 for the others).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from spp_service.planner.strategy_table import (
    StrategyEntry,
    StrategyTable,
    cell_table_path,
    default_table_path,
    load_table,
    lookup,
)
from spp_service.planner.subspace import STRATEGIES, Strategy
from spp_service.wire.messages import Problem

#: (problem, robot or "*") -> strategy name, the paper's choices (Fig. 4, Table III).
PAPER_DEFAULTS: Mapping[tuple[Problem, str], str] = {
    (Problem.P1, "*"): "go-up",
    (Problem.P2, "r1"): "fold",
    (Problem.P2, "*"): "fold-r2",
    (Problem.P3, "r1"): "fold",
    (Problem.P3, "*"): "fold-r2",
}


def strategy_of(entry: StrategyEntry) -> Strategy:
    """The entry as a planner Strategy, named after the shipped one it equals (else "custom")."""
    for strategy in STRATEGIES.values():
        if strategy.local_direction == entry.local_direction and all(
            abs(a - b) < 1e-9 for a, b in zip(strategy.v2, entry.v2, strict=True)
        ):
            return strategy
    return Strategy(name="custom", v2=tuple(entry.v2), local_direction=entry.local_direction)


@dataclass(frozen=True)
class StrategyChooser:
    """Strategy lookup: the table's entry (exact task, else "*"), else the paper's choice."""

    table: StrategyTable | None
    source: str

    def __call__(self, problem: Problem, robot: str, task: str, case: str = "*") -> Strategy:
        if self.table is not None:
            entry = lookup(self.table, str(problem), robot, task, case)
            if entry is not None:
                return strategy_of(entry)
        name = PAPER_DEFAULTS.get((problem, robot)) or PAPER_DEFAULTS[(problem, "*")]
        return STRATEGIES[name]


def load_chooser(path: str | Path | None, cell: str = "paper-1.1") -> StrategyChooser:
    """The chooser of a config's ``planner.strategy_table`` for cell ``cell`` (its name).

    None: the table shipped for that cell if the package has one
    (``strategies-<cell>.json``), else the shipped default table, else the
    paper's choices only. Raises ConfigError (from the table loader) naming
    the file, entry and field when a table is unreadable or malformed.
    """
    if path is not None:
        return StrategyChooser(load_table(path), f"strategy table {str(path)!r}")
    own = cell_table_path(cell)
    if cell != "paper-1.1" and own.is_file():
        return StrategyChooser(load_table(own), f"shipped strategy table {str(own)!r}")
    default = default_table_path()
    if default.is_file():
        return StrategyChooser(load_table(default), f"shipped strategy table {str(default)!r}")
    return StrategyChooser(None, "paper defaults (Fig. 4, Table III)")
