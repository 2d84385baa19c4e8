"""The robot controller on a fake clock with in-memory I/O: every transition, in milliseconds.

A :class:`Rig` plays the shell: it carries out the controller's actions at
once against a fake arm (which reaches each waypoint within the tick) and a
real journal in a temporary folder, and feeds the outcomes back. Nothing here
sleeps or opens a port.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spp_service.errors import ServiceError
from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service import actions as act
from spp_service.service.arm import Opened, Reading
from spp_service.service.build import load_parts
from spp_service.service.config import parse_config
from spp_service.service.controller import RobotController
from spp_service.service.intake import take_job
from spp_service.service.journal import Journal
from spp_service.service.motion import StrategyLookup
from spp_service.service.safety import (
    TRANSITIONS,
    Condition,
    IllegalTransitionError,
    SafetyState,
    Trigger,
)
from spp_service.service.status import STATUS_QUEUE_MAX
from spp_service.wire import messages as m

PERIOD_S = 0.2


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> tuple[Cell, StrategyLookup, StepParams]:
    folder = tmp_path_factory.mktemp("parts")
    config = parse_config(
        {
            "robot": "r1",
            "state_dir": str(folder),
            "cell": {"name": "t", "layout": "paper-1.1"},
            "serial": {"port": "/dev/null", "baud": 115200},
            "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:1"]},
            "tick": {"period_s": PERIOD_S},
        }
    )
    cell, chooser, params = load_parts(config)
    return cell, chooser, params


@dataclass
class FakeArm:
    """An arm that reaches every waypoint within its tick; ``garble`` may change a reading."""

    q: np.ndarray
    garble: Callable[[np.ndarray], np.ndarray | None] | None = None
    closed: bool = False

    def reading(self, now: float) -> Reading | None:
        q = self.q.copy()
        if self.garble is not None:
            q = self.garble(q)
            if q is None:
                return None  # dropped
        return Reading(q, now)


@dataclass
class Rig:
    """The controller, a fake arm, a journal, and everything the controller asked for."""

    ctl: RobotController
    arm: FakeArm
    journal: Journal
    now: float = 100.0
    wall: float = 1.8e9
    states: list[m.RobotState] = field(default_factory=list)
    events: list[m.JobEvent] = field(default_factory=list)
    replies: list[tuple[object, bool, dict[str, object]]] = field(default_factory=list)
    sent: list[np.ndarray] = field(default_factory=list)
    relayed: list[dict[str, object]] = field(default_factory=list)
    aborts: list[str] = field(default_factory=list)
    reconnects: list[act.Reconnect] = field(default_factory=list)
    held_journal: list[act.JournalCall | act.TakeJob] = field(default_factory=list)
    hold_journal: bool = False
    journal_fails: str | None = None
    restarted_on_open: bool = False
    abort_fails: bool = False
    hold_aborts: bool = False
    held_aborts: list[act.Abort] = field(default_factory=list)
    lose_waypoints: int = 0  # waypoints the line loses (the driver finds out after the call)
    gap: bool = False  # a lost waypoint the driver reports at the next waypoint call
    slow_line: bool = False  # waypoints wait on the line until ``deliver`` (a busy courier)
    line_busy: bool = False  # the line busy with something else (a reading, a grip)
    on_line: list[act.SendWaypoint] = field(default_factory=list)

    # --- the shell's part -------------------------------------------------------------

    def run(self, actions: list[act.Action]) -> None:
        for action in actions:
            self._one(action)

    def _one(self, action: act.Action) -> None:
        ctl = self.ctl
        if isinstance(action, act.PublishState):
            self.states.append(action.state)
        elif isinstance(action, act.PublishEvent):
            self.events.append(action.event)
        elif isinstance(action, act.RelayEstop):
            self.relayed.append(json.loads(action.payload))
        elif isinstance(action, act.Reply):
            self.replies.append((action.request, action.ok, json.loads(action.payload)))
        elif isinstance(action, act.Abort):
            self.aborts.append(action.why)
            if self.hold_aborts:  # the stop is still on the line (a loaded machine)
                self.held_aborts.append(action)
                return
            if self.abort_fails:  # a dead line: the abort's own failure
                self.run(
                    ctl.driver_fault(
                        self.now,
                        "abort: line down",
                        kind="link_lost",
                        latched=True,
                        needs_home=False,
                        in_abort=True,
                        generation=action.generation,
                    )
                )
                return
            self.run(ctl.aborted(self.now, self.arm.reading(self.now), action.generation))
        elif isinstance(action, act.Reconnect):
            self.reconnects.append(action)
        elif isinstance(action, act.JournalCall | act.TakeJob):
            if self.hold_journal:
                self.held_journal.append(action)
            else:
                self._journal(action)
        elif isinstance(action, act.SendWaypoint):
            if self.slow_line:
                self.on_line.append(action)
                return
            before = self.arm.reading(self.now)
            if self.gap:  # as the driver does: nothing of this one is sent
                self.gap = False
                self.run(ctl.skipped(self.now, "an earlier waypoint did not reach the arm"))
                return
            if self.lose_waypoints:
                self.lose_waypoints -= 1
                self.gap = True
            else:
                self.sent.append(action.q.copy())
                self.arm.q = action.q.copy()
            self.run(ctl.moved(self.now, before))
        elif isinstance(action, act.ReadArm):
            self.run(ctl.read(self.now, self.arm.reading(self.now), action.purpose))
        elif isinstance(action, act.Grip):
            self.arm.closed = action.closes
            self.run(ctl.gripped(self.now, action.job_id, True))

    def _journal(self, action: act.JournalCall | act.TakeJob) -> None:
        ctl = self.ctl
        if isinstance(action, act.TakeJob):
            if self.journal_fails:
                self.run(ctl.job_taken(action.ticket, None, self.journal_fails))
                return
            try:
                result = take_job(action.payload, ctl.robot, ctl.tables, self.journal)
            except ServiceError as exc:
                self.run(ctl.job_taken(action.ticket, None, str(exc)))
            else:
                self.run(ctl.job_taken(action.ticket, result, None))
            return
        if self.journal_fails and action.method != "get":
            self.run(ctl.journal_done(action.ticket, False, None, self.journal_fails))
            return
        try:
            result = getattr(self.journal, action.method)(*action.args)
        except Exception as exc:
            self.run(ctl.journal_done(action.ticket, False, None, str(exc)))
        else:
            self.run(ctl.journal_done(action.ticket, True, result, None))

    def deliver(self, skip: bool = False) -> None:
        """The line takes the oldest waypoint it holds: sends it if the controller still
        may (``may_send``), else reports it unsent; ``skip``: the driver's gap."""
        action = self.on_line.pop(0)
        ctl = self.ctl
        if skip:
            self.run(ctl.skipped(self.now, "an earlier waypoint did not reach the arm"))
        elif not ctl.may_send(action):
            self.run(ctl.unsent(self.now, action, "stale"))
        else:
            before = self.arm.reading(self.now)
            self.sent.append(action.q.copy())
            self.arm.q = action.q.copy()
            self.run(ctl.moved(self.now, before))

    def release_journal(self) -> None:
        held, self.held_journal = self.held_journal, []
        self.hold_journal = False
        for action in held:
            self._journal(action)

    def connect(self, ticket: int | None = None, home: bool = False) -> None:
        """Carry out the latest Reconnect (or ``ticket``)."""
        reconnect = self.reconnects.pop() if ticket is None else None
        assert reconnect is not None
        if reconnect.home:
            self.arm.q = np.zeros(5)  # the home sweep ends at zero joints
        opened = Opened(
            self.arm.reading(self.now) or Reading(self.arm.q, self.now),
            restarted=self.restarted_on_open,
        )
        self.run(self.ctl.connected(reconnect.ticket, self.now, opened, None))

    # --- driving ----------------------------------------------------------------------

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.now += PERIOD_S
            self.wall += PERIOD_S
            # a waypoint still on the line makes it busy
            busy = self.line_busy or bool(self.on_line)
            self.run(self.ctl.tick(self.now, self.now, line_busy=busy))

    def until(self, done: Callable[[], bool], limit: int = 2000) -> int:
        for k in range(limit):
            if done():
                return k
            self.tick()
        raise AssertionError(f"not done after {limit} ticks: mode {self.ctl.mode}")

    def ask(self, verb: str, body: dict[str, object], identity: str = "alice") -> tuple[bool, dict]:
        request = object()
        payload = json.dumps(body).encode()
        ctl = self.ctl
        if verb == "jobs":
            out = ctl.job_request(request, identity, payload, self.now)
        elif verb == "cancel":
            out = ctl.cancel(request, identity, payload)
        elif verb == "reset":
            out = ctl.reset(request, identity, payload)
        else:
            out = ctl.status(request, identity, self.now, None)
        self.run(out)
        mine = [(ok, body) for req, ok, body in self.replies if req is request]
        return mine[-1] if mine else (False, {"pending": True})

    def estop(self, engage: bool, identity: str = "op", reason: str = "test") -> None:
        payload = json.dumps({"engage": engage, "reason": reason}).encode()
        self.run(self.ctl.estop(payload, identity))

    def kinds(self) -> list[str]:
        return [str(e.event) for e in self.events]

    @property
    def mode(self) -> m.Mode:
        return self.ctl.mode


