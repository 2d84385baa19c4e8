"""What ``spp cell --record FILE`` writes: the cell runner's hooks, one call each.

:class:`CellRecording` wraps a :class:`~spp_service.recording.recorder.Recorder`
on a new MCAP file with the cell's scene. The runner calls it on its event
loop, where it already takes states, events, liveliness and status replies,
and once per tick of its trace loop with every robot's latest ``q_cmd`` (the
same row its JSON Lines trace gets; ``/spp/trace``). Times are Unix seconds.

The joint states (and their ``/tf`` frames and clearances) are written on
that same tick grid: each tick, one ``joint_states`` message per robot, from
the robot's latest state. So a run of ``ticks`` trace rows holds exactly
``ticks`` joint states per robot, ``ticks x robots`` in all, whatever the
network delivered in between (a state that came late or twice, a tick with
no fresh state: the message's ``seq`` and stamp are those of the state
sampled, so a repeat shows as a repeated ``seq``). Mode, job and strategy
are written as each state arrives, on a change, at the time it arrived.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

from spp_service.model.cell import Cell
from spp_service.recording.convert import open_cell_recording
from spp_service.wire import messages as msg


class CellRecording:
    """The recording of one run of the cell at ``path`` (replaced); close it at the end.

    Raises ConfigError when the file cannot be written.
    """

    def __init__(
        self, path: str | Path, cell: Cell, robot_ids: Sequence[str], tick_s: float
    ) -> None:
        self.recorder = open_cell_recording(path, cell, robot_ids, tick_s)
        self.robot_ids = tuple(robot_ids)
        self.ticks = 0
        self._latest: dict[str, msg.RobotState] = {}

    def on_state(self, state: msg.RobotState, received_s: float) -> None:
        """A published state, as the runner's monitor takes it: kept for the next tick;
        its mode, job and strategy written now when they changed."""
        self._latest[state.robot] = state
        self.recorder.write_changes(state, received_s)

    def on_event(self, event: msg.JobEvent, received_s: float | None = None) -> None:
        """A job or robot event."""
        self.recorder.write_event(event, received_s)

    def on_alive(self, robot: str, alive: bool, t_s: float) -> None:
        """A robot's liveliness token appeared or went away."""
        self.recorder.write_alive(robot, alive, t_s)

    def on_status(self, robot: str, tick: msg.TickStats | None, t_s: float) -> None:
        """A status reply's tick statistics: the last tick's serial use."""
        if tick is not None and tick.ticks > 0:
            self.recorder.write_serial(
                robot, t_s, tick.serial_bytes_last, tick.serial_s_last, tick.period_s
            )

    def on_tick(self, commanded: Mapping[str, Sequence[float]], t_s: float) -> int:
        """One trace row (every robot's latest ``q_cmd``) and one joint state per robot of
        the row; returns the row's k (0, 1, 2, ...).

        A robot of the row with no state taken yet gets a joint state at its
        commanded configuration (``q`` = ``q_cmd``, ``seq`` 0, stamp ``t_s``).
        """
        k = self.ticks
        self.recorder.write_trace_row(k, commanded, t_s)
        for robot, q_cmd in commanded.items():
            state = self._latest.get(robot)
            if state is None:
                self.recorder.write_joints(robot, 0, q_cmd, q_cmd, t_s, t_s)
                continue
            self.recorder.write_joints(robot, state.seq, state.q, q_cmd, state.stamp, t_s)
            self.recorder.write_clearance(state, t_s)
        self.ticks += 1
        return k

    def close(self) -> None:
        """Close the file with its summary and index (idempotent)."""
        self.recorder.close()

    def __enter__(self) -> CellRecording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
