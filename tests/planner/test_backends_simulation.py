"""A whole simulation on the compiled scene is the simulation on the numpy reference.

Table III's cell (r1, r2, r3), run in a fresh process on the compiled hot
path (numba, the default scene backend) and in another on the reference
(``SPP_SCENE_BACKEND=numpy``):

- the strategy planner (fold / fold-r2): the same trajectory bit for bit,
  hence the same tasks, ticks, faults and clearances. The compiled step
  builds its candidates with the reference's scalar operations in the same
  order, and its scoring takes the same decisions;
- the potential fields, centralised and per robot: the same ticks, and
  configurations equal to 1e-6 rad, not bit for bit. Their Jacobians are
  forward differences (1e-6 rad), which turn the kinematics' rounding
  (1e-16 m) into 1e-10 in the gradient, and a field's step follows the
  gradient continuously.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from spp_service.sim.simulation import PlannerKind

_RUN = """
import sys
import numpy as np
from spp_service.model.cell import load_cell
from spp_service.planner.subspace import STRATEGIES
from spp_service.sim.simulation import PlannerKind, RobotSpec, SimSpec, run_batch

cell = load_cell("paper-1.1")
out = {}
for planner in sys.argv[2:]:
    if planner == "strategy":
        robots = tuple(
            RobotSpec(r, STRATEGIES["fold" if r == "r1" else "fold-r2"]) for r in ("r1", "r2", "r3")
        )
        kind = PlannerKind.STRATEGY
    else:
        robots = tuple(RobotSpec(r) for r in ("r1", "r2", "r3"))
        kind = PlannerKind(planner)
    spec = SimSpec(
        cell=cell,
        robots=robots,
        tasks_per_robot=3,
        audit=False,
        keep_trajectory=True,
        planner=kind,
    )
    out[planner] = run_batch(spec, 11).trajectory
np.savez(sys.argv[1], **out)
"""

_PLANNERS = (
    "strategy",
    PlannerKind.POTENTIAL_FIELDS_CENTRAL.value,
    PlannerKind.POTENTIAL_FIELDS.value,
)


@pytest.fixture(scope="module")
def trajectories(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, np.ndarray]]:
    """planner -> backend -> trajectory: one process per backend runs every planner."""
    folder = tmp_path_factory.mktemp("backends")
    out: dict[str, dict[str, np.ndarray]] = {planner: {} for planner in _PLANNERS}
    for backend in ("numpy", "numba"):
        path = folder / f"{backend}.npz"
        subprocess.run(
            [sys.executable, "-c", _RUN, str(path), *_PLANNERS],
            env=dict(os.environ, SPP_SCENE_BACKEND=backend),
            check=True,
            timeout=600,
        )
        with np.load(path) as saved:
            for planner in _PLANNERS:
                out[planner][backend] = saved[planner]
    for planner, runs in out.items():
        assert runs["numpy"].shape == runs["numba"].shape, planner
        assert runs["numpy"].shape[0] > 50, planner  # the robots did move for a while
    return out


def test_numba_and_numpy_scenes_give_the_same_simulation(
    trajectories: dict[str, dict[str, np.ndarray]],
) -> None:
    out = trajectories["strategy"]
    np.testing.assert_array_equal(out["numba"], out["numpy"])


@pytest.mark.parametrize(
    "field", [PlannerKind.POTENTIAL_FIELDS_CENTRAL, PlannerKind.POTENTIAL_FIELDS]
)
def test_the_fields_follow_the_reference_to_rounding(
    trajectories: dict[str, dict[str, np.ndarray]], field: PlannerKind
) -> None:
    out = trajectories[field.value]
    np.testing.assert_allclose(out["numba"], out["numpy"], rtol=0, atol=1e-6)