@pytest.fixture
def rig(parts: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path) -> Iterator[Rig]:
    yield make_rig(parts, tmp_path)


def make_rig(
    parts: tuple[Cell, StrategyLookup, StepParams],
    tmp_path: Path,
    *,
    at: str = "L1",
    estop: str | None = None,
    fault: str | None = None,
    needs_home: bool = False,
    garble: Callable[[np.ndarray], np.ndarray | None] | None = None,
) -> Rig:
    cell, lookup, params = parts
    holder: dict[str, Rig] = {}
    ctl = RobotController(
        cell,
        "r1",
        params,
        lookup,
        period_s=PERIOD_S,
        stale_after_s=10 * PERIOD_S,
        wall=lambda: holder["rig"].wall,
    )
    arm = FakeArm(np.asarray(cell.spot("r1", at), dtype=np.float64).copy(), garble)
    journal = Journal(tmp_path / "state")
    rig = holder["rig"] = Rig(ctl, arm, journal)
    ctl.restore(estop=estop, fault=fault, needs_home=needs_home, unfinished=journal.unfinished())
    ctl.start_arm(False)
    first = arm.reading(rig.now) or Reading(arm.q.copy(), rig.now)
    rig.run(ctl.started(rig.now, Opened(first), int(rig.wall / PERIOD_S)))
    return rig


# --- the transition table ---------------------------------------------------------------


def test_every_entry_of_the_table_is_what_fire_does_and_the_rest_raise() -> None:
    for condition in Condition:
        for trigger in Trigger:
            state = SafetyState(condition=condition)
            if (condition, trigger) in TRANSITIONS:
                after = state.fire(trigger)
                expected = TRANSITIONS[(condition, trigger)]
                if trigger is Trigger.ESTOP and expected in (Condition.CONFIRMING, Condition.READY):
                    expected = Condition.ESTOPPED
                assert after is expected, (condition, trigger)
            else:
                with pytest.raises(IllegalTransitionError):
                    state.fire(trigger)
                assert state.condition is condition  # refused, unchanged


