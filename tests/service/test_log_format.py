"""Log lines an integrator can read: one format per stream, priorities for journald."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import structlog

from sim_backend.pty_controller import SimController
from spp_service.cli import common
from spp_service.model.cell import load_cell

ROOT = Path(__file__).resolve().parents[2]
SPP = [sys.executable, "-m", "spp_service.cli.main"]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}"}


def _bad_config(tmp_path: Path) -> Path:
    path = tmp_path / "r1.toml"
    path.write_text('robot = "r1"\nstate_dir = "s"\n[cell]\nname = "lab"\n[serial]\nport = 5\n')
    return path


def _spp(*args: str, stderr: object = subprocess.PIPE, env: dict[str, str] = ENV) -> str:
    result = subprocess.run(
        [*SPP, *args], stdout=subprocess.PIPE, stderr=stderr, text=True, timeout=60, env=env,
        check=False,
    )  # fmt: skip
    assert result.returncode == 2
    return result.stderr or ""


def test_journald_lines_carry_the_syslog_priority(tmp_path: Path) -> None:
    err = _spp("config", "check", str(_bad_config(tmp_path)), "--log-format", "journald")
    lines = err.splitlines()
    assert lines and all(line.startswith("<3>{") for line in lines), err
    event = json.loads(lines[0][3:])
    assert event["level"] == "error" and "serial.port = 5" in event["message"]


def test_json_asked_for_has_nothing_plain_mixed_in(tmp_path: Path) -> None:
    err = _spp("--log-format=json", "config", "check", str(_bad_config(tmp_path)))
    for line in err.splitlines():
        assert json.loads(line)["level"] == "error"
    # a tool off a terminal logs JSON, and its error line stays the text scripts read
    assert _spp("config", "check", str(_bad_config(tmp_path))).startswith("spp: error:")
    assert _spp("--log-format=console", "config", "check", str(_bad_config(tmp_path))).startswith(
        "spp: error:"
    )


def test_the_service_writes_json_only_off_a_terminal(tmp_path: Path) -> None:
    err = _spp("service", "--config", str(_bad_config(tmp_path)))
    lines = err.splitlines()
    assert lines
    for line in lines:
        event = json.loads(line)
        assert event["level"] == "error" and "serial.port = 5" in event["message"]


def test_stderr_on_the_journal_picks_journald(tmp_path: Path) -> None:
    log = tmp_path / "stderr"
    with log.open("w") as out:
        st = os.fstat(out.fileno())
        env = {**ENV, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        _spp("config", "check", str(_bad_config(tmp_path)), stderr=out, env=env)
    assert log.read_text().startswith("<3>")
    # another stream (a child's redirected stderr) is not the journal
    assert not common.journal_stream(io.StringIO(), {"JOURNAL_STREAM": "1:2"})


@pytest.mark.parametrize(
    ("level", "prefix"), [("info", "<6>"), ("warning", "<4>"), ("error", "<3>")]
)
def test_priorities(level: str, prefix: str) -> None:
    line = common.JournaldRenderer()(None, level, {"event": "x", "level": level})
    assert line.startswith(prefix + "{")


def test_a_failing_stderr_never_stops_the_logger(monkeypatch: pytest.MonkeyPatch) -> None:
    class Broken(io.StringIO):
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self) -> None:
            raise BrokenPipeError(32, "Broken pipe")

    common.configure_logging(1, "json")
    try:
        before = common._CurrentStderr.dropped
        monkeypatch.setattr(sys, "stderr", Broken())
        structlog.get_logger("test").error("service.failed", error="x")
        common.say("still here")
        closed = io.StringIO()
        closed.close()
        monkeypatch.setattr(sys, "stderr", closed)
        structlog.get_logger("test").info("service.ready")
        assert common._CurrentStderr.dropped >= before + 3
    finally:
        monkeypatch.undo()
        common.configure_logging(0, "console")


# --- the native journal: fields, and stderr when its socket is absent ----------------------


def test_journal_fields_name_every_key_in_upper_case() -> None:
    fields = common.journal_fields(
        {"event": "driver.failed", "robot": "r1", "elapsed-s": 1.5, "ok": True, "q": [0.1, 2],
         "priority": "mine", "_pid": 1, "level": "error", "timestamp": "t",
         "exception": "Traceback ...\nValueError: x", "pathname": "/a/b.py", "lineno": 7,
         "func_name": "run"}
    )  # fmt: skip
    got = dict(fields)
    assert got["PRIORITY"] == "3" and got["SYSLOG_IDENTIFIER"] == "spp"
    assert got["EVENT"] == "driver.failed" and got["ROBOT"] == "r1" and got["LEVEL"] == "error"
    assert got["ELAPSED_S"] == "1.5" and got["OK"] == "true" and got["Q"] == "[0.1, 2]"
    assert got["SPP_PRIORITY"] == "mine" and got["SPP__PID"] == "1"  # never journald's own
    assert (got["CODE_FILE"], got["CODE_LINE"], got["CODE_FUNC"]) == ("/a/b.py", "7", "run")
    assert got["EXCEPTION"].endswith("ValueError: x")
    assert got["MESSAGE"].splitlines() == [
        'driver.failed robot=r1 elapsed-s=1.5 ok=true q="[0.1, 2]" priority=mine _pid=1',
        "Traceback ...",
        "ValueError: x",
    ]
    assert [k for k, _ in fields].count("PRIORITY") == 1
    said = dict(common.journal_fields({"event": "spp.error", "message": "spp: error: x"}))
    assert said["MESSAGE"] == "spp: error: x" and "SPP_MESSAGE" not in said
    for level, priority in (("warning", "4"), ("info", "6"), ("debug", "7"), ("critical", "2")):
        assert dict(common.journal_fields({"event": "e", "level": level}))["PRIORITY"] == priority
    assert common.journal_field_name("x" * 80) == "X" * 64


def test_without_its_socket_journal_falls_back_to_priority_lines(tmp_path: Path) -> None:
    env = {**ENV, common.JOURNAL_SOCKET_ENV: str(tmp_path / "no-journal")}
    for argv in (
        ["config", "check", str(_bad_config(tmp_path)), "--log-format", "journal"],
        ["--log-format=journal", "service", "--config", str(_bad_config(tmp_path))],
    ):
        lines = _spp(*argv, env=env).splitlines()
        assert all(line.startswith(("<3>{", "<4>{")) for line in lines), lines
        warning = json.loads(lines[0][3:])
        assert lines[0].startswith("<4>") and warning["event"] == "log.journal_unavailable"
        assert warning["socket"] == str(tmp_path / "no-journal"), warning
        assert "No such file" in warning["detail"], warning
        # said once, though the service configures its logging twice
        events = [json.loads(line[3:]) for line in lines]
        assert [e["event"] for e in events].count("log.journal_unavailable") == 1, lines
        assert any("serial.port = 5" in e.get("message", "") for e in events[1:]), lines


def _read_datagram(data: bytes) -> dict[str, str]:
    """The fields of one native-protocol datagram (systemd.io JOURNAL_NATIVE_PROTOCOL)."""
    out: dict[str, str] = {}
    while data:
        head, _, data = data.partition(b"\n")
        if b"=" in head:
            key, _, value = head.partition(b"=")
        else:
            size = int.from_bytes(data[:8], "little")
            key, value, data = head, data[8 : 8 + size], data[9 + size :]
        out[key.decode()] = value.decode()
    return out


def test_a_journal_that_goes_away_sends_the_events_to_stderr(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "journal.socket"
    journal = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    journal.bind(str(path))
    journal.settimeout(60)  # a guard: nothing sent fails the test instead of hanging it
    monkeypatch.setenv(common.JOURNAL_SOCKET_ENV, str(path))
    try:
        assert common.configure_logging(1, "journal") == "journal"
        log = structlog.get_logger("test")
        log.warning("peer.stale", robot="r2", detail="line one\nline two")
        entry = _read_datagram(journal.recv(65536))
        assert entry["PRIORITY"] == "4" and entry["EVENT"] == "peer.stale", entry
        assert entry["ROBOT"] == "r2" and entry["DETAIL"] == "line one\nline two", entry
        assert entry["CODE_FUNC"] == "test_a_journal_that_goes_away_sends_the_events_to_stderr"
        assert entry["CODE_FILE"] == __file__ and int(entry["CODE_LINE"]) > 0
        common.say("spp: error: bad", level="error")
        said = _read_datagram(journal.recv(65536))
        assert said["MESSAGE"] == "spp: error: bad" and said["PRIORITY"] == "3", said
        assert said["CODE_FILE"] == __file__, said  # the caller of say(), not common.py
        assert capsys.readouterr().err == ""
        journal.close()
        path.unlink()  # journald stopped: its socket is gone
        log.error("driver.failed", robot="r1")
        log.error("driver.failed", robot="r1")
        lines = capsys.readouterr().err.splitlines()
        assert len(lines) == 3, lines
        assert lines[0].startswith("<4>{") and "log.journal_unavailable" in lines[0], lines
        for line in lines[1:]:
            assert line.startswith("<3>{") and json.loads(line[3:])["robot"] == "r1", line
        # journald back (a new socket at the path): the entries go there again, by themselves
        journal = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        journal.bind(str(path))
        journal.settimeout(60)
        log.info("service.ready", robot="r1")
        assert _read_datagram(journal.recv(65536))["EVENT"] == "service.ready"
        assert capsys.readouterr().err == ""
    finally:
        journal.close()
        common.configure_logging(0, "console")


def test_version() -> None:
    result = subprocess.run(
        [*SPP, "--version"], capture_output=True, text=True, timeout=60, env=ENV, check=False
    )
    assert result.returncode == 0
    from spp_service import __version__

    assert result.stdout.strip() == f"spp {__version__}"


# --- a real systemd-journald ---------------------------------------------------------------

JOURNALD = next(
    (p for p in ("/usr/lib/systemd/systemd-journald", "/lib/systemd/systemd-journald")
     if Path(p).exists()),
    None,
)  # fmt: skip

#: Run in a private mount namespace as root: a systemd-journald of its own (its sockets and
#: its runtime journal on a fresh /run, the journal's files in the test's folder), then each
#: command with stdout and stderr on a journal stream exactly as systemd connects a unit's
#: (sd-daemon(3) stream header, ``JOURNAL_STREAM``), a service stopped by SIGTERM once READY.
_JOURNAL_DRIVER = r"""
import json, os, signal, socket, subprocess, sys, time

