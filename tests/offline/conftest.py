"""Shared scenes and executors of the off-line tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest

from spp_service.model.geometry import Capsules
from spp_service.offline.problem1 import Problem1


def _wall(problem: Problem1) -> Capsules:
    """A wall in the vertical plane of the ray from A's base towards the cell's centre.

    Vertical capsules from the floor to above A's reach, from 0.3 m out along
    the ray to beyond A's reach, and a horizontal bar over A's waist axis
    (0.63 m high, clear of A's base by more than h). With the waist at 0
    every posture of A's arm lies in that plane and meets the wall or the
    bar, and the waist (±150°) cannot go round the back: no path from one
    side table to the other.
    """
    place = problem.cell.placement(problem.a_id)
    base = np.asarray(place.base_m, dtype=np.float64)
    heading = np.array([np.cos(place.yaw_rad), np.sin(place.yaw_rad), 0.0])
    radii = np.arange(0.30, 1.05, 0.04)
    starts = base + radii[:, None] * heading
    ends = starts + np.array([0.0, 0.0, 1.6])
    bar_z = np.array([0.0, 0.0, 0.63])
    bar = (base + bar_z - 0.45 * heading, base + bar_z + 0.30 * heading)
    return Capsules(
        np.vstack([starts, bar[0]]), np.vstack([ends, bar[1]]), np.full(radii.size + 1, 0.05)
    )


@pytest.fixture
def wall() -> Callable[[Problem1], Capsules]:
    """The walled-off scene builder: no path for robot A from one table to the other."""
    return _wall


@pytest.fixture(scope="module")
def dask_scheduler() -> Iterator[str]:
    """The address of one Dask cluster shared by a test file's tests.

    A ``LocalCluster`` of two single-threaded worker processes on loopback,
    dashboard off: starting one costs seconds, and the tests only need a
    scheduler to connect to (``open_executor(dask=address)``). The path where
    the executor owns its cluster (``dask="local"``) has a test of its own.
    Per module, not per session: an idle cluster's heartbeats cost a few
    percent of a core per process, for as long as it lives.
    """
    from distributed import LocalCluster

    with LocalCluster(  # type: ignore[no-untyped-call]
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        scheduler_kwargs={"dashboard": False},
    ) as cluster:
        yield str(cluster.scheduler_address)
