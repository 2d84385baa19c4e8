"""Who dispatched a job: the requester's identity goes from the request to intake and
into the journal's audit, through the controller and through the shell's executor.

The controller runs on a fake clock against a real journal in a temporary folder;
the executor test runs the real :class:`~spp_service.service.executor.Executor`
with the journal on its own thread. Nothing here sleeps or opens a port.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from spp_service.model.cell import Cell
from spp_service.planner.step import StepParams
from spp_service.service import actions as act
from spp_service.service.arm import Arm, Opened, Reading
from spp_service.service.arm_link import ArmLink
from spp_service.service.build import load_parts
from spp_service.service.config import parse_config
from spp_service.service.controller import RobotController
from spp_service.service.executor import Executor
from spp_service.service.intake import Intake, take_job
from spp_service.service.journal import Journal, JournalThread
from spp_service.service.motion import StrategyLookup
from spp_service.wire import messages as m

PERIOD_S = 0.2
NOW = 100.0
WALL = 1.8e9

Parts = tuple[Cell, StrategyLookup, StepParams]


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> Parts:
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
    return load_parts(config)


def started_controller(parts: Parts, journal: Journal) -> tuple[RobotController, list[act.Action]]:
    """A controller that opened its arm at table L1 (what it asked for on the way)."""
    cell, lookup, params = parts
    ctl = RobotController(
        cell, "r1", params, lookup, period_s=PERIOD_S, stale_after_s=2.0, wall=lambda: WALL
    )
    ctl.restore(estop=None, fault=None, needs_home=False, unfinished=journal.unfinished())
    ctl.start_arm(False)
    q = np.asarray(cell.spot("r1", "L1"), dtype=np.float64)
    out = ctl.started(NOW, Opened(Reading(q, NOW)), int(WALL / PERIOD_S))
    return ctl, out


def job(job_id: str) -> bytes:
    return json.dumps({"job_id": job_id, "pick": "L2", "place": "L1"}).encode()


@dataclass
class Shell:
    """Carries out the journal's part of the controller's actions at once, as the
    executor does (intake as the action's requester), and records the replies."""

    ctl: RobotController
    journal: Journal
    intakes: list[Intake] = field(default_factory=list)
    replies: list[tuple[bool, dict[str, object]]] = field(default_factory=list)

    def run(self, actions: list[act.Action]) -> None:
        for action in actions:
            if isinstance(action, act.TakeJob):
                result = take_job(
                    action.payload,
                    self.ctl.robot,
                    self.ctl.tables,
                    self.journal,
                    identity=action.identity,
                )
                self.intakes.append(result)
                self.run(self.ctl.job_taken(action.ticket, result, None))
            elif isinstance(action, act.JournalCall):
                result_of = getattr(self.journal, action.method)(*action.args)
                self.run(self.ctl.journal_done(action.ticket, True, result_of, None))
            elif isinstance(action, act.Reply):
                self.replies.append((action.ok, json.loads(action.payload)))


def test_a_jobs_request_is_handed_to_intake_as_its_requester(parts: Parts, tmp_path: Path) -> None:
    journal = Journal(tmp_path / "state")
    ctl, _ = started_controller(parts, journal)
    out = ctl.job_request(object(), "bob", job("j-1"), NOW)
    takes = [a for a in out if isinstance(a, act.TakeJob)]
    assert [t.identity for t in takes] == ["bob"]
    bare = ctl.job_request(object(), m.ANONYMOUS, job("j-2"), NOW)
    assert [a.identity for a in bare if isinstance(a, act.TakeJob)] == ["anonymous"]
    journal.close()


def test_the_audit_names_who_dispatched_each_job(parts: Parts, tmp_path: Path) -> None:
    journal = Journal(tmp_path / "state")
    ctl, out = started_controller(parts, journal)
    shell = Shell(ctl, journal)
    shell.run(out)
    shell.run(ctl.job_request(object(), "bob", job("j-1"), NOW))
    shell.run(ctl.job_request(object(), "carol", job("j-2"), NOW))
    shell.run(ctl.job_request(object(), m.ANONYMOUS, job("j-3"), NOW))
    assert [ok for ok, _ in shell.replies] == [True, True, True]
    assert [i.identity for i in shell.intakes] == ["bob", "carol", "anonymous"]
    dispatched = [(who, job_id) for who, what, job_id, _ in journal.audit() if what == "dispatched"]
    assert dispatched == [("bob", "j-1"), ("carol", "j-2"), ("anonymous", "j-3")]
    journal.close()


def test_a_refused_request_is_not_audited_and_intake_knows_who_sent_it(
    parts: Parts, tmp_path: Path
) -> None:
    journal = Journal(tmp_path / "state")
    ctl, out = started_controller(parts, journal)
    shell = Shell(ctl, journal)
    shell.run(out)
    bad = json.dumps({"job_id": "j-9", "pick": "L9", "place": "L1"}).encode()
    shell.run(ctl.job_request(object(), "dave", bad, NOW))
    assert [(ok, reply["error"]) for ok, reply in shell.replies] == [(False, "unknown_table")]
    assert [i.identity for i in shell.intakes] == ["dave"]
    assert not [row for row in journal.audit() if row[1] == "dispatched"]
    journal.close()


@dataclass
class Query:
    """A query's reply end (what the executor answers)."""

    got: list[tuple[bool, bytes]] = field(default_factory=list)

    def reply(self, payload: bytes) -> None:
        self.got.append((True, payload))

    def reply_err(self, payload: bytes) -> None:
        self.got.append((False, payload))


def _no_arm() -> Arm:
    raise AssertionError("intake never opens the arm")


async def test_the_executor_runs_intake_on_the_journal_thread_as_the_requester(
    parts: Parts, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    thread = JournalThread()
    journal = await thread.run(Journal, tmp_path / "state")
    ctl, _ = started_controller(parts, journal)
    executor = Executor(ctl, ArmLink(_no_arm))
    executor.journal, executor.thread = journal, thread
    taken: list[Intake | None] = []
    job_taken = ctl.job_taken

    def recording(ticket: int, result: Intake | None, error: str | None) -> list[act.Action]:
        taken.append(result)
        return job_taken(ticket, result, error)

    monkeypatch.setattr(ctl, "job_taken", recording)
    bob, anonymous = Query(), Query()
    try:
        async with asyncio.TaskGroup() as tg:  # ends once intake and its audit are done
            executor.start(tg)
            executor.do(ctl.job_request(bob, "bob", job("j-1"), NOW))
            executor.do(ctl.job_request(anonymous, m.ANONYMOUS, job("j-2"), NOW))
        assert [ok for ok, _ in bob.got + anonymous.got] == [True, True]
        assert [t.identity if t else None for t in taken] == ["bob", "anonymous"]
        audit = await thread.run(journal.audit)
        dispatched = [(who, job_id) for who, what, job_id, _ in audit if what == "dispatched"]
        assert dispatched == [("bob", "j-1"), ("anonymous", "j-2")]
    finally:
        await thread.run(journal.close)
        thread.close()
