"""The live check of the strategy table's certificate (docs/design.md §5, §8).

The EPF stage certifies, per strategy-table entry, a fault probability
``p_fault`` with a 90 % interval ``ci90`` from simulated tasks. The live
service runs the same fault rule (:mod:`spp_service.sim.fault_rule`), so
its own tasks are fresh trials of the same quantity. This module counts
them per strategy (per table entry actually used: problem, robot, task
pattern, strategy) and reports, beside the certified numbers, the running
fault rate and its 90 % Wilson interval (whatever method the entry was
certified with: a robot PC has no scipy, :mod:`spp_service.intervals`).
It flags a *breach* when the live interval lies wholly above the certified
one: the robot faults more often than the table promised, beyond what
chance explains at that level on both sides.

Pure bookkeeping: no I/O, no clock. One instance per service, fed by
:class:`spp_service.service.motion.MotionPlanner` at the end of every leg.
"""

from __future__ import annotations

from dataclasses import dataclass

from spp_service.intervals import DEFAULT_LEVEL, wilson_interval
from spp_service.planner.strategy_table import StrategyEntry, StrategyTable, lookup
from spp_service.planner.subspace import Strategy
from spp_service.service.strategies import StrategyChooser
from spp_service.wire.messages import CertificateRow, Problem

__all__ = ["LiveCertificate"]


@dataclass
class _Count:
    """Tasks and faults of one strategy, and what the table certified for it."""

    problem: str
    robot: str
    task: str
    strategy: str
    certified: StrategyEntry | None
    tasks: int = 0
    faults: int = 0
    breached: bool = False


class LiveCertificate:
    """Per-strategy task and fault counts against the certified p_fault (module docstring).

    ``table`` is the strategy table the service plans with (None: the
    paper's defaults only, which certify nothing; the counts are still kept).
    """

    def __init__(self, table: StrategyTable | None, level: float = DEFAULT_LEVEL) -> None:
        self.table = table
        self.level = level
        self._counts: dict[tuple[str, str, str, str, str], _Count] = {}

    @classmethod
    def for_lookup(cls, chooser: object) -> LiveCertificate:
        """The certificate of a service's strategy lookup (its table when it has one)."""
        table = chooser.table if isinstance(chooser, StrategyChooser) else None
        return cls(table)

    def record(
        self,
        problem: Problem,
        robot: str,
        task: str,
        strategy: Strategy,
        faulted: bool,
        case: str = "*",
    ) -> str | None:
        """Count one finished task; the breach message when this task starts a breach, else None.

        ``task`` is "<from>-><to>"; ``faulted``: the task had any fault
        (the fault rule's causes, or given up at its deadline); ``case``: the
        leg's sub-case (the table's entry for it is the certificate).
        """
        entry = (
            lookup(self.table, str(problem), robot, task, case) if self.table is not None else None
        )
        pattern = entry.task if entry is not None else "*"
        # one count per table entry: entries of one task differ by their sub-case
        key = (str(problem), robot, pattern, strategy.name, entry.case if entry else "*")
        count = self._counts.get(key)
        if count is None:
            count = _Count(str(problem), robot, pattern, strategy.name, entry)
            self._counts[key] = count
        count.tasks += 1
        count.faults += int(faulted)
        was = count.breached
        count.breached = self._breach(count)
        if count.breached and not was:
            row = self._row(count)
            return (
                f"live fault rate of {strategy.name} on {problem} {robot} {pattern}: "
                f"{count.faults}/{count.tasks}, 90 % interval [{row.ci90[0]:.3f}, "
                f"{row.ci90[1]:.3f}] lies above the certified p_fault={row.certified_p_fault} "
                f"interval {list(row.certified_ci90 or ())}"
            )
        return None

    def _breach(self, count: _Count) -> bool:
        if count.certified is None:
            return False
        low, _ = wilson_interval(count.faults, count.tasks, self.level)
        return bool(low > count.certified.ci90[1])

    def _row(self, count: _Count) -> CertificateRow:
        low, high = wilson_interval(count.faults, count.tasks, self.level)
        cert = count.certified
        return CertificateRow(
            problem=count.problem,
            robot=count.robot,
            task=count.task,
            strategy=count.strategy,
            tasks=count.tasks,
            faults=count.faults,
            rate=count.faults / count.tasks,
            ci90=(low, high),
            certified_p_fault=cert.p_fault if cert is not None else None,
            certified_ci90=cert.ci90 if cert is not None else None,
            certified_n=cert.n if cert is not None else None,
            breach=count.breached,
        )

    def report(self) -> tuple[CertificateRow, ...]:
        """One row per strategy used so far, in first-use order."""
        return tuple(self._row(c) for c in self._counts.values())
