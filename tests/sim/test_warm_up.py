"""The simulator's kernels are part of the warm-up (``spp warm-up``, the Makefile's step)."""

from __future__ import annotations

import pytest

from spp_service.service.warmup import PARTS, warm_part
from spp_service.sim import compiled_field, compiled_fields, compiled_loop, compiled_tick


def test_the_simulator_part_leaves_every_simulator_kernel_compiled() -> None:
    warm_part("simulator")
    kernels = (
        compiled_loop.run_ticks,
        compiled_tick.decide,
        compiled_field.motion_clear,
        compiled_fields.field_step,
        compiled_fields.run_field_ticks,
        compiled_fields.free_run,
    )
    assert [k for k in kernels if not k.signatures] == []  # type: ignore[attr-defined]


def test_an_unknown_part_is_refused() -> None:
    assert "simulator" in PARTS
    with pytest.raises(ValueError, match="simulator"):
        warm_part("sim")