def test_the_estop_latch_outlives_a_fault_and_its_reset() -> None:
    state = SafetyState(condition=Condition.READY)
    state.fire(Trigger.ESTOP)
    state.fire(Trigger.LATCH)
    assert state.condition is Condition.LATCHED and state.estopped
    state.fire(Trigger.RESET)
    assert state.condition is Condition.ESTOPPED and not state.may_move
    state.fire(Trigger.RELEASE)
    assert state.condition is Condition.CONFIRMING and not state.may_move
    state.fire(Trigger.CONFIRMED)
    assert state.may_move
    with pytest.raises(IllegalTransitionError):
        SafetyState(condition=Condition.NEEDS_HOME).fire(Trigger.RESET)
    with pytest.raises(IllegalTransitionError):
        SafetyState(condition=Condition.ESTOPPED).fire(Trigger.RESET_HOME)


# --- start-up and confirmation ----------------------------------------------------------


def test_start_up_confirms_the_position_with_a_second_reading_before_it_moves(rig: Rig) -> None:
    assert rig.ctl.condition is Condition.CONFIRMING
    ok, _ = rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    assert ok
    rig.tick()  # the tick's reading is the second: confirmed now, no move yet
    assert rig.ctl.condition is Condition.READY and not rig.sent
    rig.until(lambda: bool(rig.sent))
    assert np.linalg.norm(rig.sent[0] - rig.arm.q) <= rig.ctl.waypoints.delta_rad + 1e-9


def test_a_dropped_digit_in_the_first_reading_after_start_never_reaches_a_target(
    parts: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path
) -> None:
    calls = {"n": 0}

    def drop_a_digit_once(q: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 1:
            q = q.copy()
            q[1] = float(str(round(q[1], 4)).replace("4", "", 1) or 0.0) + 1.23  # garbled
        return q

    rig = make_rig(parts, tmp_path, garble=drop_a_digit_once)
    true = rig.arm.q.copy()
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: bool(rig.sent))
    assert np.linalg.norm(rig.sent[0] - true) <= rig.ctl.waypoints.delta_rad + 1e-6


def test_a_job_runs_its_stages_and_is_journaled_done(rig: Rig) -> None:
    ok, reply = rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"}, identity="bob")
    assert ok and reply["job_id"] == "j-1" and reply["queued"] == 0
    rig.until(lambda: "done" in rig.kinds())
    assert rig.kinds()[:2] == ["accepted", "started"] and rig.kinds()[-1] == "done"
    record = rig.journal.get("j-1")
    assert record is not None and record.status is m.JobStatus.DONE
    assert not rig.arm.closed  # released at the place
    steps = [np.linalg.norm(b - a) for a, b in zip(rig.sent, rig.sent[1:], strict=False)]
    assert max(steps) <= rig.ctl.waypoints.delta_rad + 1e-9
    assert ("bob", "dispatched", "j-1", "L2->L1") in rig.journal.audit()
    rig.tick()
    assert rig.mode is m.Mode.IDLE
    seqs = [s.seq for s in rig.states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_a_grasped_job_moves_on_only_once_its_stage_is_durable_and_ticks_never_wait(
    rig: Rig,
) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: rig.ctl.active is not None and rig.ctl.active.stage == "grasp")
    rig.hold_journal = True  # from here the journal is slow
    rig.until(lambda: rig.arm.closed)  # grasped at the pick
    sent = len(rig.sent)
    rig.tick(5)  # the journal is slow: ticks go on, states go out, nothing moves
    assert rig.held_journal and len(rig.sent) == sent
    assert rig.ctl.active is not None and rig.mode is m.Mode.MOVING
    rig.release_journal()
    rig.until(lambda: len(rig.sent) > sent)
    record = rig.journal.get("j-1")
    assert record is not None and record.stage == "to_place"


def test_pick_equal_to_place_is_refused_invalid(rig: Rig) -> None:
    ok, reply = rig.ask("jobs", {"pick": "L1", "place": "L1"})
    assert not ok and reply["error"] == "invalid"
    assert rig.journal.count_unfinished() == 0


def test_intake_errors_and_the_rate_limit_are_per_identity(rig: Rig) -> None:
    ok, reply = rig.ask("jobs", {"pick": "L9", "place": "L1"})
    assert not ok and reply["error"] == "unknown_table"
    busy = 0
    for i in range(150):
        ok, reply = rig.ask("jobs", {"pick": "L2", "place": "L1", "job_id": f"f-{i}"}, "flood")
        busy += reply.get("error") == "busy"
    assert busy > 0
    ok, _ = rig.ask("jobs", {"pick": "L2", "place": "L1"}, "calm")
    assert ok  # another identity has its own bucket


# --- e-stop -----------------------------------------------------------------------------


