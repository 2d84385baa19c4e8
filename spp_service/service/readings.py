"""Readings that are checked and waypoints that never jump (docs/design.md §4, §9).

The planner's h is derived from "each arm moves at most Δ per tick" (the
joint-space norm of one step). Two things here keep that true whatever the
serial line does:

- :class:`ReadingCheck` decides whether a joint reading may be used. It must
  be inside the joint limits, within the top joint speed of the previous
  accepted reading (over the time between them), consistent with the last
  command (the arm follows the waypoints a few ticks behind, never further)
  and younger than one tick. A wrong reading is a counted fault: the service
  holds, and after :data:`LATCH_AFTER` faults in a row the fault latches
  (only an operator's reset clears it). A reading that is not new (the
  driver reads back only every few ticks) or is older than one tick (a
  read-back taken earlier, a loaded machine) is late, not wrong: it is not
  used and not a fault; the service holds and reads afresh when it has used
  no reading for :data:`FRESH_WITHIN_TICKS` ticks.
- :class:`Waypoints` makes every waypoint: it never lies more than Δ from
  the last command (a longer planner step is cut to Δ along its direction,
  and counted), whatever the planner was given to plan from.
- :class:`Confirmation` and :func:`target_refusal` are the one rule for every
  position the arm is told. At every restart point (start-up, reconnect,
  reset, e-stop release, an abort done) the position is unknown until two
  readings taken in sequence agree within :data:`TOLERANCE_RAD` (the arm
  stands: a dropped or garbled digit in one of them cannot pass as the
  arm's position), lie within the joint limits and are reachable at the
  joint speeds from the last confirmed position in the time since. Only then
  do waypoints restart there, and a target is sent only if it lies within Δ
  of the last command (which chains back to that confirmed position), within
  the joint limits, and within reach of the last confirmed position at the
  joint speeds (one tick of motion ahead).

Pure: no I/O, no clock (times are passed in, loop time in seconds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spp_service.service.arm import Array

#: Faults in a row after which a reading fault latches.
LATCH_AFTER = 3
#: Slack on the top speed (measurement noise, a reading's stamp is its reply time).
SPEED_SLACK = 1.5
#: Fixed allowance of every check, rad (encoder resolution and calibration rounding).
TOLERANCE_RAD = 0.005
#: How many steps Δ the arm may trail the last command (it follows a tick or two behind).
LAG_STEPS = 6.0
#: Ticks without a used reading after which the robot holds and reads afresh.
FRESH_WITHIN_TICKS = 10


@dataclass(frozen=True)
class Verdict:
    """``use``: the reading may be used; ``fault``: why not (None: fine, or not new)."""

    use: bool
    fault: str | None = None


@dataclass
class ReadingCheck:
    """Checks joint readings of one arm; holds the last accepted one.

    ``lower``/``upper`` are the joint limits (rad), ``top_speed`` the joint
    speeds (rad/s), ``period_s`` the tick, ``delta_rad`` the planner's step.
    """

    lower: Array
    upper: Array
    top_speed: Array
    period_s: float
    delta_rad: float
    faults_in_a_row: int = 0
    faults_total: int = 0
    _last_q: Array | None = None
    _last_stamp: float | None = None

    def resync(self) -> None:
        """Forget the previous reading (after a pause or a reconnect): the next one is
        checked against the limits and the command only, not against a speed."""
        self._last_q = None
        self._last_stamp = None

    def seed(self, q: Array, stamp: float) -> None:
        """Take ``q`` as the accepted reading at ``stamp`` (e.g. the one at connect)."""
        self._last_q = np.asarray(q, dtype=np.float64).copy()
        self._last_stamp = stamp

    def restart_count(self) -> None:
        """Start counting faults in a row again (an operator cleared the latch)."""
        self.faults_in_a_row = 0

    @property
    def latched(self) -> bool:
        return self.faults_in_a_row >= LATCH_AFTER

    def check(self, q: Array, stamp: float, now: float, q_cmd: Array | None) -> Verdict:
        """Whether the reading ``q`` taken at ``stamp`` may be used at ``now``, given the
        last command ``q_cmd`` (all rad, loop seconds; None where no command binds the
        arm -- start-up, homing, an operator's reset: then only the limits and the
        speed are checked)."""
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return Verdict(False)  # not a new reading
        if now - stamp > self.period_s:
            return Verdict(False)  # late, not wrong
        fault = self._fault(np.asarray(q, dtype=np.float64), stamp, q_cmd)
        if fault is not None:
            self.faults_in_a_row += 1
            self.faults_total += 1
            return Verdict(False, fault)
        self.faults_in_a_row = 0
        self.seed(q, stamp)
        return Verdict(True)

    def _fault(self, q: Array, stamp: float, q_cmd: Array | None) -> str | None:
        if q.shape != (5,) or not np.all(np.isfinite(q)):
            return f"reading {q.tolist()} is not five finite joints"
        outside = (q < self.lower - TOLERANCE_RAD) | (q > self.upper + TOLERANCE_RAD)
        if np.any(outside):
            joint = int(np.argmax(outside)) + 1
            return f"reading q{joint} = {q[joint - 1]:.4f} rad is outside the joint limits"
        if self._last_q is not None and self._last_stamp is not None:
            dt = max(stamp - self._last_stamp, 0.0)
            reach = self.top_speed * dt * SPEED_SLACK + TOLERANCE_RAD
            jump = np.abs(q - self._last_q)
            if np.any(jump > reach):
                joint = int(np.argmax(jump - reach)) + 1
                return (
                    f"reading q{joint} moved {jump[joint - 1]:.4f} rad in {dt * 1e3:.0f} ms "
                    "(faster than the arm can)"
                )
        if q_cmd is None:
            return None
        lag = float(np.linalg.norm(q - np.asarray(q_cmd, dtype=np.float64)))
        if lag > LAG_STEPS * self.delta_rad + TOLERANCE_RAD:
            return f"reading is {lag:.4f} rad from the last command (the arm cannot lag so far)"
        return None


@dataclass
class Waypoints:
    """Makes waypoints: each lies at most ``delta_rad`` (joint-space norm) from the last
    command. ``last`` is the last command (rad)."""

    delta_rad: float
    last: Array
    cut: int = 0  #: planner steps longer than Δ that were cut to Δ
    largest_step: float = 0.0  #: the largest step of a waypoint made, rad

    def next(self, wanted: Array) -> Array:
        """The waypoint towards ``wanted``: ``wanted`` itself, or the point Δ from the
        last command in its direction. Becomes the last command."""
        wanted = np.asarray(wanted, dtype=np.float64)
        step = wanted - self.last
        length = float(np.linalg.norm(step))
        if length > self.delta_rad:
            self.cut += 1
            wanted = self.last + step * (self.delta_rad / length)
            length = self.delta_rad
        self.largest_step = max(self.largest_step, length)
        self.last = wanted.copy()
        return wanted

    def peek(self, wanted: Array) -> Array:
        """The waypoint :meth:`next` would make towards ``wanted``, without making it."""
        wanted = np.asarray(wanted, dtype=np.float64)
        step = wanted - self.last
        length = float(np.linalg.norm(step))
        if length > self.delta_rad:
            return self.last + step * (self.delta_rad / length)
        return wanted.copy()

    def hold(self) -> Array:
        """No motion this tick: the last command again."""
        return self.last.copy()

    def restart_at(self, q: Array) -> None:
        """Make ``q`` the last command. Only where the arm is known to stand at ``q``
        (at connect, or after an abort once a fresh reading came): no waypoint is sent."""
        self.last = np.asarray(q, dtype=np.float64).copy()


@dataclass
class Confirmation:
    """Where the arm is known to stand: two readings in sequence that agree.

    ``lower``/``upper`` are the joint limits (rad), ``top_speed`` the joint
    speeds (rad/s). :meth:`restart` begins a restart point (the arm's
    position is unknown); :meth:`observe` takes each reading the check let
    through and returns the confirmed position once two in sequence agree
    within :data:`TOLERANCE_RAD` per joint, lie inside the limits and are
    reachable from the previous confirmed position at the joint speeds (times
    in loop seconds); the caller may ask for more readings in a row
    (``observe(..., needed=3)``: one digit lost the same way from two readings
    of a standing arm makes two wrong readings agree). While confirmed, every
    used reading moves the confirmation on (:meth:`follow`).
    """

    lower: Array
    upper: Array
    top_speed: Array
    confirmed: Array | None = None
    confirmed_at: float | None = None
    _pending: tuple[Array, float] | None = None
    _first: Array | None = None  # the first of the readings in a row that agree with it
    _agreeing: int = 0  # how many readings in a row agree with ``_first``
    _previous: tuple[Array, float] | None = None

    @property
    def is_confirmed(self) -> bool:
        return self.confirmed is not None

    @property
    def previous(self) -> tuple[Array, float] | None:
        """The position confirmed before the current restart point, and when (or None)."""
        return self._previous

    def restart(self) -> None:
        """A restart point: forget the position until two readings agree again."""
        if self.confirmed is not None and self.confirmed_at is not None:
            self._previous = (self.confirmed, self.confirmed_at)
        self.confirmed = None
        self.confirmed_at = None
        self._pending = None
        self._first = None
        self._agreeing = 0

    def observe(self, q: Array, stamp: float, needed: int = 2) -> Array | None:
        """Take a reading (rad) taken at ``stamp``; the confirmed position when it
        makes one (None: not yet). ``needed``: readings in a row that must agree (2;
        more where two readings that lost the same digit could agree)."""
        q = np.asarray(q, dtype=np.float64).copy()
        if self.confirmed is not None:
            self.follow(q, stamp)
            return None
        if self._pending is not None and stamp <= self._pending[1]:
            return None  # the same reading again is no second reading
        self._pending = (q, stamp)
        if self._first is not None and _agree(self._first, q):
            self._agreeing += 1  # all agree with the first: a creeping arm does not
        else:
            self._first, self._agreeing = q, 1
        if self._agreeing < max(2, needed):
            return None
        if not _inside(q, self.lower, self.upper):
            return None
        if self._previous is not None:
            before, at = self._previous
            reach = self.top_speed * max(stamp - at, 0.0) * SPEED_SLACK + TOLERANCE_RAD
            if np.any(np.abs(q - before) > reach):
                return None
        self.confirmed, self.confirmed_at = q, stamp
        return q.copy()

    def follow(self, q: Array, stamp: float) -> None:
        """A reading used while confirmed (the check passed it): the arm is there now."""
        self.confirmed = np.asarray(q, dtype=np.float64).copy()
        self.confirmed_at = stamp


def _agree(a: Array, b: Array) -> bool:
    return bool(np.all(np.abs(a - b) <= TOLERANCE_RAD))


def _inside(q: Array, lower: Array, upper: Array) -> bool:
    return bool(np.all((q >= lower - TOLERANCE_RAD) & (q <= upper + TOLERANCE_RAD)))


def target_refusal(
    target: Array,
    *,
    last_command: Array,
    confirmed: Array | None,
    confirmed_at: float | None,
    now: float,
    period_s: float,
    delta_rad: float,
    lower: Array,
    upper: Array,
    top_speed: Array,
) -> str | None:
    """Why ``target`` (rad) must not be sent now, or None when it may be.

    It may be sent only with a confirmed position (``confirmed`` at loop time
    ``confirmed_at``), within Δ (joint-space norm) of ``last_command``, inside
    the joint limits, and within reach of the confirmed position at the joint
    speeds over the time since plus one tick (with :data:`LAG_STEPS` steps
    of lag, the most the reading check lets the arm trail).
    """
    target = np.asarray(target, dtype=np.float64)
    if confirmed is None or confirmed_at is None:
        return "no confirmed position"
    if target.shape != (5,) or not np.all(np.isfinite(target)):
        return "the target is not five finite joints"
    step = float(np.linalg.norm(target - last_command))
    if step > delta_rad + 1e-9:
        return f"the target is {step:.4f} rad from the last command (more than Δ)"
    if not _inside(target, lower, upper):
        return "the target is outside the joint limits"
    elapsed = max(now - confirmed_at, 0.0) + period_s
    reach = top_speed * elapsed * SPEED_SLACK + (LAG_STEPS + 1) * delta_rad + TOLERANCE_RAD
    if np.any(np.abs(target - confirmed) > reach):
        return "the target is out of reach of the confirmed position at the joint speeds"
    return None
