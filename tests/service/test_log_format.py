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
    tmp_path: Path, plan: list[dict[str, object]]
) -> tuple[list[int], list[dict[str, str]]]:
    """Run ``plan`` under a real journald; the exit statuses and the journal's stdout entries."""
    folder = tmp_path / "journal"
    folder.mkdir()
    result = subprocess.run(
        ["unshare", "-m", "--propagation", "private", sys.executable, "-c", _JOURNAL_DRIVER,
         str(JOURNALD), str(folder), json.dumps(plan)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    read = subprocess.run(
        ["journalctl", "-D", str(folder), "-o", "json", "--no-pager", "_TRANSPORT=stdout"],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    entries = [json.loads(line) for line in read.stdout.splitlines()]
    messages = "\n".join(e["MESSAGE"] for e in entries)
    assert result.returncode == 0, f"{result.stderr[-2000:]}\njournal:\n{messages[-3000:]}"
    statuses = [json.loads(line)["status"] for line in result.stdout.splitlines()]
    return statuses, entries


def _can_run_journald() -> str | None:
    if JOURNALD is None or shutil.which("journalctl") is None:
        return "systemd-journald and journalctl are not installed"
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return "a journald of the test's own needs root and unshare -m"
    return None


@pytest.mark.skipif(_can_run_journald() is not None, reason=_can_run_journald() or "")
@pytest.mark.timeout(600)
def test_the_journal_reads_each_line_field_by_field(
    tmp_path: Path, endpoint: str, sim_controller: Callable[..., SimController]
) -> None:
    """A service (info, a warning, an error while it runs) and a refused config under journald:
    every entry's PRIORITY, MESSAGE, SYSLOG_IDENTIFIER and the event's fields."""
    cell = load_cell("paper-1.1")
    with contextlib.ExitStack() as stack:
        sim = stack.enter_context(sim_controller(cell, tmp_path))
        taken = stack.enter_context(socket.socket())
        taken.bind(("127.0.0.1", 0))  # the metrics port is in use: logged as an error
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
