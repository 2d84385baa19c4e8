"""The strategy table: the off-line stage's product, read by the live services.

docs/design.md §5 (Contract). A JSON file::

    {"format": "spp-strategy-table/1", "cell": "<cell name>",
     "created_by": "spp epf ... (command line)",
     "entries": [{"problem": "p1|p2|p3", "robot": "r1", "task": "L1->L2" | "*",
                  "v2": [0, 0.64, 1, 1, 0], "local_direction": 1, "p_fault": 0.0,
                  "ci90": [0.0, 0.012], "ci_method": "wilson|clopper-pearson|normal",
                  "n": 300, "method": "sweep|nelder-mead|manual", "seed": 1}]}

An entry is the strategy one robot uses in one motion problem, for one task
(``"L1->L2"``: from table L1 to table L2) or for every task (``"*"``), with
the estimated probability of fault ``p_fault`` = r/n of the EPF run that chose
it and its 90 % interval. ``v2`` is the strategy vector (ν, α, β, γ, δ) of
docs/design.md §4 (five finite numbers, not all zero); ``local_direction`` is +1
or −1.

Files are validated strictly (unknown fields refused, no type coercion) and
errors name the entry index and the field. Writes are atomic: the table goes
to a temporary file in the same directory, is flushed to disk and renamed
over the target with ``os.replace``, so an interrupted run (Ctrl-C) leaves
either the old table or the new one, never half of one.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from spp_service.atomic import atomic_path
from spp_service.errors import ConfigError

__all__ = [
    "FORMAT",
    "Method",
    "Problem",
    "StrategyEntry",
    "StrategyTable",
    "default_table_path",
    "dump_table",
    "load_default_table",
    "load_table",
    "lookup",
    "merge_entries",
    "parse_table",
    "task_key",
    "update_table_file",
    "write_table",
]

FORMAT: Literal["spp-strategy-table/1"] = "spp-strategy-table/1"

Problem = Literal["p1", "p2", "p3"]
Method = Literal["sweep", "nelder-mead", "manual"]
CIMethodName = Literal["wilson", "clopper-pearson", "normal"]

_NAME = r"[A-Za-z0-9_.-]+"
#: "L1->L2" (from table L1 to table L2) or "*" (every task).
_TASK_PATTERN = rf"^(\*|{_NAME}->{_NAME})$"

#: "*" (any sub-case) or the peers in the way, sorted and joined by "+": "r2", "r2+r3".
_CASE_PATTERN = rf"^(\*|{_NAME}(\+{_NAME})*)$"

Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class StrategyEntry(BaseModel):
    """One robot's strategy for one motion problem and task (docs/design.md §5)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    problem: Problem = Field(description="motion problem: p1, p2 or p3 (paper Section 2.2.1)")
    robot: str = Field(pattern=rf"^{_NAME}$", description="robot id in the cell, e.g. r1")
    task: str = Field(
        pattern=_TASK_PATTERN, description='"L1->L2" (from table L1 to L2) or "*" (any task)'
    )
    case: str = Field(
        default="*",
        pattern=_CASE_PATTERN,
        description='the peers in the robot\'s way, e.g. "r2" or "r2+r3" '
        '(spp_service.planner.problems), or "*" (any)',
    )
    v2: tuple[float, float, float, float, float] = Field(
        description="strategy vector (nu, alpha, beta, gamma, delta), docs/design.md §4; unitless"
    )
    local_direction: Literal[1, -1] = Field(
        description="default local direction s (docs/design.md §4)"
    )
    p_fault: Probability = Field(description="estimated probability of fault r/n")
    ci90: tuple[Probability, Probability] = Field(description="90 % interval of p_fault")
    ci_method: CIMethodName
    n: int = Field(ge=1, description="number of trials behind p_fault")
    method: Method = Field(description="how the strategy was chosen")
    seed: int = Field(ge=0, description="seed of the run that estimated p_fault")

    @field_validator("v2", "ci90", mode="before")
    @classmethod
    def _list_as_tuple(cls, value: object) -> object:
        # strict mode takes JSON arrays as tuples but Python lists only if converted
        return tuple(value) if isinstance(value, list) else value

    @field_validator("v2")
    @classmethod
    def _v2_finite_not_zero(
        cls, v2: tuple[float, float, float, float, float]
    ) -> tuple[float, float, float, float, float]:
        if not all(math.isfinite(x) for x in v2):
            raise ValueError(f"v2 must be five finite numbers, got {list(v2)}")
        if not any(v2):
            raise ValueError("v2 must not be all zero (it spans no R-subspace)")
        return v2

    @model_validator(mode="after")
    def _ci_ordered(self) -> StrategyEntry:
        low, high = self.ci90
        if low > high:
            raise ValueError(f"ci90 must be ordered (low <= high), got [{low}, {high}]")
        if not low <= self.p_fault <= high:
            raise ValueError(f"ci90 [{low}, {high}] must contain p_fault = {self.p_fault}")
        return self

    @property
    def key(self) -> tuple[str, str, str, str]:
        """(problem, robot, task, case): an entry's identity inside a table."""
        return (self.problem, self.robot, self.task, self.case)


