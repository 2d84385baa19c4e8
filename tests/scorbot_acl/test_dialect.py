"""The dialect (docs/design.md §7) as pure code: encoding, the byte parser, the session."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from scorbot_acl import dialect
from scorbot_acl.dialect import (
    AclSession,
    Line,
    PageBreak,
    Prompt,
    ReplyParser,
    SessionState,
    check_reply,
    parse_axis_counts,
    parse_cartesian,
)
from scorbot_acl.errors import AclIOError, AclValueError, ControllerError, ErrorKind
from scorbot_acl.ring import WaypointRing

# --- encoding -----------------------------------------------------------------------------


def test_commands_encode_as_ascii_ending_in_cr() -> None:
    assert dialect.encode(dialect.con()) == b"CON\r"
    assert dialect.encode(dialect.setpv("W", 3, 2, -123456)) == b"SETPV W[3] 2 -123456\r"
    assert dialect.encode(dialect.move("W", 1, 20)) == b"MOVE W[1] 20\r"
    assert dialect.encode(dialect.move("P")) == b"MOVE P\r"
    assert dialect.encode(dialect.moved("W", 2)) == b"MOVED W[2]\r"
    assert dialect.encode(dialect.dimp("W", 4)) == b"DIMP W[4]\r"
    assert dialect.encode(dialect.defp("HOMEP")) == b"DEFP HOMEP\r"
    assert dialect.encode(dialect.listpv_position()) == b"LISTPV POSITION\r"
    assert dialect.encode(dialect.abort()) == b"A\r"
    assert dialect.encode(dialect.speed(30)) == b"SPEED 30\r"
    assert dialect.encode_all([dialect.open_gripper(), dialect.close_gripper()]) == (
        b"OPEN\rCLOSE\r"
    )


@pytest.mark.parametrize(
    ("build", "word"),
    [
        (lambda: dialect.setpv("W", 1, 0, 5), "axis"),
        (lambda: dialect.setpv("W", 1, 9, 5), "axis"),
        (lambda: dialect.setpv("W", 1, 1, 10**8), "counts"),
        (lambda: dialect.setpv("W", 1, 1, True), "counts"),
        (lambda: dialect.setpv("1W", 1, 1, 5), "position name"),
        (lambda: dialect.setpv("W X", 1, 1, 5), "position name"),
        (lambda: dialect.move("W", 0), "position index"),
        (lambda: dialect.move("W", 1, 0), "duration_cs"),
        (lambda: dialect.speed(101), "speed percent"),
        (lambda: dialect.dimp("W", 0), "vector length"),
    ],
)
def test_bad_arguments_are_refused_naming_the_parameter(build: object, word: str) -> None:
    with pytest.raises(AclValueError, match=word):
        build()  # type: ignore[operator]


# --- the byte parser ------------------------------------------------------------------------

ECHO_STREAM = (
    b"SCORBOT-ER IX\r\nSYSTEM READY!\r\n>"
    b"NOECHO\r\nDone.\r\n>"
    b"LISTPV POSITION\r\n 1:100 2:-200 3:300 4:-400 5:500\r\n"
    b" X:169.31 Y:0.00 Z:504.60 P:-63.12 R:0.00\r\n>"
    b"MOVE W[1]\r\n*** POSITION NOT DEFINED\r\n>"
    b"DEFP A\r\n*** WARNING *** point already exists.\r\n>"
)
ECHO_EVENTS = [
    Line("SCORBOT-ER IX"),
    Line("SYSTEM READY!"),
    Prompt(),
    Line("NOECHO"),
    Line("Done."),
    Prompt(),
    Line("LISTPV POSITION"),
    Line("1:100 2:-200 3:300 4:-400 5:500"),
    Line("X:169.31 Y:0.00 Z:504.60 P:-63.12 R:0.00"),
    Prompt(),
    Line("MOVE W[1]"),
    Line("*** POSITION NOT DEFINED"),
    Prompt(),
    Line("DEFP A"),
    Line("*** WARNING *** point already exists."),
    Prompt(),
]
CR_ONLY_STREAM = b"Done.\r>Done.\r>\x11 1 : 7  2:8 3:  9 4:10 5:11\rX:1 Y:2 Z:3 P:4 R:5\r>"
PAGED_STREAM = b" 1:1 2:2 3:3 4:4 5:5\r\nType <cr>\r\n X:1 Y:2 Z:3 P:4 R:5\r\n>"


def _feed_split(stream: bytes, cuts: list[int]) -> list[object]:
    parser = ReplyParser()
    events: list[object] = []
    start = 0
    for cut in [*cuts, len(stream)]:
        events += parser.feed(stream[start:cut])
        start = cut
    return events


def test_parser_reads_an_echoed_crlf_stream() -> None:
    assert ReplyParser().feed(ECHO_STREAM) == ECHO_EVENTS


@pytest.mark.parametrize("stream", [ECHO_STREAM, CR_ONLY_STREAM, PAGED_STREAM])
def test_parser_gives_the_same_events_for_every_split(stream: bytes) -> None:
    whole = ReplyParser().feed(stream)
    for cut in range(len(stream) + 1):
        assert _feed_split(stream, [cut]) == whole, f"split at {cut}"
    for first in range(0, len(stream) + 1, 7):
        for second in range(first, len(stream) + 1, 5):
            assert _feed_split(stream, [first, second]) == whole
    assert _feed_split(stream, list(range(1, len(stream)))) == whole  # byte by byte


def test_parser_accepts_cr_only_and_drops_xon_xoff() -> None:
    events = ReplyParser().feed(CR_ONLY_STREAM)
    assert events[:4] == [Line("Done."), Prompt(), Line("Done."), Prompt()]
    assert isinstance(events[4], Line)
    assert parse_axis_counts([events[4].text]) == {1: 7, 2: 8, 3: 9, 4: 10, 5: 11}


def test_parser_reports_page_breaks() -> None:
    events = ReplyParser().feed(PAGED_STREAM)
    assert events == [
        Line("1:1 2:2 3:3 4:4 5:5"),
        PageBreak(),
        Line("X:1 Y:2 Z:3 P:4 R:5"),
        Prompt(),
    ]


def test_a_crlf_split_between_chunks_is_one_line_end() -> None:
    parser = ReplyParser()
    assert parser.feed(b"Done.\r") == [Line("Done.")]
    assert parser.feed(b"\n\r\n>") == [Prompt()]


def test_over_long_garbage_is_cut_into_bounded_lines() -> None:
    parser = ReplyParser(max_line=64)
    events = parser.feed(b"\xff" * 1000)
    assert len(events) == 1000 // 64
    assert all(isinstance(e, Line) and len(e.text) <= 64 for e in events)
    assert len(parser.partial) < 64


def test_a_greater_than_inside_a_line_is_not_a_prompt() -> None:
    assert ReplyParser().feed(b"a > b\r\n>") == [Line("a > b"), Prompt()]


# --- reply readers ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        " 1:100 2:-200 3:300 4:-400 5:500",
        "1: 100  2: -200  3: 300  4: -400  5: 500",
        "1 :100\t2 : -200 3:+300 4:-400 5:500",
    ],
)
def test_listpv_joint_line_in_any_spacing(text: str) -> None:
    assert parse_axis_counts([text]) == {1: 100, 2: -200, 3: 300, 4: -400, 5: 500}


def test_listpv_over_two_lines_and_cartesian() -> None:
    lines = [" 1:1 2:2 3:3", " 4:4 5:5", " X: 169.31 Y:0.00 Z:504.6 P:-63.12 R:.5"]
    assert parse_axis_counts(lines) == {1: 1, 2: 2, 3: 3, 4: 4, 5: 5}
    assert parse_cartesian(lines) == {"X": 169.31, "Y": 0.0, "Z": 504.6, "P": -63.12, "R": 0.5}


@given(
    counts=st.lists(st.integers(-999_999, 999_999), min_size=5, max_size=5),
    gaps=st.lists(st.sampled_from(["", " ", "  ", "\t"]), min_size=15, max_size=15),
)
def test_listpv_round_trip_property(counts: list[int], gaps: list[str]) -> None:
    parts = [
        f"{gaps[3 * i]}{i + 1}{gaps[3 * i + 1]}:{gaps[3 * i + 2]}{c}" for i, c in enumerate(counts)
    ]
    line = " ".join(parts)
    assert parse_axis_counts([line]) == {i + 1: c for i, c in enumerate(counts)}


# --- the session ------------------------------------------------------------------------


def test_session_pipelined_replies_without_echo() -> None:
    session = AclSession()
    commands = [dialect.setpv("W", 1, 1, 5), dialect.move("W", 1, 20), dialect.listpv_position()]
    assert session.send(commands) == b"SETPV W[1] 1 5\rMOVE W[1] 20\rLISTPV POSITION\r"
    session.receive(b">Done.\r\n>Do")  # a stale prompt first: skipped
    session.receive(b"ne.\r\n> 1:1 2:2 3:3 4:4 5:5\r\n X:1 Y:2 Z:3 P:4 R:5\r\n>")
    replies = session.pop_replies()
    assert [r.lines for r in replies] == [
        ("Done.",),
        ("Done.",),
        ("1:1 2:2 3:3 4:4 5:5", "X:1 Y:2 Z:3 P:4 R:5"),
    ]
    for reply in replies:
        check_reply(reply)
    assert session.pending == 0


def test_session_removes_the_echo() -> None:
    session = AclSession()
    session.send([dialect.con()])
    session.receive(b"con\r\nDone.\r\n>")  # echo in another case still counts as echo
    (reply,) = session.pop_replies()
    assert reply.lines == ("Done.",)


def test_session_answers_page_breaks_with_cr() -> None:
    session = AclSession()
    session.send([dialect.listpv_position()])
    cut = PAGED_STREAM.index(b"<cr>") + 4
    assert session.receive(PAGED_STREAM[:cut]) == b"\r"
    assert session.receive(PAGED_STREAM[cut:]) == b""
    (reply,) = session.pop_replies()
    assert parse_axis_counts(reply.lines) == {1: 1, 2: 2, 3: 3, 4: 4, 5: 5}


def test_session_keeps_unsolicited_lines_and_history() -> None:
    session = AclSession()
    session.receive(b"SYSTEM READY!\r\n>")
    assert list(session.unsolicited) == ["SYSTEM READY!"]
    assert session.pop_signals() == [dialect.BannerSeen("SYSTEM READY!")]
    assert session.pop_signals() == []
    session.send([dialect.con()])
    session.receive(b"Done.\r\n>")
    assert list(session.history)[-2:] == ["> CON", "< Done."]


def test_check_reply_raises_controller_error_with_axis_and_lines() -> None:
    session = AclSession()
    session.send([dialect.move("W", 1, 20)])
    session.receive(b"*** OUT OF RANGE AXIS 3\r\n>")
    (reply,) = session.pop_replies()
    with pytest.raises(ControllerError) as info:
        check_reply(reply, session.history)
    assert info.value.line == "*** OUT OF RANGE AXIS 3"
    assert info.value.axis == 3
    assert "< *** OUT OF RANGE AXIS 3" in info.value.lines


def test_check_reply_accepts_the_exists_warning_for_dimp_only() -> None:
    warning = ("*** WARNING *** point already exists.",)
    check_reply(dialect.Reply(dialect.dimp("W", 4), warning))
    with pytest.raises(AclIOError):
        check_reply(dialect.Reply(dialect.con(), warning))


def test_check_reply_flags_garbled_replies() -> None:
    with pytest.raises(AclIOError, match="unexpected reply"):
        check_reply(dialect.Reply(dialect.con(), ("Dxne.",)))
    with pytest.raises(AclIOError):
        check_reply(dialect.Reply(dialect.listpv_position(), ("1:1 2:2 3:3 4:4",)))
    check_reply(dialect.Reply(dialect.home(), ("Homing complete(robot).",)))


def test_abandoned_replies_are_matched_and_dropped() -> None:
    session = AclSession()
    session.send([dialect.listpv_position()])
    session.receive(b" 1:1 2:2")
    session.abandon()  # the caller gave up waiting
    session.send([dialect.con()])
    session.receive(b" 3:3 4:4 5:5\r\n X:1 Y:2 Z:3 P:4 R:5\r\n>Done.\r\n>")
    assert [r.lines for r in session.pop_replies()] == [("Done.",)]


# --- fault classification, strict readings, state ----------------------------------------


@pytest.mark.parametrize(
    ("line", "kind"),
    [
        ("*** IMPACT PROTECTION AXIS 2", ErrorKind.IMPACT),
        ("*** CONTROL DISABLED", ErrorKind.CONTROL_DISABLED),
        ("*** HOME NOT DONE", ErrorKind.NOT_HOMED),
        ("*** NOT HOMED", ErrorKind.NOT_HOMED),
        ("***  home  the robot first", ErrorKind.NOT_HOMED),
        ("*** POSITION NOT DEFINED", ErrorKind.NOT_DEFINED),
        ("*** OUT OF RANGE AXIS 3", ErrorKind.OUT_OF_RANGE),
        ("*** UNKNOWN COMMAND", ErrorKind.UNKNOWN_COMMAND),
        ("*** BAD PARAMETER", ErrorKind.BAD_PARAMETER),
        ("*** MOVE BUFFER FULL", ErrorKind.BUFFER_FULL),
        ("*** SOMETHING ODD", ErrorKind.OTHER),
    ],
)
def test_error_lines_are_classified(line: str, kind: ErrorKind) -> None:
    assert dialect.classify_error(line) is kind
    with pytest.raises(ControllerError) as info:
        check_reply(dialect.Reply(dialect.move("W", 1, 20), (line,)))
    assert info.value.kind is kind


@pytest.mark.parametrize(
    "lines",
    [
        (" 1:1 2:-2 3:3 4:4 5:5", " X:1.00 Y:2 Z:3 P:4 R:.5"),
        ("1 :\t1  2: -2", "3:3 4:4 5:5 6:7"),
        (" 1:1 2:-2 3:3 4:4 5:5",),
    ],
)
def test_parse_position_accepts_axes_and_cartesian_only(lines: tuple[str, ...]) -> None:
    assert dialect.parse_position(lines).counts == (1, -2, 3, 4, 5)


@pytest.mark.parametrize(
    "lines",
    [
        (" 1:1 2:-2 3;3 4:4 5:5",),  # a broken token
        (" 1:1 2:-2 3:3 4:4",),  # an axis missing
        (" 1:1 2:-2 3:3 4:4 5:5 3:9",),  # an axis twice
        (" 1:1 2:-2 3:3 4:4 5:5", " X:1.00", " 3:9"),  # a third line
        (" 1:1 2:-2 3:3 4:4 5:5 Done.",),  # other text
        (" 1:1 2:-2 3:3 4:4 5:5\x01",),  # a non-printable byte
        (" 1:1 2:-2 3:3.5 4:4 5:5",),  # not an integer
    ],
)
def test_parse_position_refuses_anything_else(lines: tuple[str, ...]) -> None:
    with pytest.raises(AclIOError):
        dialect.parse_position(lines)
    with pytest.raises(AclIOError, match="garbled"):
        check_reply(dialect.Reply(dialect.listpv_position(), lines))


def _state(session: AclSession) -> SessionState:
    """The state now (a call, so that the type checker does not narrow it between steps)."""
    return session.state


def test_session_states() -> None:
    session = AclSession()
    assert _state(session) is SessionState.READY
    session.send([dialect.con()])
    assert _state(session) is SessionState.AWAITING_REPLY
    session.receive(b"Done.\r\n>")
    assert _state(session) is SessionState.READY
    session.send([dialect.listpv_position()])
    session.lose_step("reply timeout")
    assert _state(session) is SessionState.NEEDS_SYNC
    assert session.out_of_step_reason == "reply timeout"
    with pytest.raises(AclIOError, match="out of step"):
        session.send([dialect.con()])
    session.begin_sync()
    session.send([dialect.noecho()], sync=True)
    session.receive(b"Done.\r\n>")
    assert [r.lines for r in session.pop_replies()] == [("Done.",)]
    session.synced()
    assert _state(session) is SessionState.READY
    session.fail("EIO")
    assert _state(session) is SessionState.ERROR
    with pytest.raises(AclIOError, match="link failed"):
        session.send([dialect.noecho()], sync=True)
    session.reset()
    assert _state(session) is SessionState.NEEDS_SYNC


def test_a_bare_prompt_answers_noecho_until_the_controller_says_done() -> None:
    session = AclSession()
    session.send([dialect.noecho()])
    session.receive(b">")
    assert [r.lines for r in session.pop_replies()] == [()]
    session.send([dialect.noecho(), dialect.noecho()])
    session.receive(b"Done.\r\n>")  # this controller answers Done.
    session.receive(b">")  # a stale prompt: no longer an answer
    assert session.pending == 1
    session.receive(b"Done.\r\n>")
    assert [r.lines for r in session.pop_replies()] == [("Done.",), ("Done.",)]
    assert session.echo_answers_done


def test_the_session_signals_what_nobody_asked_for() -> None:
    session = AclSession()
    session.receive(b"*** IMPACT PROTECTION AXIS 4\r\n>")
    signals = session.pop_signals()
    assert signals == [
        dialect.ErrorLine("*** IMPACT PROTECTION AXIS 4", ErrorKind.IMPACT, 4),
    ]


# --- the ring of waypoint slots -----------------------------------------------------------


def test_the_ring_sends_only_changed_axes_of_each_slot() -> None:
    ring = WaypointRing("W", 2, 5)
    assert ring.vector_length == 22
    first = ring.plan((1, 2, 3, 4, 5), 20)
    assert first.slot == 1 and first.index == 11 and first.axes == (1, 2, 3, 4, 5)
    assert first.setpvs[0].text == "SETPV W[11] 1 1" and first.move.text == "MOVE W[11] 20"
    assert first.readback.text == "LISTPV W[11]" and not first.verified
    assert ring.record(first, (1, 2, 3, 4, 5)) == ()  # the read-back matched
    second = ring.plan((1, 2, 3, 4, 5), 20)
    assert second.slot == 2 and second.axes == (1, 2, 3, 4, 5)  # slot 2 is still unknown
    third = ring.plan((1, 2, 9, 4, 5), 20)
    assert third.slot == 1 and third.axes == (3,)
    # the read-back shows a digit the controller stored wrong: only that axis again
    assert ring.record(third, (1, 2, 8, 4, 5)) == (3,)
    assert ring.replan(third).axes == (3,) and ring.held(1) == (1, 2, 8, 4, 5)
    assert ring.record(third, None) == (1, 2, 3, 4, 5)  # a garbled read-back: all unknown
    ring.forget(1)
    assert ring.plan((1, 2, 9, 4, 5), 20).slot == 2
    assert ring.plan((1, 2, 9, 4, 5), 20).axes == (1, 2, 3, 4, 5)


def test_slot_indices_differ_in_both_digits() -> None:
    """One garbled or lost character of a slot's index never names another slot."""
    ring = WaypointRing("W", 9, 5)
    indices = {str(ring.index(s)) for s in range(1, 10)}
    for text in indices:
        for i in range(len(text)):
            dropped = text[:i] + text[i + 1 :]
            assert dropped not in indices
            for c in "0123456789":
                changed = text[:i] + c + text[i + 1 :]
                assert changed == text or changed not in indices