def test_an_operator_estop_aborts_relays_fails_the_job_keeps_the_queue(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.ask("jobs", {"job_id": "j-2", "pick": "L1", "place": "L2"})
    rig.until(lambda: len(rig.sent) > 3)
    out = rig.ctl.estop(b'{"engage": true, "reason": "door"}', "carol")
    kinds = [type(a).__name__ for a in out]
    assert kinds.index("Abort") < kinds.index("RelayEstop")  # the arm is told first
    rig.run(out)
    assert rig.aborts == ["estop"]
    assert rig.relayed == [{"engage": True, "reason": "relay: door", "by": "carol"}]
    rig.tick()
    assert rig.mode is m.Mode.ESTOPPED
    assert rig.journal.get("j-1").status is m.JobStatus.FAILED  # type: ignore[union-attr]
    assert rig.journal.get_flag("estop") == "door"
    sent = len(rig.sent)
    rig.tick(5)
    assert len(rig.sent) == sent  # nothing moves while stopped
    rig.estop(False, identity="carol")
    assert rig.ctl.condition is Condition.CONFIRMING
    rig.tick()
    assert len(rig.sent) == sent  # the first tick after the release confirms, not moves
    rig.until(lambda: rig.ctl.active is not None and rig.ctl.active.job_id == "j-2")
    audit = [(who, what) for who, what, _, _ in rig.journal.audit()]
    assert ("carol", "estop_engaged") in audit and ("carol", "estop_released") in audit


def test_an_idle_robot_released_while_its_abort_is_on_the_line_is_idle(rig: Rig) -> None:
    """An e-stop released before the engage's abort came back (the driver waits for its
    reply on a loaded machine): an idle robot reports idle at once, not holding, and a
    job taken afterwards starts once the abort is done and the position confirmed."""
    rig.tick(3)
    assert rig.mode is m.Mode.IDLE
    rig.hold_aborts = True
    rig.estop(True, identity="carol")
    rig.tick()
    assert rig.mode is m.Mode.ESTOPPED and len(rig.held_aborts) == 1
    rig.estop(False, identity="carol")
    rig.tick()
    assert rig.mode is m.Mode.IDLE and rig.ctl.aborting == 1
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.tick(3)
    assert rig.mode is m.Mode.HOLDING and rig.ctl.active is None  # no start while it stops
    assert rig.sent == []
    rig.hold_aborts = False
    for abort in rig.held_aborts:
        rig.run(rig.ctl.aborted(rig.now, rig.arm.reading(rig.now), abort.generation))
    assert rig.ctl.aborting == 0
    rig.until(lambda: len(rig.sent) > 0)
    assert rig.ctl.active is not None and rig.ctl.active.job_id == "j-1"


def test_anything_on_a_robot_key_engages_and_is_never_relayed(rig: Rig) -> None:
    rig.run(rig.ctl.robot_estop("r2", b'{"engage": true, "reason": 5}'))
    assert rig.ctl.estopped and not rig.relayed  # a robot's engage is not relayed
    rig.estop(False)
    assert not rig.ctl.estopped
    rig.run(rig.ctl.robot_estop("r2", b'{"engage": false}'))  # not an authorised release
    assert rig.ctl.estopped and not rig.relayed
    rig.estop(False)
    relay = b'{"engage": true, "reason": "relay: door", "by": "alice"}'
    rig.run(rig.ctl.robot_estop("r2", relay))
    assert rig.ctl.safety.estop_by == "alice"  # the operator behind the relay


def test_an_estop_reported_by_a_peer_at_start_estops_and_a_journal_latch_needs_all(
    parts: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path
) -> None:
    rig = make_rig(parts, tmp_path / "a")
    settled, out = rig.ctl.peers_answered([("r2", True, "there")], final=False)
    rig.run(out)
    assert settled and rig.ctl.estopped
    latched = make_rig(parts, tmp_path / "b", estop="before")
    settled, _ = latched.ctl.peers_answered([("r2", False, None)], final=False)
    assert not settled and latched.ctl.estopped  # r3 has not answered
    settled, _ = latched.ctl.peers_answered([("r2", False, None)], final=True)
    assert settled and latched.ctl.estopped  # kept until an operator releases
    settled, _ = latched.ctl.peers_answered([("r2", False, None), ("r3", False, None)], False)
    assert settled and not latched.ctl.estopped


# --- faults -----------------------------------------------------------------------------


def _fault(rig: Rig, kind: str | None, latched: bool, needs_home: bool = False) -> None:
    rig.run(
        rig.ctl.driver_fault(
            rig.now, f"{kind} happened", kind=kind, latched=latched, needs_home=needs_home
        )
    )


def test_an_abort_of_a_replaced_arm_that_never_reports_does_not_hold_for_good(rig: Rig) -> None:
    """The e-stop's abort is on the line when the line fails and a new arm is opened:
    the old arm's abort may never report. The new arm confirms and the jobs go on."""
    rig.tick(3)
    rig.hold_aborts = True
    rig.estop(True)
    _fault(rig, "link_lost", latched=False)  # the line went while the stop was on it
    rig.hold_aborts = False
    rig.held_aborts.clear()  # that arm's outcome never comes
    rig.estop(False)
    rig.connect()
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    assert rig.ctl.aborting == 0
    rig.until(lambda: len(rig.sent) > 0)
    assert rig.mode is m.Mode.MOVING


def test_a_transient_driver_fault_aborts_fails_the_job_reconnects_and_confirms(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) > 2)
    _fault(rig, "link_lost", latched=False)
    assert rig.aborts == ["driver fault"] and len(rig.reconnects) == 1
    assert rig.ctl.condition is Condition.LINK_DOWN
    rig.tick()
    assert rig.mode is m.Mode.FAULTED and rig.ctl.fault is not None
    assert rig.journal.get("j-1").status is m.JobStatus.FAILED  # type: ignore[union-attr]
    _fault(rig, "link_lost", latched=False)  # again while down: no second abort
    assert rig.aborts == ["driver fault"]
    rig.connect()
    assert rig.ctl.condition is Condition.CONFIRMING
    rig.tick()
    assert rig.ctl.condition is Condition.READY and rig.mode is m.Mode.IDLE