class StrategyTable(BaseModel):
    """A strategy table file (docs/design.md §5); entries have unique (problem, robot, task)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    format: Literal["spp-strategy-table/1"] = FORMAT
    cell: str = Field(min_length=1, description="name of the cell the strategies were made for")
    created_by: str = Field(min_length=1, description="the command line(s) that made the table")
    entries: tuple[StrategyEntry, ...] = ()

    @model_validator(mode="after")
    def _unique_keys(self) -> StrategyTable:
        seen: dict[tuple[str, str, str, str], int] = {}
        for i, entry in enumerate(self.entries):
            if entry.key in seen:
                raise ValueError(
                    f"entries[{i}] repeats entries[{seen[entry.key]}] for "
                    f"problem={entry.problem!r}, robot={entry.robot!r}, task={entry.task!r}"
                    + (f", case={entry.case!r}" if entry.case != "*" else "")
                )
            seen[entry.key] = i
        return self


def task_key(start_table: str, end_table: str) -> str:
    """The ``task`` of an entry for a move from ``start_table`` to ``end_table``."""
    return f"{start_table}->{end_table}"


def _format_errors(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors(include_url=False):
        where = ""
        for item in error["loc"]:
            where += f"[{item}]" if isinstance(item, int) else (f".{item}" if where else str(item))
        value = error.get("input")
        shown = "" if isinstance(value, dict) else f" (got {value!r})"
        parts.append(f"{where or 'table'}: {error['msg']}{shown}")
    return "; ".join(parts)


def parse_table(text: str | bytes, source: str = "<string>") -> StrategyTable:
    """Validate a strategy table from JSON text.

    Raises:
        ConfigError: invalid JSON, or a field that breaks the contract; the
            message names ``source``, the entry index and the field, e.g.
            ``entries[2].v2: ...``.
    """
    try:
        return StrategyTable.model_validate_json(text)
    except ValidationError as exc:
        raise ConfigError(f"strategy table {source}: {_format_errors(exc)}") from exc


def load_table(path: str | Path) -> StrategyTable:
    """Read and validate a strategy table file (see :func:`parse_table`).

    Raises:
        ConfigError: the file cannot be read or is not a valid table.
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"strategy table {str(p)!r} cannot be read: {exc.strerror}") from exc
    return parse_table(text, source=repr(str(p)))


def default_table_path() -> Path:
    """The shipped default table (``spp_service/data/strategies.json``)."""
    return Path(str(resources.files("spp_service.data").joinpath("strategies.json")))


def cell_table_path(cell: str) -> Path:
    """The shipped table of shipped cell ``cell`` (``strategies-<cell>.json``; the
    default table for ``paper-1.1``). The file may not exist: not every cell has one."""
    if cell == "paper-1.1":
        return default_table_path()
    return default_table_path().with_name(f"strategies-{cell}.json")


def load_default_table() -> StrategyTable:
    """Load the shipped default table (made by ``spp epf optimize``; see its ``created_by``)."""
    return load_table(default_table_path())


def lookup(
    table: StrategyTable, problem: str, robot: str, task: str, case: str = "*"
) -> StrategyEntry | None:
    """The entry for (problem, robot, task, case), falling back step by step.

    ``task`` is ``"L1->L2"`` (see :func:`task_key`), ``case`` the sub-case
    (the peers in the robot's way, :func:`spp_service.planner.problems.classify`).
    Preference: this task and case, this task and any case (``"*"``), any
    task and this case, any task and any case. None when none of them is there.
    """
    rank = {(task, case): 0, (task, "*"): 1, ("*", case): 2, ("*", "*"): 3}
    best: tuple[int, StrategyEntry] | None = None
    for entry in table.entries:
        if entry.problem != problem or entry.robot != robot:
            continue
        r = rank.get((entry.task, entry.case))
        if r is not None and (best is None or r < best[0]):
            best = (r, entry)
    return best[1] if best is not None else None


def _join_commands(old: str, new: str) -> str:
    commands = [c.strip() for c in old.split(" && ") if c.strip()]
    if new.strip() and new.strip() not in commands:
        commands.append(new.strip())
    return " && ".join(commands)


def merge_entries(
    table: StrategyTable, entries: Iterable[StrategyEntry], created_by: str | None = None
) -> StrategyTable:
    """A new table: ``entries`` replace those with the same (problem, robot, task), others added.

    Order is kept (replaced entries stay where they were, new ones are
    appended). ``created_by`` is appended to the table's command lines
    (joined by `` && ``) unless it is already there.
    """
    merged = list(table.entries)
    where = {e.key: i for i, e in enumerate(merged)}
    for entry in entries:
        if entry.key in where:
            merged[where[entry.key]] = entry
        else:
            where[entry.key] = len(merged)
            merged.append(entry)
    provenance = (
        table.created_by if created_by is None else _join_commands(table.created_by, created_by)
    )
    return StrategyTable(cell=table.cell, created_by=provenance, entries=tuple(merged))


def dump_table(table: StrategyTable) -> str:
    """The table as strict JSON text (two-space indent, trailing newline)."""
    return json.dumps(table.model_dump(mode="json"), indent=2, allow_nan=False) + "\n"


def write_table(table: StrategyTable, path: str | Path) -> Path:
    """Write ``table`` to ``path`` atomically (temporary file + fsync + ``os.replace``).

    Raises:
        ConfigError: the directory does not exist or cannot be written.
    """
    target = Path(path)
    text = dump_table(table)
    with atomic_path(target, "the strategy table") as tmp, tmp.open("w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    return target


def update_table_file(
    path: str | Path, cell: str, entries: Sequence[StrategyEntry], created_by: str
) -> StrategyTable:
    """Merge ``entries`` into the table at ``path`` (created when absent) and write it atomically.

    Raises:
        ConfigError: the existing file is invalid, or was made for another cell.
    """
    target = Path(path)
    if target.exists():
        table = load_table(target)
        if table.cell != cell:
            raise ConfigError(
                f"strategy table {str(target)!r} is for cell {table.cell!r}, "
                f"not cell={cell!r}; write to another --out"
            )
        table = merge_entries(table, entries, created_by)
    else:
        table = StrategyTable(cell=cell, created_by=created_by, entries=tuple(entries))
    write_table(table, target)
    return table
