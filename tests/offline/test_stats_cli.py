"""``spp epf nmin``: the eq. 11 value on stdout, errors on stderr."""

from __future__ import annotations

import argparse
import json

import pytest

from spp_service.cli import epf_stats
from spp_service.cli.common import configure_logging


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="spp epf")
    epf_stats.register(parser.add_subparsers(dest="epf_command", required=True))
    args = parser.parse_args(argv)
    status: int = args.func(args)
    return status


NMIN = ["nmin", "--p0", "0.5", "--pa", "0.45", "--alpha", "0.3", "--beta", "0.3"]


def test_nmin_json_is_the_contract(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run([*NMIN, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_min"] == pytest.approx(109.4477, abs=1e-4)
    assert out["n_min_ceil"] == 110


def test_nmin_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(NMIN) == 0
    assert "N_min = 109.4" in capsys.readouterr().out


def test_nmin_bad_parameter_is_named_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["nmin", "--p0", "0.5", "--pa", "0.45", "--alpha", "1.3", "--beta", "0.3"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "alpha must be in the open interval (0, 1), got 1.3" in captured.err


def test_optimize_refuses_robots_that_make_no_problem_2(
    capsys: pytest.CaptureFixture[str], tmp_path: object
) -> None:
    out = f"{tmp_path}/table.json"
    argv = ["optimize", "--cell", "line-6", "--problem", "2", "--robots", "r1,r6", "--out", out]
    assert _run([*argv, "--workers", "1"]) == 2
    assert "interact" in capsys.readouterr().err


def test_optimize_moves_the_named_robots_of_a_cell_of_six(
    capsys: pytest.CaptureFixture[str], tmp_path: object
) -> None:
    configure_logging()  # as spp's main does: logs on stderr, results on stdout
    out = f"{tmp_path}/table.json"
    argv = ["optimize", "--cell", "line-6", "--problem", "2", "--robots", "r1,r4"]
    argv += ["--tasks", "2", "--batch-tasks", "2", "--manual", "--finished", "rest"]
    assert _run([*argv, "--out", out, "--workers", "1", "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["robots"] == ["r1", "r4"]
    assert [e["robot"] for e in document["entries"]] == ["r1", "r4"]
    assert "--robots r1,r4" in document["created_by"]
    assert "--finished rest" in document["created_by"]
