"""The replay of an MCAP recording without a browser: what each frame and the hello hold.

The recording is a short simulated run written through the cell runner's own
hooks (:mod:`.recorded_run`); the closest points are checked against the
planner's clearance function, which computes the distance by another route.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from spp_service.console.closest import ArmPose, closest_approach, pair_approach
from spp_service.console.replay import TracePlayer
from spp_service.console.scene import Scene
from spp_service.model.cell import load_cell
from spp_service.model.geometry import Capsules, capsule_clearance
from spp_service.model.robot import capsules
from spp_service.sim.simulation import trace_header
from spp_service.sim.trace import write_trace

from .recorded_run import JOBS, ROBOTS, TICK_S, TICKS, record_run


def _arms() -> list[ArmPose]:
    cell = load_cell("paper-1.1")
    return [
        ArmPose(r.id, cell.robot, (r.base_m[0], r.base_m[1], r.base_m[2]), r.yaw_rad)
        for r in cell.robots
    ]


def test_the_closest_points_realise_the_planners_clearance() -> None:
    cell = load_cell("paper-1.1")
    a, b = _arms()[:2]
    rng = np.random.default_rng(4)
    lo, hi = np.asarray(cell.robot.lower_rad), np.asarray(cell.robot.upper_rad)
    qa, qb = rng.uniform(lo, hi, (300, 5)), rng.uniform(lo, hi, (300, 5))
    dist, on_a, on_b = pair_approach(a, qa, b, qb)
    radii = np.asarray(cell.robot.radii_m)
    sa, ea = capsules(cell.robot, np.asarray(a.base_m), a.yaw_rad, qa)
    sb, eb = capsules(cell.robot, np.asarray(b.base_m), b.yaw_rad, qb)
    for k in range(300):
        expected = float(capsule_clearance(sa[k], ea[k], radii, Capsules(sb[k], eb[k], radii)))
        assert dist[k] == pytest.approx(expected, abs=1e-7)
        # the two points are that far apart (through each other when they overlap)
        assert math.dist(on_a[k], on_b[k]) == pytest.approx(abs(expected), abs=1e-7)
        # each point is on its own arm's surface: as far from that arm as it is thick
        assert float(
            capsule_clearance(sa[k], ea[k], radii, Capsules(on_a[k][None], on_a[k][None], [0.0]))
        ) == pytest.approx(0.0, abs=1e-7)
        assert float(
            capsule_clearance(sb[k], eb[k], radii, Capsules(on_b[k][None], on_b[k][None], [0.0]))
        ) == pytest.approx(0.0, abs=1e-7)


def test_the_closest_approach_of_a_batch_is_its_smallest_pair() -> None:
    arms = _arms()
    q = {r: np.asarray(v) for r, v in record_run_motion().items()}
    found = closest_approach(arms, q)
    assert found is not None
    scene = Scene.from_cell(load_cell("paper-1.1"))
    per_tick = [
        min(scene.robot_distances({r: q[r][k].tolist() for r in ROBOTS}), key=_dist)
        for k in range(TICKS)
    ]
    k = int(np.argmin([row["distance_m"] for row in per_tick]))
    assert found.index == k and (found.a, found.b) == (per_tick[k]["a"], per_tick[k]["b"])
    assert found.distance_m == pytest.approx(per_tick[k]["distance_m"], abs=1e-4)
    assert closest_approach(arms, {"r1": q["r1"]}) is None  # one robot: no pair


def _dist(row: dict[str, object]) -> float:
    value = row["distance_m"]
    assert isinstance(value, float)
    return value


def record_run_motion() -> dict[str, np.ndarray]:
    from .recorded_run import motion

    return motion()


async def test_a_recordings_replay_shows_what_was_recorded(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    q = record_run(path)
    player = TracePlayer.load(path)
    await player.start()
    # paused at the beginning, however long it waits
    first = player.frame()
    await asyncio.sleep(0)
    assert first["replay"]["t_s"] == 0.0 and not first["replay"]["playing"]
    assert player.frame()["replay"]["t_s"] == 0.0
    assert [t["name"] for t in player.scene.to_json()["tables"]] == ["L1", "L2", "L3", "C"]

    info = player.replay_info()
    assert info["recorded"] and info["duration_s"] == pytest.approx((TICKS - 1) * TICK_S)
    kinds = [(e["robot"], e["event"]) for e in info["events"]]
    assert kinds.count(("r1", "done")) == 1 and len(kinds) == 3 * len(JOBS)
    done = next(e for e in info["events"] if e["event"] == "done" and e["robot"] == "r1")
    assert done["t_s"] == pytest.approx(25 * TICK_S + 0.02, abs=1e-3)  # logged 20 ms after
    # the closest approach: the tick whose smallest pair distance is the run's smallest
    scene = Scene.from_cell(load_cell("paper-1.1"))
    per_tick = [
        min(r["distance_m"] for r in scene.robot_distances({x: q[x][k].tolist() for x in q}))
        for k in range(TICKS)
    ]
    closest = info["closest"]
    assert closest["t_s"] == pytest.approx(int(np.argmin(per_tick)) * TICK_S)
    assert closest["distance_m"] == pytest.approx(min(per_tick), abs=2e-4)
    assert math.dist(*closest["points"]) == pytest.approx(closest["distance_m"], abs=2e-4)

    # at tick 15 every robot is on its job
    await player.control({"type": "seek", "t_s": 15 * TICK_S})
    robots = player.frame()["robots"]
    for rid, job, _, _, strategy in JOBS:
        r = robots[rid]
        assert (r["mode"], r["job"], r["problem"], r["strategy"]) == ("moving", job, "p2", strategy)
        assert r["clearance"] == pytest.approx(round(0.05 + 0.01 * ((15 + len(rid)) % 20), 3))
        assert r["seq"] == 115 and r["capsules"] is not None
        assert [h["event"] for h in r["history"]] == ["started", "accepted"]
    # before r1's job, at 0: idle, no job
    await player.control({"type": "seek", "t_s": 0.0})
    r1 = player.frame()["robots"]["r1"]
    assert (r1["mode"], r1["job"], r1["strategy"]) == ("idle", None, None)


async def test_a_bare_traces_replay_has_its_closest_approach_and_no_timeline(
    tmp_path: Path,
) -> None:
    q = record_run_motion()
    path = tmp_path / "run.jsonl"
    cell = load_cell("paper-1.1")
    write_trace(path, trace_header(cell, ROBOTS, TICK_S), np.stack([q[r] for r in ROBOTS], 1))
    player = TracePlayer.load(path)
    info = player.replay_info()
    assert not info["recorded"] and info["events"] == [] and info["closest"] is not None
    assert player.frame()["robots"]["r1"]["mode"] == "replay"
    assert all(t["name"] is None for t in player.scene.to_json()["tables"])


async def test_a_live_recording_without_trace_rows_replays_from_its_joint_states(
    tmp_path: Path,
) -> None:
    """``spp record``'s kind: states only; the ticks are the states' seq."""
    from spp_service.recording.convert import open_cell_recording
    from spp_service.wire import messages as msg

    q = record_run_motion()
    path = tmp_path / "live.mcap"
    t0 = 1_900_000_000.0
    with open_cell_recording(path, load_cell("paper-1.1"), ROBOTS, TICK_S) as rec:
        for k in range(TICKS):
            for r in ROBOTS:
                if r == "r3" and k < 3:
                    continue  # r3's first states came late: the replay starts at tick 3
                joints = tuple(float(x) for x in q[r][k])
                state = msg.RobotState(
                    robot=r,
                    seq=50 + k,
                    stamp=t0 + k * TICK_S,
                    q=joints,
                    q_cmd=joints,
                    mode=msg.Mode.MOVING if k >= 20 else msg.Mode.IDLE,
                    clearance=None,
                )
                rec.write_state(state, state.stamp + 0.03)
        rec.write_event(
            msg.JobEvent(robot="r2", job_id="j", event=msg.EventKind.FAILED, stamp=t0 + 5.0),
            t0 + 5.05,
        )
    player = TracePlayer.load(path)
    assert player.duration_s == pytest.approx((TICKS - 4) * TICK_S)
    [event] = player.replay_info()["events"]
    assert event["t_s"] == pytest.approx((25 - 3) * TICK_S + 0.02, abs=1e-3)  # 5.05 - 0.63
    await player.control({"type": "seek", "t_s": (20 - 3) * TICK_S + 0.05})
    robots = player.frame()["robots"]
    assert {r["mode"] for r in robots.values()} == {"moving"}
    assert robots["r1"]["clearance"] is None and robots["r1"]["seq"] == 70  # nothing in range
    await player.control({"type": "seek", "t_s": 0.0})
    assert player.frame()["robots"]["r1"]["mode"] == "idle"
