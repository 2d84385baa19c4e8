"""The audit's compiled segment-box distance against its numpy routine, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spp_service.model.cell import load_cell
from spp_service.sim import audit
from spp_service.sim.audit import _compiled_box_distance, _local_box_distance
from spp_service.sim.simulation import run_batch
from spp_service.sim.tables import table3_rows


def test_the_compiled_box_distance_is_the_numpy_routines_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    half = np.array([0.3, 0.2, 0.4])
    for _ in range(20):
        a = rng.normal(0.0, 0.6, (2048, 3))
        b = rng.normal(0.0, 0.3, (2048, 3))
        b[rng.random((2048, 3)) < 0.05] = 0.0  # segments that do not move along an axis
        a[rng.random((2048, 3)) < 0.02] = 0.3  # starts on a face plane
        want = _local_box_distance(a, b, half)
        got = np.empty(2048)
        _compiled_box_distance(a, b, half, got)
        assert (want == 0.0).any() and (want > 0.0).any()
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


@pytest.mark.parametrize("row", [0, 1], ids=["strategy", "central"])
def test_a_rows_audit_is_the_same_with_the_compiled_distance(
    row: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = dataclasses.replace(table3_rows(load_cell("paper-1.1"), 8)[row].spec)
    fast = run_batch(spec, 3).audit
    monkeypatch.setattr(audit, "COMPILED_BOX_DISTANCE", False)
    slow = run_batch(spec, 3).audit
    assert fast is not None and slow is not None
    assert fast == slow
    assert float(fast.min_box_distance_m).hex() == float(slow.min_box_distance_m).hex()
    assert float(fast.min_lower_bound_m).hex() == float(slow.min_lower_bound_m).hex()
