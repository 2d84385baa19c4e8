"""The emulator's tap on the line (moves with where the arm stood, aborts, homings,
power-ups) and its repeated-byte faults."""

from __future__ import annotations

from sim_backend import SimConfig
from sim_backend.controller import ControllerModel
from sim_backend.faults import LineFaults


def _run(model: ControllerModel, line: str, now: float) -> bytes:
    model.feed(line.encode() + b"\r")
    return model.step(now)


def test_the_tap_records_moves_with_the_pose_aborts_homings_and_power_ups() -> None:
    model = ControllerModel(SimConfig(homing_s=0.1), 0.0)
    model.power_up(0.0)
    _run(model, "CON", 0.0)
    _run(model, "HOME", 0.0)
    model.step(0.2)  # homing done
    _run(model, "DIMP W[2]", 0.3)
    for axis in range(1, 6):
        _run(model, f"SETPV W[1] {axis} {100 * axis}", 0.3)
    _run(model, "MOVE W[1] 100", 0.4)  # from standing, 1 s long
    _run(model, "MOVE W[1] 100", 0.5)  # queued behind it: the arm is moving
    _run(model, "A", 0.6)
    kinds = [e.kind for e in model.trace]
    assert kinds == ["power_up", "homed", "move", "move", "abort"]
    first, second = (e for e in model.trace if e.kind == "move")
    assert first.target == (100, 200, 300, 400, 500) and first.standing
    assert first.position == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert not second.standing and 0.0 < second.position[0] < 100.0


def test_repeated_bytes_are_sent_and_heard_twice() -> None:
    faults = LineFaults(repeat_rate=1.0, input_repeat_rate=1.0)
    assert faults.apply(b"Done.") == [b"DDoonnee.."]
    assert faults.apply_input(b"A\r") == b"AA\r\r"
    faults.reset()
    assert faults.apply(b"Done.") == [b"Done."] and faults.apply_input(b"A\r") == b"A\r"