def test_a_latched_fault_aborts_and_holds_until_a_reset(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) > 2)
    _fault(rig, "impact", latched=True)
    assert rig.aborts == ["fault"] and "fault" in rig.kinds()
    assert rig.ctl.condition is Condition.LATCHED
    rig.connect()  # the line is back; the latch stays
    rig.tick(3)
    assert rig.mode is m.Mode.FAULTED
    ok, reply = rig.ask("reset", {"reason": "checked"}, identity="dave")
    assert reply == {"pending": True}  # answered once the arm is back, servo on
    rig.connect()  # the reset's reconnect (servo on)
    ok, reply = rig.replies[-1][1], rig.replies[-1][2]
    assert ok and reply["cleared"].startswith("driver fault") and reply["homed"] is False
    assert rig.ctl.condition is Condition.CONFIRMING
    rig.tick(2)
    assert rig.ctl.condition is Condition.READY
    assert ("dave", "reset") in [(w, a) for w, a, _, _ in rig.journal.audit()]


def test_a_controller_restart_latches_needs_home_whatever_the_servo(rig: Rig) -> None:
    _fault(rig, "link_lost", latched=False)
    rig.restarted_on_open = True  # the banner was seen on the reconnect
    rig.connect()
    assert rig.ctl.condition is Condition.NEEDS_HOME
    rig.ask("reset", {"reason": "checked"})
    assert rig.replies[-1][1] is False and rig.replies[-1][2]["error"] == "fault"
    rig.ask("reset", {"reason": "checked", "home": True})
    rig.restarted_on_open = True
    rig.connect()
    ok, reply = rig.replies[-1][1], rig.replies[-1][2]
    assert ok and reply["homed"] is True
    assert rig.journal.get_flag("needs_home") is None
    rig.tick(2)
    assert rig.ctl.condition is Condition.READY


def test_a_needs_home_fault_kind_latches_needs_home(rig: Rig) -> None:
    _fault(rig, "controller_restarted", latched=True, needs_home=True)
    assert rig.ctl.condition is Condition.NEEDS_HOME
    assert rig.journal.get_flag("needs_home") == "yes"


def test_home_is_refused_while_estopped_or_with_a_job_active(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: rig.ctl.active is not None)
    ok, reply = rig.ask("reset", {"reason": "x", "home": True})
    assert not ok and "active" in reply["detail"]
    rig.estop(True)
    ok, reply = rig.ask("reset", {"reason": "x", "home": True})
    assert not ok and "e-stop" in reply["detail"]


def test_three_bad_readings_latch_a_reading_fault(
    parts: tuple[Cell, StrategyLookup, StepParams], tmp_path: Path
) -> None:
    rig = make_rig(parts, tmp_path)
    rig.tick(2)
    rig.arm.garble = lambda q: q + np.array([0.0, 0.0, 2.0, 0.0, 0.0])
    rig.tick(4)
    assert rig.ctl.condition is Condition.LATCHED and rig.ctl.fault.startswith("readings")  # type: ignore[union-attr]


def test_a_journal_that_fails_latches_and_intake_answers_unavailable(rig: Rig) -> None:
    rig.journal_fails = "database or disk is full"
    ok, reply = rig.ask("jobs", {"pick": "L2", "place": "L1"})
    assert not ok and reply["error"] == "unavailable" and "full" in reply["detail"]
    assert rig.ctl.condition is Condition.LATCHED and rig.ctl.fault.startswith("journal")  # type: ignore[union-attr]
    ok, reply = rig.ask("jobs", {"pick": "L2", "place": "L1"})
    assert not ok and reply["error"] == "unavailable"
    rig.ask("reset", {"reason": "cleaned"})
    assert rig.replies[-1][2]["error"] == "fault"  # the probe still fails
    rig.journal_fails = None
    rig.ask("reset", {"reason": "cleaned"})
    rig.connect()
    assert rig.replies[-1][1] and rig.replies[-1][2]["cleared"].startswith("journal")


def test_a_deleted_journal_file_latches_before_anything_is_acknowledged(rig: Rig) -> None:
    rig.journal.path.unlink()
    ok, reply = rig.ask("jobs", {"job_id": "j-9", "pick": "L2", "place": "L1"})
    assert not ok and reply["error"] == "unavailable" and "gone" in reply["detail"]
    assert rig.ctl.fault is not None and rig.ctl.fault.startswith("journal")


# --- cancel and status ------------------------------------------------------------------


def test_cancel_of_queued_active_unknown_and_finished_jobs(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "a-1", "pick": "L2", "place": "L1"})
    rig.ask("jobs", {"job_id": "q-1", "pick": "L1", "place": "L2"})
    rig.until(lambda: len(rig.sent) > 1)
    ok, reply = rig.ask("cancel", {"job_id": "q-1"}, identity="erin")
    assert ok and reply == {"cancelled": True, "job_id": "q-1", "was": "queued"}
    ok, reply = rig.ask("cancel", {"job_id": "a-1"}, identity="erin")
    assert ok and reply["was"] == "active" and rig.aborts == ["cancel"]
    ok, reply = rig.ask("cancel", {"job_id": "a-1"})
    assert not ok and reply["error"] == "conflict"
    ok, reply = rig.ask("cancel", {"job_id": "nope"})
    assert not ok and reply["error"] == "not_found"
    assert rig.journal.get("a-1").reason == "cancelled"  # type: ignore[union-attr]
    assert ("erin", "cancelled", "a-1", "active") in rig.journal.audit()


