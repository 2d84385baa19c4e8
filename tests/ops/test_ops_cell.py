"""The operator tools against a real service and a hostile robot on a real Zenoh cell.

Robot r1 is a real ``Service`` on its emulated controller; "r2" is a hostile
Zenoh session that holds r2's liveliness token and answers r2's status with
an oversized reply, malformed JSON, an error or nothing (``conftest.py``).
The tools run as the command line does (``args.func``), in a worker thread.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import threading
import time
from pathlib import Path

import pytest

from spp_service.cli import ops, recovery
from spp_service.errors import ServiceError
from spp_service.ops.client import ConnectOptions, OperatorClient, ServiceReplyError
from spp_service.wire import messages as msg

from .conftest import CELL, Behaviour, OpsCell

pytestmark = pytest.mark.timeout(600)  # a hang guard, not a measurement


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spp")
    sub = parser.add_subparsers(dest="command", required=True)
    ops.register(sub)
    recovery.register(sub)
    return parser


_LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d \[")


def _out(text: str) -> str:
    """What a command printed, without the log lines of the service in this process."""
    return "\n".join(line for line in text.splitlines() if not _LOG_LINE.match(line))


async def spp(*argv: str) -> int:
    """Run ``spp ARGV`` (the operator commands) in a worker thread; its exit status."""
    args = _parser().parse_args(argv)
    status: int = await asyncio.to_thread(args.func, args)
    return status


def _client(cell: OpsCell, requester: str = "test-client") -> OperatorClient:
    options = ConnectOptions(
        endpoints=(cell.endpoint,), mode="peer", timeout_s=3.0, requester=requester
    )
    return OperatorClient(CELL, options)


async def _r1_mode(cell: OpsCell, mode: msg.Mode) -> None:
    """Wait for a state of r1 in ``mode`` (from a subscription of our own)."""
    with _client(cell, "watcher") as client:
        _, missing = await asyncio.to_thread(
            client.wait_states, ["r1"], lambda s: s.mode == mode, 30.0
        )
    assert not missing, f"r1 never {mode.value}"


@pytest.mark.parametrize("behaviour", ["oversized", "malformed"])
async def test_estop_is_sent_and_released_whatever_a_broken_robot_answers(
    cell: OpsCell, behaviour: Behaviour, capsys: pytest.CaptureFixture[str]
) -> None:
    cell.hostile.behaviour = behaviour
    await _r1_mode(cell, msg.Mode.IDLE)
    status = await spp("estop", "on", *cell.flags(), "--reason", "test")
    out, err = (_out(t) for t in capsys.readouterr())
    # r2 (no state ever) cannot confirm: exit 1, named; r1 stopped all the same.
    assert status == ops.EXIT_REFUSED, err
    assert "e-stop engage sent as" in out and "confirmed by r1 estopped" in out
    assert "engaged" not in out  # not every robot said so
    assert "NOT confirmed" in err and "r2 (no state seen)" in err
    await _r1_mode(cell, msg.Mode.ESTOPPED)
    status = await spp("estop", "off", *cell.flags())
    out, err = (_out(t) for t in capsys.readouterr())
    assert status == ops.EXIT_REFUSED and "release sent" in out and "r2" in err
    await _r1_mode(cell, msg.Mode.IDLE)


@pytest.mark.parametrize("behaviour", ["oversized", "malformed", "error", "silent"])
async def test_status_shows_the_others_and_names_the_broken_robot(
    cell: OpsCell, behaviour: Behaviour, capsys: pytest.CaptureFixture[str]
) -> None:
    cell.hostile.behaviour = behaviour
    await _r1_mode(cell, msg.Mode.IDLE)
    status = await spp("status", *cell.flags())
    out, err = (_out(t) for t in capsys.readouterr())
    assert status == ops.EXIT_REFUSED, err
    lines = out.splitlines()
    r1 = next(line for line in lines if line.startswith("r1 "))
    assert r1.split()[:3] == ["r1", "yes", "idle"]
    r2 = next(line for line in lines if line.startswith("r2 "))
    assert "STATUS NOT READ" in r2
    expected = {
        "oversized": "too_large",
        "malformed": "bad_json",
        "error": "compromised",
        "silent": "did not answer",
    }[behaviour]
    assert expected in r2, r2
    assert "r2" in err
    status = await spp("status", *cell.flags(), "--json")
    document = json.loads(_out(capsys.readouterr().out))
    assert status == ops.EXIT_REFUSED
    assert set(document["robots"]) == {"r1"} and set(document["broken"]) == {"r2"}


async def test_requests_name_their_sender_in_the_key_and_fall_back_to_the_bare_key(
    cell: OpsCell,
) -> None:
    cell.hostile.behaviour = "good"
    with _client(cell, "alice-7") as client:
        # r2 (the hostile session) declares the suffixed key: asked there, named.
        status = await asyncio.to_thread(client.status, "r2")
        assert "r2" in status
        # r1's service declares only the bare key of the first contract: the
        # suffixed query finds no queryable and the bare one answers.
        accepted = await asyncio.to_thread(client.dispatch, "r1", "L1", "L2", "named-job-1")
        assert accepted.job_id == "named-job-1"
        report = await asyncio.to_thread(client.status_report)
    with cell.hostile.lock:
        keys = list(cell.hostile.keys)
    assert (f"spp/{CELL}/robots/r2/status/alice-7", "alice-7") in keys
    assert set(report.robots) == {"r1", "r2"} and not report.broken


async def test_an_unknown_robot_is_named_with_the_known_ones(
    cell: OpsCell, capsys: pytest.CaptureFixture[str]
) -> None:
    await _r1_mode(cell, msg.Mode.IDLE)
    status = await spp("dispatch", *cell.flags(), "--robot", "r9", "--pick", "L1", "--place", "L2")
    err = capsys.readouterr().err
    assert status == ops.EXIT_USAGE, err
    assert "robot 'r9' is not in cell" in err and "r1, r2" in err
    assert "observer" not in err
    status = await spp("status", "--cell", "nosuchcell", *cell.flags()[2:])
    err = capsys.readouterr().err
    assert status == ops.EXIT_UNREACHABLE and f"cells seen there: {CELL}" in err


def _is_log_event(line: str) -> bool:
    """A structlog event of the service running in this process (it logs to the same stderr)."""
    try:
        doc = json.loads(line)
    except ValueError:
        return False
    return isinstance(doc, dict) and "event" in doc


async def test_refusals_are_words_and_json_only_with_json(
    cell: OpsCell, capsys: pytest.CaptureFixture[str]
) -> None:
    await _r1_mode(cell, msg.Mode.IDLE)
    argv = ("dispatch", *cell.flags(), "--robot", "r1", "--pick", "L3", "--place", "L2")
    assert await spp(*argv) == ops.EXIT_REFUSED
    out, err = (_out(t) for t in capsys.readouterr())
    said = "\n".join(line for line in err.splitlines() if not _is_log_event(line))
    assert out == "" and "r1 refused:" in said and "(unknown_table)" in said and "{" not in said
    assert await spp(*argv, "--json") == ops.EXIT_REFUSED
    assert json.loads(_out(capsys.readouterr().out))["error"] == "unknown_table"


async def _r1_estop(client: OperatorClient, engage: bool, reason: str | None) -> None:
    """Put the e-stop (or its release) and wait until r1 says so (its states alone)."""
    await asyncio.to_thread(client.estop, engage, reason)
    _, missing = await asyncio.to_thread(
        client.wait_states,
        ["r1"],
        lambda s: (s.mode == msg.Mode.ESTOPPED) == engage,
        60.0,  # a hang guard
        lambda: client.estop(engage, reason),  # repeated, as OperatorClient.stop does
    )
    assert not missing, f"r1 never {'estopped' if engage else 'released'}"


async def test_job_ids_are_printed_whole_and_cancel_takes_a_unique_prefix(
    cell: OpsCell, capsys: pytest.CaptureFixture[str]
) -> None:
    cell.hostile.behaviour = "good"
    await _r1_mode(cell, msg.Mode.IDLE)
    with _client(cell) as client:
        # r1's queue held by the e-stop (r2, no state ever, would never confirm one)
        await _r1_estop(client, True, "hold the queue")
        long_ids = [f"a-rather-long-job-identifier-{n}" for n in ("one", "two")]
        for job_id in long_ids:
            await asyncio.to_thread(client.dispatch, "r1", "L1", "L2", job_id)
    assert await spp("status", *cell.flags(), "--robot", "r1") == 0
    out = _out(capsys.readouterr().out)
    assert all(job_id in out for job_id in long_ids)
    assert await spp("cancel", *cell.flags(), "a-rather-long") == ops.EXIT_USAGE
    assert "several job ids" in capsys.readouterr().err
    assert await spp("cancel", *cell.flags(), "a-rather-long-job-identifier-t") == 0
    assert "job a-rather-long-job-identifier-two cancelled" in _out(capsys.readouterr().out)
    with _client(cell) as client:
        left = await asyncio.to_thread(client.status, "r1")
        await _r1_estop(client, False, None)
    assert [e.job_id for e in left["r1"].reply.queue] == [long_ids[0]]


async def test_the_dispatcher_retries_busy_and_never_ends_on_it(cell: OpsCell) -> None:
    from spp_service.cellrun.dispatcher import Dispatcher, PlannedJob
    from spp_service.service.intake import RateLimit

    cell.hostile.withdraw_token()  # r1 would hold for a peer alive without states
    # A slow bucket (one request per 5 s per querier), so that the flood below empties
    # it for the dispatcher's name for sure; the service's own busy answer does the rest.
    slow = RateLimit(rate_per_s=0.2, burst=1.0)
    controller = getattr(cell.service, "controller", None)  # the service's pure core
    if controller is not None and hasattr(controller, "rate"):
        controller.rate = slow
    else:
        cell.service._rate = slow
    await _r1_mode(cell, msg.Mode.IDLE)
    name = "cell-4242"
    job = PlannedJob(robot="r1", job_id="flooded-1", pick="L1", place="L2", delay_s=0.0)
    with _client(cell, name) as client, _client(cell, name) as flooder:
        dispatcher = Dispatcher(client, {"r1": [job]}, retry_s=0.05)
        loop = asyncio.get_running_loop()
        sub = client.subscribe_events(
            lambda e, _t: loop.call_soon_threadsafe(dispatcher.on_event, e)
        )
        outcome = dispatcher.tally.outcomes["flooded-1"]

        flooded = threading.Event()

        def flood() -> None:
            # job requests under the dispatcher's own name, faster than its 50 a
            # second, until the dispatcher was answered busy at least once
            deadline = time.monotonic() + 60
            while outcome.busy_replies == 0 and time.monotonic() < deadline:
                try:
                    flooder.dispatch("r1", "L3", "L2", timeout_s=1.0)
                except ServiceReplyError as exc:
                    if exc.code == "busy":
                        flooded.set()  # the name's bucket is empty: the dispatcher may start
                except ServiceError:
                    pass
            flooded.set()

        with sub:
            flooding = asyncio.create_task(asyncio.to_thread(flood))
            await asyncio.to_thread(flooded.wait, 60)
            run = asyncio.create_task(dispatcher.run())
            await flooding
            async with asyncio.timeout(90):
                await run
    assert outcome.event == "done", outcome
    assert outcome.busy_replies >= 1 and outcome.send_attempts >= 2


async def test_journal_repair_of_nothing_refuses_and_creates_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "no-such-state"
    assert await spp("journal", "repair", "--state-dir", str(missing)) == ops.EXIT_REFUSED
    assert "nothing to repair" in capsys.readouterr().err
    assert not missing.exists()
    empty = tmp_path / "state"
    empty.mkdir()
    assert await spp("journal", "repair", "--state-dir", str(empty)) == ops.EXIT_REFUSED
    assert "no journal" in capsys.readouterr().err
    assert list(empty.iterdir()) == []


@pytest.mark.parametrize("behaviour", ["oversized", "malformed"])
async def test_the_console_stops_first_and_shows_the_others_queues(
    cell: OpsCell, behaviour: Behaviour
) -> None:
    from spp_service.console.live import LiveCell
    from spp_service.console.scene import Scene
    from spp_service.model.cell import load_cell

    cell.hostile.behaviour = behaviour
    await _r1_mode(cell, msg.Mode.IDLE)
    with _client(cell, "console-1") as client:
        live = LiveCell(client, Scene.from_cell(load_cell("paper-1.1"), name=CELL), 1.0)
        await live.start()
        try:
            sent = await live.estop(True, "operator console")
            assert sent == {"engage": True, "sent": True, "by": "console-1"}
            await _r1_mode(cell, msg.Mode.ESTOPPED)
            await asyncio.to_thread(client.dispatch, "r1", "L1", "L2", "console-held-1")
            await live.poll_once()
            frame = live.frame()
            assert [e["job_id"] for e in frame["robots"]["r1"]["queue"]] == ["console-held-1"]
            assert frame["estop"] and frame["estop_by"] == "console-1"
            assert "status of r2 not read" in frame["note"], frame["note"]
            await asyncio.to_thread(client.cancel, "r1", "console-held-1")
            await live.estop(False, "released from the operator console")
            await _r1_mode(cell, msg.Mode.IDLE)
        finally:
            await live.close()
