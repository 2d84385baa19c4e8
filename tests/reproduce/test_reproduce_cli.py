"""``spp reproduce cell`` and ``spp reproduce alone`` from the command line."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

from spp_service.cli.main import main


def _run(argv: list[str]) -> tuple[int, dict[str, Any]]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = main(argv)
    return status, (json.loads(buf.getvalue()) if status == 0 else {})


def test_the_six_arm_cell_runs_with_its_shipped_table() -> None:
    status, doc = _run(
        [
            "reproduce", "cell", "--cell", "line-6", "--tasks", "1", "--no-pairs",
            "--workers", "1", "--json", "--quiet",
        ]
    )  # fmt: skip
    assert status == 0
    assert doc["cell"] == "line-6" and Path(doc["strategy_table"]).name == "strategies-line-6.json"
    whole = doc["rows"][0]
    assert whole["tests"] == 1 and whole["overlaps"] == 0
    choices = {c["robot"]: c for c in whole["choices"]}
    assert sorted(choices) == ["r1", "r2", "r3", "r4", "r5", "r6"]
    assert choices["r2"]["problem"] == "p3" and choices["r2"]["case"] == "r1+r3+r5"


def test_the_finished_robots_rest_by_default_and_stay_when_asked() -> None:
    argv = ["reproduce", "cell", "--cell", "line-6", "--tasks", "1", "--no-pairs"]
    argv += ["--workers", "1", "--json", "--quiet"]
    status, rest = _run(argv)
    assert status == 0 and rest["finished"] == "rest"
    status, stay = _run([*argv, "--finished", "stay"])
    assert status == 0 and stay["finished"] == "stay"
    # the same one task each; resting adds the legs to the rest posture
    assert [r["robot_tasks"] for r in rest["rows"]] == [6, 6]
    assert all(a["ticks"] > b["ticks"] for a, b in zip(rest["rows"], stay["rows"], strict=True))


def test_a_cell_without_a_table_is_refused(tmp_path: Path) -> None:
    status, _ = _run(["reproduce", "cell", "--cell", "ring-8", "--tasks", "1", "--json", "--quiet"])
    assert status == 2


def test_alone_prints_the_counts_and_every_miss() -> None:
    status, doc = _run(
        ["reproduce", "alone", "--of", "table2", "--tasks", "1", "--seed", "3", "--json"]
    )
    assert status == 0
    assert doc["robot_tasks"] == 2 and doc["well"] == "elbow-wrist-tip"  # the default
    assert doc["ok"] + sum(doc["causes"].values()) == doc["robot_tasks"]
    assert len(doc["missed"]) == doc["robot_tasks"] - doc["ok"]