@given(
    steps=st.lists(
        st.tuples(
            st.lists(st.integers(-3, 3), min_size=5, max_size=5),
            st.lists(st.sampled_from(["ok", "lost", "garbled_digit"]), min_size=5, max_size=5),
            st.booleans(),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_the_ring_moves_only_to_what_a_read_back_showed(
    steps: list[tuple[list[int], list[str], bool]],
) -> None:
    """Whatever happens to each SETPV on the way, the ring says "verified" only for
    a slot the controller holds exactly the counts of (the read-back is the truth)."""
    unknown = 999  # never a commanded value
    ring = WaypointRing("W", 3, 5)
    controller = {slot: [unknown] * 5 for slot in (1, 2, 3)}
    for counts, fates, readback_ok in steps:
        tick = ring.plan(counts, 20)
        for _ in range(3):
            if tick.verified:
                assert controller[tick.slot] == counts
                break
            for axis in tick.axes:
                fate = fates[axis - 1]
                if fate == "ok":
                    controller[tick.slot][axis - 1] = counts[axis - 1]
                elif fate == "garbled_digit":
                    controller[tick.slot][axis - 1] = counts[axis - 1] + 10
            stored = tuple(controller[tick.slot]) if readback_ok else None
            wrong = ring.record(tick, stored)
            if not wrong:
                assert controller[tick.slot] == counts
            tick = ring.replan(tick)
            fates = ["ok"] * 5
