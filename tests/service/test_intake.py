"""Job intake rules on a real journal (no Zenoh)."""

from __future__ import annotations

import json
from pathlib import Path

from spp_service.service.intake import take_job
from spp_service.service.journal import Journal

TABLES = ("L1", "L2")


def _req(**doc: object) -> bytes:
    return json.dumps(doc).encode()


def test_accept_retry_conflict_and_queue_full(tmp_path: Path) -> None:
    with Journal(tmp_path) as journal:
        first = take_job(_req(job_id="a", pick="L1", place="L2"), "r1", TABLES, journal, 2)
        assert first.ok and first.new_job is not None and first.queued == 0
        assert json.loads(first.payload) == {
            "accepted": True,
            "job_id": "a",
            "queued": 0,
            "status": "queued",
        }
        retry = take_job(_req(job_id="a", pick="L1", place="L2"), "r1", TABLES, journal, 2)
        assert retry.ok and retry.new_job is None
        clash = take_job(_req(job_id="a", pick="L2", place="L1"), "r1", TABLES, journal, 2)
        assert not clash.ok and json.loads(clash.payload)["error"] == "conflict"
        auto = take_job(_req(pick="L2", place="L1"), "r1", TABLES, journal, 2)
        assert auto.ok and auto.queued == 1
        assert auto.new_job is not None and auto.new_job.job_id.startswith("r1-")
        full = take_job(_req(pick="L2", place="L1"), "r1", TABLES, journal, 2)
        assert not full.ok and json.loads(full.payload)["error"] == "queue_full"
        # a retry of a known job is still answered when the queue is full
        assert take_job(_req(job_id="a", pick="L1", place="L2"), "r1", TABLES, journal, 2).ok


def test_unknown_table_names_the_field_and_the_served_tables(tmp_path: Path) -> None:
    with Journal(tmp_path) as journal:
        result = take_job(_req(pick="L1", place="L3"), "r1", TABLES, journal)
        reply = json.loads(result.payload)
        assert not result.ok and reply["error"] == "unknown_table"
        assert reply["detail"] == "place = 'L3': robot r1 serves tables L1, L2"
        assert journal.unfinished() == []