def test_status_is_bounded_and_rate_limited_per_identity(rig: Rig) -> None:
    for i in range(STATUS_QUEUE_MAX + 10):
        rig.ask("jobs", {"job_id": f"s-{i}", "pick": "L2", "place": "L1"})
    rig.tick()
    ok, reply = rig.ask("status", {})
    assert ok and len(reply["queue"]) == STATUS_QUEUE_MAX
    assert reply["queue_total"] == STATUS_QUEUE_MAX + 10 and reply["queue_truncated"] is True
    assert len(json.dumps(reply)) < m.MAX_PAYLOAD_BYTES
    busy = sum(not rig.ask("status", {}, "greedy")[0] for _ in range(200))
    assert busy > 0 and rig.ask("status", {}, "patient")[0]


def test_implausible_peer_is_reported_and_a_stranger_is_ignored(rig: Rig) -> None:
    state = {
        "robot": "r3",  # on r2's key
        "seq": 1,
        "stamp": rig.wall,
        "q": [0.0] * 5,
        "q_cmd": [0.0] * 5,
        "mode": "idle",
    }
    rig.run(rig.ctl.peer_state("r2", json.dumps(state).encode(), rig.now))
    assert "peer_implausible" in rig.kinds()
    rig.run(rig.ctl.peer_state("zz", json.dumps(state).encode(), rig.now))
    assert "zz" not in rig.ctl.peers.peers


# --- the one rule for every target, over random reading faults ---------------------------

_FAULTS = st.lists(
    st.one_of(
        st.just(("ok",)),
        st.just(("drop",)),
        st.just(("repeat",)),
        st.tuples(st.just("garble"), st.integers(0, 4), st.sampled_from([-1.0, 1.0])),
        st.just(("estop",)),
        st.just(("reconnect",)),
        st.just(("lose_waypoint",)),
    ),
    min_size=5,
    max_size=60,
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(script=_FAULTS)
def test_dropped_garbled_and_repeated_readings_can_only_hold_the_arm(
    parts: tuple[Cell, StrategyLookup, StepParams],
    tmp_path_factory: pytest.TempPathFactory,
    script: list[tuple[object, ...]],
) -> None:
    """Whatever the line does to the readings, and across restart points (an e-stop and
    its release, a reconnect), every target sent lies within Δ of where the arm truly
    is: a fault can hold the arm or latch, never send it somewhere it is not."""
    rig = make_rig(parts, tmp_path_factory.mktemp("prop"))
    delta = rig.ctl.waypoints.delta_rad
    state: dict[str, object] = {"step": 0, "last": None, "garbles": 0}

    def line(q: np.ndarray) -> np.ndarray | None:
        k = int(state["step"])  # type: ignore[call-overload]
        what = script[k % len(script)] if k < len(script) else ("ok",)
        state["step"] = k + 1
        if what[0] == "drop":
            return None
        if what[0] == "garble":
            # each garbled reading differs from the others (a noisy line, not a stuck one)
            state["garbles"] = int(state["garbles"]) + 1  # type: ignore[call-overload]
            q = q.copy()
            q[int(what[1])] += float(what[2]) * (0.05 + 0.1 * int(state["garbles"]))  # type: ignore[arg-type, call-overload]
        return q

    rig.arm.garble = line
    repeat: dict[str, Reading | None] = {"last": None}
    plain = rig.arm.reading

    def reading(now: float) -> Reading | None:
        k = int(state["step"])  # type: ignore[call-overload]
        if k < len(script) and script[k][0] == "repeat" and repeat["last"] is not None:
            state["step"] = k + 1
            return repeat["last"]  # the same reading again (not new)
        got = plain(now)
        repeat["last"] = got
        return got

    rig.arm.reading = reading  # type: ignore[method-assign]
    rig.ask("jobs", {"job_id": "p-1", "pick": "L2", "place": "L1"})
    rig.ask("jobs", {"job_id": "p-2", "pick": "L1", "place": "L2"})
    checked = 0
    for k in range(120):
        what = script[k % len(script)][0]
        if what == "estop" and k < len(script):
            rig.estop(True)
            rig.tick()
            rig.estop(False)
        elif what == "reconnect" and k < len(script) and rig.ctl.link_up:
            _fault(rig, "link_lost", latched=False)
            rig.tick()
            rig.connect()
        elif what == "lose_waypoint" and k < len(script):
            rig.lose_waypoints += 1
        before = rig.arm.q.copy()
        sent = len(rig.sent)
        rig.tick()
        for target in rig.sent[sent:]:
            assert np.linalg.norm(target - before) <= delta + 1e-9
            before = target
            checked += 1
    assert rig.ctl.condition in Condition  # whatever happened, a known condition
    assert rig.ctl.waypoints.largest_step <= delta + 1e-9


def test_a_waypoint_the_arm_never_got_restarts_the_waypoints_where_it_stands(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 5)
    rig.lose_waypoints = 1
    stood = rig.arm.q.copy()
    rig.tick(2)  # one waypoint lost; the next call reports it and sends nothing
    assert rig.ctl.stats.waypoints_skipped == 1
    assert rig.ctl.condition is Condition.CONFIRMING  # holds until two readings agree
    sent = len(rig.sent)
    rig.until(lambda: len(rig.sent) > sent)
    assert np.linalg.norm(rig.sent[sent] - stood) <= rig.ctl.waypoints.delta_rad + 1e-9
    rig.until(lambda: "done" in rig.kinds())  # the job goes on: no fault, no failure
    assert "failed" not in rig.kinds() and rig.ctl.fault is None


@pytest.mark.parametrize(
    "lose",
    [
        pytest.param(lambda q1: q1 / 10.0, id="last-digit"),  # 0.9 rad off: beyond the lag
        pytest.param(lambda q1: q1 - 0.2, id="within-the-lag"),  # 4 steps off
    ],
)
def test_two_readings_that_lost_the_same_digit_confirm_no_position_the_arm_is_not_at(
    rig: Rig, lose: Callable[[float], float]
) -> None:
    """A standing arm read twice with the same digit lost (a count's last digit: the
    angle a tenth of itself; or a digit whose loss leaves it 0.2 rad off) gives two wrong
    readings that agree, and in reach of the joints' top speed; the arm went nowhere but
    along its waypoints, so they are not where the waypoints restart."""
    rig.ask("jobs", {"job_id": "j-1", "pick": "L1", "place": "L2"})
    rig.until(lambda: len(rig.sent) >= 3)
    lost = {"n": 2}

    def lose_a_digit(q: np.ndarray) -> np.ndarray:
        if lost["n"] and rig.ctl.condition is Condition.CONFIRMING:
            lost["n"] -= 1
            q = q.copy()
            q[0] = lose(float(q[0]))
        return q

    rig.lose_waypoints = 1
    rig.arm.garble = lose_a_digit
    stood = rig.arm.q.copy()
    rig.tick(2)  # one waypoint lost; the next call reports it: a restart point
    assert rig.ctl.condition is Condition.CONFIRMING
    sent = len(rig.sent)
    rig.until(lambda: len(rig.sent) > sent)
    assert lost["n"] == 0  # both wrong readings came
    assert np.linalg.norm(rig.sent[sent] - stood) <= rig.ctl.waypoints.delta_rad + 1e-9
    assert rig.ctl.fault is None  # two bad readings in a row hold, they do not latch


def test_requests_beyond_the_intake_bound_are_busy_and_the_tick_goes_on(rig: Rig) -> None:
    rig.hold_journal = True  # every journal call waits: intake piles up
    codes = [
        rig.ask("jobs", {"job_id": f"b-{i}", "pick": "L2", "place": "L1"}, f"q{i % 8}")[1]
        for i in range(70)
    ]
    assert sum(c.get("error") == "busy" for c in codes) == 70 - 64
    states = len(rig.states)
    rig.tick(3)
    assert len(rig.states) == states + 3  # no tick waits on the journal
    rig.release_journal()
    replies = [ok for _, ok, _ in rig.replies]
    assert replies.count(True) == 64


def test_requests_still_in_intake_at_shutdown_are_answered_unavailable(rig: Rig) -> None:
    rig.hold_journal = True
    for i in range(3):
        rig.ask("jobs", {"job_id": f"s-{i}", "pick": "L2", "place": "L1"})
    rig.run(rig.ctl.shutdown())
    codes = [body.get("error") for _, ok, body in rig.replies if not ok]
    assert codes == ["unavailable"] * 3
    ok, reply = rig.ask("jobs", {"pick": "L2", "place": "L1"})
    assert not ok and reply["error"] == "unavailable"


def test_the_failure_of_an_abort_of_a_replaced_arm_changes_nothing(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) > 2)
    stale = rig.ctl.generation
    _fault(rig, "link_lost", latched=False)
    rig.connect()  # a new arm while the old one's abort is still on its way
    rig.tick(2)
    assert rig.ctl.condition is Condition.READY
    rig.run(
        rig.ctl.driver_fault(
            rig.now,
            "abort: port not open",
            kind="controller_restarted",
            latched=True,
            needs_home=True,
            in_abort=True,
            generation=stale,
        )
    )
    assert rig.ctl.condition is Condition.READY and rig.ctl.fault is None
    rig.abort_fails = True  # the current arm's abort fails: that one latches
    rig.estop(True)
    assert rig.ctl.condition is Condition.LATCHED and rig.ctl.estopped