def stream(identifier, unit):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect("/run/systemd/journal/stdout")
    sock.sendall(f"{identifier}\n{unit}\n6\n1\n0\n0\n0\n".encode())
    sock.shutdown(socket.SHUT_RD)
    return sock

def run(step):
    sock = stream(step["identifier"], step["unit"])
    st = os.fstat(sock.fileno())
    env = {**step["env"], "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
    notify = None
    if step["notify"]:
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        notify.bind(b"\0" + step["notify"].encode())
        env["NOTIFY_SOCKET"] = "@" + step["notify"]
    proc = subprocess.Popen(step["argv"], stdin=subprocess.DEVNULL, stdout=sock, stderr=sock,
                            env=env)
    sock.close()
    try:
        if notify is not None:
            notify.settimeout(1.0)
            deadline = time.monotonic() + 120
            while True:
                assert proc.poll() is None, f"{step['argv']} ended with {proc.returncode}"
                assert time.monotonic() < deadline, "no READY=1 in 120 s"
                try:
                    if b"READY=1" in notify.recv(4096):
                        break
                except TimeoutError:
                    pass
            proc.send_signal(signal.SIGTERM)
        return proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

journald, folder, plan = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
subprocess.run(["mount", "-t", "tmpfs", "tmpfs", "/run"], check=True)
os.makedirs("/run/systemd/journal")
os.makedirs("/run/log/journal")
subprocess.run(["mount", "--bind", folder, "/run/log/journal"], check=True)
if os.path.isdir("/var/log/journal"):  # never flushed there; kept off the host all the same
    subprocess.run(["mount", "-t", "tmpfs", "tmpfs", "/var/log/journal"], check=True)
daemon = subprocess.Popen([journald], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
try:
    deadline = time.monotonic() + 60
    while not os.path.exists("/run/systemd/journal/stdout"):
        assert daemon.poll() is None and time.monotonic() < deadline, "journald did not start"
        time.sleep(0.05)
    for step in plan:
        print(json.dumps({"status": run(step)}), flush=True)
finally:
    daemon.send_signal(signal.SIGTERM)
    daemon.wait(timeout=60)
"""


def _journal_entries(
    tmp_path: Path, plan: list[dict[str, object]], transport: str = "stdout"
) -> tuple[list[int], list[dict[str, str]]]:
    """Run ``plan`` under a real journald; the exit statuses and the journal's entries that
    came by ``transport`` (``stdout``: the stream; ``journal``: the native socket)."""
    folder = tmp_path / "journal"
    folder.mkdir()
    result = subprocess.run(
        ["unshare", "-m", "--propagation", "private", sys.executable, "-c", _JOURNAL_DRIVER,
         str(JOURNALD), str(folder), json.dumps(plan)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    entries = _read_journal(folder, transport)
    messages = "\n".join(e["MESSAGE"] for e in _read_journal(folder))
    assert result.returncode == 0, f"{result.stderr[-2000:]}\njournal:\n{messages[-3000:]}"
    statuses = [json.loads(line)["status"] for line in result.stdout.splitlines()]
    return statuses, entries


def _read_journal(folder: Path, transport: str | None = None) -> list[dict[str, str]]:
    """``journalctl -o json`` of the journal in ``folder`` (every entry, or one transport's)."""
    match = [f"_TRANSPORT={transport}"] if transport else []
    read = subprocess.run(
        ["journalctl", "-D", str(folder), "-o", "json", "--all", "--no-pager", *match],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    return [json.loads(line) for line in read.stdout.splitlines()]


def _can_run_journald() -> str | None:
    if JOURNALD is None or shutil.which("journalctl") is None:
        return "systemd-journald and journalctl are not installed"
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return "a journald of the test's own needs root and unshare -m"
    return None


def _config_with_its_metrics_port_taken(
    stack: contextlib.ExitStack,
    tmp_path: Path,
    endpoint: str,
    sim_controller: Callable[..., SimController],
) -> tuple[Path, int]:
    """r1's config file on an emulated controller and its metrics port, held by a socket
    of ``stack`` (the service logs that as an error while it runs)."""
    sim = stack.enter_context(sim_controller(load_cell("paper-1.1"), tmp_path))
    taken = stack.enter_context(socket.socket())
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    config = tmp_path / "service.toml"
    config.write_text(
        "\n".join(
            [
                'robot = "r1"',
                f'state_dir = "{tmp_path / "state"}"',
                "[cell]",
                'name = "journal"',
                "[serial]",
                f'port = "{sim.port}"',
                "baud = 115200",
                "[zenoh]",
                f'listen = ["{endpoint}"]',
                "multicast_scouting = false",
                "[metrics]",
                f"port = {port}",
                "",
            ]
        )
    )
    return config, port


@pytest.mark.skipif(_can_run_journald() is not None, reason=_can_run_journald() or "")
@pytest.mark.timeout(600)
def test_the_journal_reads_each_line_field_by_field(
    tmp_path: Path, endpoint: str, sim_controller: Callable[..., SimController]
) -> None:
    """A service (info, a warning, an error while it runs) and a refused config under journald:
    every entry's PRIORITY, MESSAGE, SYSLOG_IDENTIFIER and the event's fields."""
    with contextlib.ExitStack() as stack:
        config, port = _config_with_its_metrics_port_taken(
            stack, tmp_path, endpoint, sim_controller
        )
        plan: list[dict[str, object]] = [
            {"identifier": "spp", "unit": "spp@r1.service", "env": ENV,
             "notify": f"spp-journal-{os.getpid()}",
             "argv": [*SPP, "service", "--config", str(config)]},
            {"identifier": "spp", "unit": "spp@r1.service", "env": ENV, "notify": None,
             "argv": [*SPP, "config", "check", str(_bad_config(tmp_path))]},
        ]  # fmt: skip
        statuses, entries = _journal_entries(tmp_path, plan)
    assert statuses == [0, 2]
    assert entries, "nothing reached the journal"
    events = []
    for entry in entries:
        assert entry["SYSLOG_IDENTIFIER"] == "spp", entry
        event = json.loads(entry["MESSAGE"])  # the whole message is the event, nothing plain
        assert set(event) >= {"event", "level", "timestamp"}, event
        assert entry["PRIORITY"] == str(common._PRIORITY[event["level"]]), entry
        events.append(event)
    by_name = {e["event"]: e for e in events}
    ready, insecure = by_name["service.ready"], by_name["zenoh.insecure"]
    assert ready["level"] == "info" and ready["robot"] == "r1" and ready["cell"] == "journal"
    assert insecure["level"] == "warning" and "no pki_dir" in insecure["detail"]
    unavailable = by_name["metrics.unavailable"]
    assert unavailable["port"] == port and unavailable["level"] == "error"
    refused = by_name["spp.error"]
    assert "serial.port = 5" in refused["message"]
    names = [e["event"] for e in events]
    assert names.index("service.ready") < names.index("service.stopped") < names.index("spp.error")
    # journalctl -p err: the errors, and only they
    errors = [json.loads(e["MESSAGE"]) for e in entries if int(e["PRIORITY"]) <= 3]
    assert {e["event"] for e in errors} == {"metrics.unavailable", "spp.error"}


#: A program that logs an exception the way the service's code does (structlog, journal).
_RAISES = """
import structlog
from spp_service.cli.common import configure_logging
configure_logging(0, "journal")
try:
    {}["missing"]
except KeyError:
    structlog.get_logger("spp").exception("tick.planner_error", robot="r1", task="A->B")
structlog.get_logger("spp").warning("big.entry", blob="x" * 300_000)  # past a datagram
"""


@pytest.mark.skipif(_can_run_journald() is not None, reason=_can_run_journald() or "")
@pytest.mark.timeout(600)
def test_the_native_journal_has_each_event_field_by_field(
    tmp_path: Path, endpoint: str, sim_controller: Callable[..., SimController]
) -> None:
    """``--log-format journal`` under a real journald: each event an entry of its own, by the
    native socket, with PRIORITY (error 3, warning 4, info 6), MESSAGE, SYSLOG_IDENTIFIER,
    CODE_* and every key of the event as a field; nothing on the stream."""
    with contextlib.ExitStack() as stack:
        config, port = _config_with_its_metrics_port_taken(
            stack, tmp_path, endpoint, sim_controller
        )
        journal = "--log-format=journal"
        raises = tmp_path / "raises.py"
        raises.write_text(_RAISES)
        plan: list[dict[str, object]] = [
            {"identifier": "spp", "unit": "spp@r1.service", "env": ENV,
             "notify": f"spp-native-{os.getpid()}",
             "argv": [*SPP, "service", "--config", str(config), journal]},
            {"identifier": "spp", "unit": "spp@r1.service", "env": ENV, "notify": None,
             "argv": [*SPP, journal, "config", "check", str(_bad_config(tmp_path))]},
            {"identifier": "spp", "unit": "spp@r1.service", "env": ENV, "notify": None,
             "argv": [sys.executable, str(raises)]},
        ]  # fmt: skip
        statuses, entries = _journal_entries(tmp_path, plan, transport="journal")
        stream = _read_journal(tmp_path / "journal", "stdout")
    assert statuses == [0, 2, 0]
    assert stream == [], [e["MESSAGE"] for e in stream]  # one format: nothing on stderr
    by_event: dict[str, dict[str, str]] = {}
    for entry in entries:
        assert entry["SYSLOG_IDENTIFIER"] == "spp", entry
        assert entry["PRIORITY"] == str(common._PRIORITY[entry["LEVEL"]]), entry
        assert entry["CODE_FILE"].endswith(".py") and int(entry["CODE_LINE"]) > 0, entry
        assert entry["CODE_FUNC"], entry
        by_event.setdefault(entry["EVENT"], entry)
    ready, insecure = by_event["service.ready"], by_event["zenoh.insecure"]
    assert ready["PRIORITY"] == "6" and ready["ROBOT"] == "r1" and ready["CELL"] == "journal"
    assert ready["MESSAGE"].startswith("service.ready ") and "robot=r1" in ready["MESSAGE"]
    assert insecure["PRIORITY"] == "4" and "no pki_dir" in insecure["DETAIL"]
    assert insecure["CODE_FUNC"] == "zenoh_config", insecure
    assert insecure["CODE_FILE"].endswith("spp_service/service/zenoh_bridge.py"), insecure
    unavailable = by_event["metrics.unavailable"]
    assert unavailable["PRIORITY"] == "3" and unavailable["PORT"] == str(port)
    refused = by_event["spp.error"]
    assert refused["PRIORITY"] == "3" and "serial.port = 5" in refused["MESSAGE"]
    assert refused["MESSAGE"].startswith("spp: error:"), refused
    raised = by_event["tick.planner_error"]
    assert raised["PRIORITY"] == "3" and raised["TASK"] == "A->B"
    assert (
        raised["EXCEPTION"].startswith("Traceback")
        and "KeyError: 'missing'" in (raised["EXCEPTION"])
    ), raised
    assert raised["MESSAGE"].endswith("KeyError: 'missing'"), raised
    big = by_event["big.entry"]  # sent in a sealed memfd: too big for one datagram
    assert big["PRIORITY"] == "4" and big["BLOB"] == "x" * 300_000
    names = [e["EVENT"] for e in entries]
    assert names.index("service.ready") < names.index("service.stopped") < names.index("spp.error")
    # journalctl -p err: the errors, and only they
    errors = {e["EVENT"] for e in entries if int(e["PRIORITY"]) <= 3}
    assert errors == {"metrics.unavailable", "spp.error", "tick.planner_error"}
