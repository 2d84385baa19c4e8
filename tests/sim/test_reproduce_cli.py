"""``spp reproduce``: small runs through the real CLI; JSON contract keys; clean traces."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from spp_service.cli.main import main
from spp_service.sim.audit import audit_trace
from spp_service.sim.trace import read_trace

ROW_KEYS = {
    "name",
    "method",
    "tests",
    "success",
    "overlaps",
    "met_fraction",
    "min_clearance_m",
    "within_h_fraction",
    "within_2h_fraction",
}
FIELD_METHODS = ["potential_fields_central", "potential_fields"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict[str, object]]:
    status = main(["reproduce", *argv])
    out = capsys.readouterr().out
    return status, json.loads(out)


def test_table2_json_contract(capsys: pytest.CaptureFixture[str]) -> None:
    status, doc = _run(capsys, "table2", "--tasks", "3", "--json", "--seed", "4", "--workers", "1")
    assert status == 0
    assert {"seed", "wall_s", "rows", "angles", "start"} <= set(doc)
    assert doc["seed"] == 4
    assert doc["angles"] == "relative" and doc["start"] == "staggered"
    rows = doc["rows"]
    assert isinstance(rows, list) and len(rows) == 6
    assert [r["method"] for r in rows] == ["strategy"] * 4 + FIELD_METHODS
    for row in rows:
        assert set(row) >= ROW_KEYS
        assert row["tests"] == 3
        assert 0.0 <= row["within_h_fraction"] <= row["within_2h_fraction"] <= 1.0
        assert 0 <= row["success"] <= 3
        if row["method"] == "strategy":
            assert row["overlaps"] == 0
        assert 0.0 <= row["met_fraction"] <= 1.0
        assert [r["id"] for r in row["robots"]] == ["r1", "r2"]


def test_table3_json_and_traces_audit_clean(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    trace = tmp_path / "t3.jsonl"
    status, doc = _run(
        capsys, "table3", "--tasks", "3", "--json", "--trace", str(trace), "--workers", "2"
    )
    assert status == 0
    rows = doc["rows"]
    assert isinstance(rows, list)
    assert [r["method"] for r in rows] == ["strategy", *FIELD_METHODS]
    strategy = rows[0]
    assert set(strategy) >= ROW_KEYS
    assert strategy["overlaps"] == 0
    assert strategy["trace"] == str(trace)
    # the trace on disk, audited on its own, agrees with the row
    report = audit_trace(read_trace(trace))
    assert report.overlaps == 0 and report.uncertified == 0
    assert report.min_robot_distance_m == pytest.approx(strategy["min_clearance_m"])
    assert Path(rows[1]["trace"]).exists()
    assert Path(rows[2]["trace"]).exists()


def test_absolute_angles_reach_the_json_and_the_trace_header(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    trace = tmp_path / "abs.jsonl"
    status, doc = _run(
        capsys,
        *("table2", "--tasks", "2", "--json", "--angles", "absolute", "--start", "synchronous"),
        *("--trace", str(trace), "--workers", "1"),
    )
    assert status == 0
    assert doc["angles"] == "absolute" and doc["start"] == "synchronous"
    header = json.loads(trace.read_text().splitlines()[0])
    assert [r["angles"] for r in header["robots"]] == ["absolute", "absolute"]
    # the independent audit reads the convention from the header
    report = audit_trace(read_trace(trace))
    assert report.overlaps == 0 and report.uncertified == 0
    rows = doc["rows"]
    assert isinstance(rows, list)
    assert report.min_robot_distance_m == pytest.approx(rows[0]["min_clearance_m"])


def test_record_holds_every_rows_motion_as_its_trace(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from spp_service.recording.reader import read_trace_any

    trace, record = tmp_path / "t3.jsonl", tmp_path / "t3.mcap"
    status, doc = _run(
        capsys, "table3", "--tasks", "2", "--json", "--no-alone", "--workers", "1",
        "--trace", str(trace), "--record", str(record),
    )  # fmt: skip
    assert status == 0
    rows = doc["rows"]
    assert isinstance(rows, list) and len(rows) == 3
    for i, row in enumerate(rows):
        written = read_trace(row["trace"])
        recorded = read_trace_any(record, row=i)
        assert recorded.header == written.header
        assert recorded.q.shape == written.q.shape
        assert (recorded.q == written.q).all()


def test_bad_flags_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "table2", "--tasks", "0"]) == 2
    assert "--tasks" in capsys.readouterr().err
    assert main(["reproduce", "table2", "--pf-sweep"]) == 2


def test_tables_run_on_two_forked_workers_unless_told(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import spp_service.cli.reproduce as reproduce

    asked: list[tuple[int, str]] = []
    real = reproduce.open_executor

    def recording(workers: int, start_method: str) -> object:
        asked.append((workers, start_method))
        return real(workers=1)  # the count asked for is what is under test, not the pool

    monkeypatch.setattr(reproduce, "open_executor", recording)
    monkeypatch.setattr(reproduce.os, "cpu_count", lambda: 4)
    status, _ = _run(capsys, "table2", "--tasks", "1", "--json", "--rows", "strategy")
    assert status == 0
    status, _ = _run(capsys, "table3", "--tasks", "1", "--json", "--workers", "1")
    assert status == 0
    method = reproduce.fork_if_available()  # "fork" unless this process runs threads
    assert asked == [(2, method), (1, method)]
    monkeypatch.setattr(reproduce.os, "cpu_count", lambda: 1)
    assert reproduce.default_workers() == 1


def test_forked_rows_give_the_rows_run_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    args = ("table3", "--tasks", "2", "--field-tasks", "2", "--json")
    status, inline = _run(capsys, *args, "--workers", "1")
    assert status == 0
    status, forked = _run(capsys, *args, "--workers", "2")
    assert status == 0

    def without_times(doc: object) -> object:
        if isinstance(doc, dict):
            return {k: without_times(v) for k, v in doc.items() if k not in ("wall_s", "workers")}
        if isinstance(doc, list):
            return [without_times(v) for v in doc]
        return doc

    assert without_times(forked) == without_times(inline)
