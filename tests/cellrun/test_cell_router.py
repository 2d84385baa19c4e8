"""``spp cell --router``: the cell through ``spp router``, services and runner its clients."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from spp_service.cellrun import layout as lay
from spp_service.cellrun.process import CellProcess
from spp_service.cellrun.runner import ROUTER_READY

pytestmark = pytest.mark.timeout(600)


def test_a_service_behind_the_router_is_a_client_with_one_link(tmp_path: Path) -> None:
    files = lay.RobotFiles("r1", tmp_path / "r1")
    config = lay.service_config(
        "r1", "lab", "paper-1.1", files, "", ["tcp/127.0.0.1:7999"], mode="client"
    )
    assert config.zenoh.mode == "client"
    assert list(config.zenoh.listen) == []
    assert list(config.zenoh.connect) == ["tcp/127.0.0.1:7999"]
    peer = lay.service_config("r1", "lab", "paper-1.1", files, "tcp/127.0.0.1:7998", [])
    assert peer.zenoh.mode == "peer" and list(peer.zenoh.listen) == ["tcp/127.0.0.1:7998"]


def test_the_runner_waits_for_the_routers_own_ready_line() -> None:
    from spp_service.cli.router import READY_PREFIX

    assert ROUTER_READY == READY_PREFIX


def test_a_job_is_done_through_the_router_with_the_cells_pki(
    start_cell: Callable[..., CellProcess], endpoint: str
) -> None:
    cell = start_cell(
        "--robots", "1", "--jobs", "1", "--router", "--listen",
        endpoint.replace("tcp/", "tls/"), "--json", "--quiet",
    )  # fmt: skip
    status, out = cell.finish(300)
    assert status == 0, cell.stderr_lines[-20:]
    summary = json.loads(out)
    assert summary["jobs"]["done"] == 1 and summary["jobs"]["failed"] == 0


@pytest.mark.slow
def test_ring8_through_the_router_does_every_job_without_an_overlap(
    start_cell: Callable[..., CellProcess], endpoint: str, tmp_path: Path
) -> None:
    trace = tmp_path / "r8.jsonl"
    cell = start_cell(
        "--layout", "ring-8", "--robots", "8", "--jobs", "2", "--router",
        "--listen", endpoint.replace("tcp/", "tls/"), "--trace", str(trace), "--json",
        "--quiet",
    )  # fmt: skip
    status, out = cell.finish(560)
    assert status == 0, cell.stderr_lines[-20:]
    summary = json.loads(out)
    jobs = summary["jobs"]
    assert jobs["total"] == 16 and jobs["done"] == 16 and jobs["failed"] == 0
    assert all(r["done"] == 2 for r in jobs["per_robot"].values())
    assert summary["overlaps"] == 0
    audit = summary["trace_audit"]
    assert audit["overlaps"] == 0 and audit["uncertified"] == 0 and audit["intervals"] > 0
