"""The live certificate on a real run: the controller on a fake clock with the shipped table.

Robot r1 runs a job L2 -> L1 from L1 with the shipped strategy table
(``load_parts``). Alone in the cell each leg is Problem 1 with nobody in
the way, planned with the table's fold and done well inside twice its
direct time: the certificate counts the legs and fires nothing. With peer
r2 stopped (idle) with its arm across r1's path to L2, the first leg has
to go around and takes more than twice its direct time (``slow``): one
fault in one task puts the live 90 % Wilson interval of the fold's fault
rate ([0.27, 1]) wholly above the certified one of the table's entry
([0.0025, 0.0155] for 3 faults in 480 situations), so the service emits
``certificate_breach`` once and its status row says ``breach``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from spp_service.planner.strategy_table import load_default_table, lookup
from spp_service.service.certificate import LiveCertificate
from spp_service.service.strategies import strategy_of
from spp_service.wire.messages import Problem
from tests.service.test_controller import Rig, make_rig, parts  # noqa: F401  (fixture)

# r2's arm held across r1's way from L1 to L2 (rad); an idle peer, so r1's legs are
# Problem 1 with r2 stopped in the way
R2_ACROSS = (0.412, 0.237, 0.344, -0.039, 3.071)


def _hold_peer(rig: Rig, q: tuple[float, ...], seq: int) -> None:
    state = {
        "robot": "r2",
        "seq": seq,
        "stamp": rig.wall,
        "q": list(q),
        "q_cmd": list(q),
        "mode": "idle",
    }
    rig.run(rig.ctl.peer_state("r2", json.dumps(state).encode(), rig.now))


def _run_job(rig: Rig, peer: tuple[float, ...] | None) -> dict[str, object]:
    seq = 1
    if peer is not None:
        _hold_peer(rig, peer, seq)
    ok, _reply = rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    assert ok
    for _ in range(2000):
        if "done" in rig.kinds() or "failed" in rig.kinds():
            break
        rig.tick()
        if peer is not None:
            seq += 1
            _hold_peer(rig, peer, seq)
    else:
        raise AssertionError(f"job not finished: {rig.kinds()}")
    ok, status = rig.ask("status", {})
    assert ok
    return status


def test_a_leg_beyond_its_certificate_fires_one_breach_event_and_the_status_row(
    parts: object,  # noqa: F811
    tmp_path: Path,
) -> None:
    rig = make_rig(parts, tmp_path)  # type: ignore[arg-type]
    status = _run_job(rig, R2_ACROSS)
    kinds = rig.kinds()
    assert kinds[-1] == "done", kinds  # a slow leg is a fault of the strategy, not of the job
    faults = [e.detail or "" for e in rig.events if str(e.event) == "strategy_fault"]
    assert any(d.startswith("slow ") and "problem p1" in d for d in faults), faults
    breaches = [e for e in rig.events if str(e.event) == "certificate_breach"]
    assert len(breaches) == 1, kinds
    assert kinds.index("certificate_breach") > kinds.index("strategy_fault")
    entry = lookup(load_default_table(), "p1", "r1", "*->L2")
    assert entry is not None
    detail = breaches[0].detail or ""
    assert "fold" in detail and f"p_fault={entry.p_fault}" in detail, detail
    rows = status["certificate"]
    assert isinstance(rows, list)
    (row,) = [r for r in rows if r["faults"] >= 1]
    assert row["breach"] is True and row["problem"] == "p1" and row["strategy"] == "fold"
    assert row["certified_p_fault"] == entry.p_fault
    assert row["ci90"][0] > row["certified_ci90"][1]  # the live interval lies above


def test_normal_legs_are_counted_and_fire_no_breach(
    parts: object,  # noqa: F811
    tmp_path: Path,
) -> None:
    rig = make_rig(parts, tmp_path)  # type: ignore[arg-type]
    status = _run_job(rig, None)
    kinds = rig.kinds()
    assert kinds[-1] == "done", kinds
    assert "strategy_fault" not in kinds and "certificate_breach" not in kinds, kinds
    rows = status["certificate"]
    assert isinstance(rows, list) and rows
    assert sum(r["tasks"] for r in rows) == 2  # both legs counted, on a certified entry
    assert all(r["faults"] == 0 and r["breach"] is False for r in rows), rows
    assert all(r["certified_p_fault"] is not None for r in rows), rows
    steps = np.linalg.norm(np.diff(np.asarray(rig.sent), axis=0), axis=1)
    assert float(steps.max()) <= rig.ctl.waypoints.delta_rad + 1e-9


def test_each_sub_case_is_counted_against_its_own_entry() -> None:
    table = load_default_table()
    certified = {e.case: e for e in table.entries if (e.problem, e.robot) == ("p1", "r1")}
    assert {"*", "r2", "r3"} <= set(certified)
    live = LiveCertificate(table)
    fold = strategy_of(certified["r2"])
    live.record(Problem.P1, "r1", "L1->L2", fold, False, case="r2")
    live.record(Problem.P1, "r1", "L1->L2", fold, False, case="r3")
    rows = live.report()
    assert len(rows) == 2
    assert {r.certified_n for r in rows} == {certified["r2"].n, certified["r3"].n}