def test_an_engage_repeated_while_its_abort_is_on_the_line_adds_no_second_abort(
    rig: Rig,
) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: bool(rig.sent))
    rig.hold_aborts = True  # the stop is still on the line
    rig.estop(True, identity="op-a")
    rig.estop(True, identity="op-b")
    rig.run(rig.ctl.robot_estop("r2", b'{"engage": true, "reason": "relay: x", "by": "op-a"}'))
    assert rig.aborts == ["estop"]
    held, rig.held_aborts = rig.held_aborts, []
    rig.hold_aborts = False
    for action in held:
        rig.run(rig.ctl.aborted(rig.now, rig.arm.reading(rig.now), action.generation))
    rig.estop(True, identity="op-a")  # engaged again once the arm stood: told again
    assert rig.aborts == ["estop", "estop"]


def test_a_reading_the_line_garbled_aborts_confirms_again_and_the_job_goes_on(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 3)
    rig.run(rig.ctl.read_failed(rig.now, "read joints: garbled reply"))
    assert rig.aborts == ["read failed"] and rig.ctl.stats.reads_failed == 1
    assert rig.ctl.condition is Condition.CONFIRMING and rig.ctl.link_up
    assert not rig.reconnects  # no fault: the line works
    stood = rig.arm.q.copy()
    sent = len(rig.sent)
    rig.until(lambda: len(rig.sent) > sent)
    assert np.linalg.norm(rig.sent[sent] - stood) <= rig.ctl.waypoints.delta_rad + 1e-9
    rig.until(lambda: "done" in rig.kinds())
    assert "failed" not in rig.kinds() and rig.ctl.fault is None


def test_readings_failing_while_faulted_add_no_aborts(rig: Rig) -> None:
    _fault(rig, "impact", latched=True)
    aborts = len(rig.aborts)
    for _ in range(5):
        rig.run(rig.ctl.read_failed(rig.now, "read joints: garbled reply"))
        rig.tick()
    assert len(rig.aborts) == aborts and rig.ctl.fault is not None


@pytest.mark.parametrize("kind", ["garbled", "line_unusable"])
def test_a_line_that_garbles_is_not_reopened_until_a_reset(rig: Rig, kind: str) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) > 2)
    _fault(rig, kind, latched=True)
    assert rig.aborts == ["fault"] and rig.ctl.condition is Condition.LATCHED
    assert not rig.reconnects  # no new link over the same line
    rig.tick(5)
    assert rig.mode is m.Mode.FAULTED and not rig.reconnects
    rig.ask("reset", {"reason": "line checked"})
    assert rig.reconnects and rig.reconnects[-1].for_reset  # the operator's reset opens it
    rig.connect()
    rig.tick(2)
    assert rig.ctl.condition is Condition.READY


# --- a line slower than the tick ----------------------------------------------------------


def test_a_tick_plans_nothing_while_the_line_is_busy(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 3)
    rig.slow_line = True
    rig.tick()  # one waypoint handed to the line, still being sent
    assert len(rig.on_line) == 1
    holds, states = rig.ctl.stats.line_holds, len(rig.states)
    rig.tick(3)  # the line is busy: nothing planned, the state says the last command
    assert len(rig.on_line) == 1 and rig.ctl.stats.line_holds == holds + 3
    assert len(rig.states) == states + 3  # the ticks go on: a state each
    assert np.allclose(rig.states[-1].q_cmd, rig.on_line[0].q)
    assert rig.mode is m.Mode.MOVING and rig.ctl.fault is None
    rig.deliver()
    rig.tick()  # the line is free: the next target, within Δ of the one that went out
    assert len(rig.on_line) == 1
    assert np.linalg.norm(rig.on_line[0].q - rig.sent[-1]) <= rig.ctl.waypoints.delta_rad + 1e-9


def test_a_leg_holds_before_its_first_step_while_the_line_is_busy(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.tick()  # a fresh reading; the job starts at the next tick
    assert rig.mode is m.Mode.IDLE
    rig.line_busy = True
    rig.tick(2)
    assert not rig.sent and rig.ctl.stats.line_holds == 2
    waiting = [s for s in rig.states if s.job == "j-1"]
    # in its task, nothing planned: holding, with no problem or strategy chosen yet
    assert waiting and all(s.mode is m.Mode.HOLDING for s in waiting)
    assert all(s.problem is None and s.strategy is None for s in waiting)
    rig.line_busy = False
    rig.until(lambda: rig.mode is m.Mode.MOVING)
    first = next(s for s in rig.states if s.mode is m.Mode.MOVING)
    assert first.problem is m.Problem.P1 and first.strategy == "fold"


def test_a_waypoint_that_did_not_reach_the_arm_is_met_before_the_next_is_planned(
    rig: Rig,
) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 3)
    rig.slow_line = True
    rig.tick(3)  # one on the line, two ticks held behind it
    stood = rig.arm.q.copy()
    sent = len(rig.sent)
    rig.deliver(skip=True)  # it did not reach the arm: a restart point, nothing behind it
    assert rig.ctl.condition is Condition.CONFIRMING and not rig.on_line
    assert rig.ctl.stats.waypoints_skipped == 1 and rig.ctl.stats.waypoints_unsent == 0
    rig.slow_line = False
    rig.until(lambda: len(rig.sent) > sent)  # confirmed where it stands, then on from there
    assert np.linalg.norm(rig.sent[sent] - stood) <= rig.ctl.waypoints.delta_rad + 1e-9
    rig.until(lambda: "done" in rig.kinds())
    assert "failed" not in rig.kinds() and rig.ctl.fault is None


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(steps=st.lists(st.sampled_from(["tick", "deliver", "skip"]), min_size=20, max_size=120))
def test_on_a_line_of_any_pace_every_target_is_planned_from_the_last_outcome(
    parts: tuple[Cell, StrategyLookup, StepParams],
    tmp_path_factory: pytest.TempPathFactory,
    steps: list[str],
) -> None:
    """A line that takes any number of ticks per waypoint, and sometimes loses one:
    never two on the line, and each waypoint sent is within Δ of the one sent before
    it, or of where the arm stood after a loss."""
    rig = make_rig(parts, tmp_path_factory.mktemp("pace"))
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 1)
    rig.slow_line = True
    delta = rig.ctl.waypoints.delta_rad + 1e-9
    previous = rig.sent[-1]
    for step in steps:
        if step == "tick" or not rig.on_line:
            rig.tick()
            assert len(rig.on_line) <= 1
            continue
        sent = len(rig.sent)
        stood = rig.arm.q.copy()
        rig.deliver(skip=step == "skip")
        if step == "skip":
            previous = stood  # the next target restarts from where the arm stands
        elif len(rig.sent) > sent:
            assert np.linalg.norm(rig.sent[-1] - previous) <= delta
            previous = rig.sent[-1]
    assert rig.ctl.fault is None


def test_a_waypoint_dropped_by_the_line_is_a_restart_point(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 3)
    rig.slow_line = True
    rig.tick()
    dropped = rig.on_line.pop()
    rig.run(rig.ctl.unsent(rig.now, dropped, "the line was gone"))  # never sent, fresh
    assert rig.ctl.condition is Condition.CONFIRMING and not rig.on_line


def test_no_waypoint_queued_for_the_line_goes_out_after_an_estop(rig: Rig) -> None:
    rig.ask("jobs", {"job_id": "j-1", "pick": "L2", "place": "L1"})
    rig.until(lambda: len(rig.sent) >= 3)
    rig.slow_line = True
    rig.tick(2)
    sent = len(rig.sent)
    rig.estop(True)
    assert rig.aborts[-1] == "estop"
    rig.deliver()
    assert len(rig.sent) == sent and not rig.on_line
