"""Every command README.md and deploy/INSTALL.md show runs as written, or says where it runs.

The commands are taken from the documents' fenced blocks (a ``\\`` at a
line's end continues it, ``;`` separates commands, a ``#`` starts a
comment). Each one must match exactly one rule of :data:`RULES`:

- ``run``: run here, by bash, exactly as written, in document order, in a
  folder laid out as the checkout the documents speak from (``.venv`` this
  virtualenv, a copy of ``deploy/``, ``HOME`` a fresh folder so that ``~``
  expands as it would), with this checkout's code; it must exit 0 without
  a traceback;
- ``slow``: the same, under ``-m slow`` (cells, benchmarks, statistics);
- ``elsewhere``: what cannot run on this machine as written (sudo,
  systemd as PID 1, other PCs, a serial adapter, a command that runs until
  stopped, a synopsis with ``[...]`` or ``a | b``), with where it is
  exercised instead.

A new command in either document fails
:func:`test_every_documented_command_has_a_rule` until it is given one.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = (ROOT / "README.md", ROOT / "deploy" / "INSTALL.md")

_SHELL_FENCES = ("", "sh", "bash", "shell", "console")


@dataclass(frozen=True)
class Command:
    doc: str  #: the document's name, relative to the checkout
    line: int  #: where the command starts (1-based)
    text: str  #: as written, comment removed, continuation lines joined

    def __str__(self) -> str:
        return f"{self.doc}:{self.line}: {self.text}"


def _strip_comment(line: str) -> str:
    """The line without its shell comment (a ``#`` at a word's start, outside quotes)."""
    quote = ""
    for i, char in enumerate(line):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _split_commands(line: str) -> list[str]:
    """``a ; b`` into ``a`` and ``b`` (outside quotes)."""
    parts, quote, start = [], "", 0
    for i, char in enumerate(line):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == ";":
            parts.append(line[start:i].strip())
            start = i + 1
    parts.append(line[start:].strip())
    return [p for p in parts if p]


def documented_commands(path: Path) -> list[Command]:
    """The commands of a Markdown file's shell blocks, in order."""
    out: list[Command] = []
    fence: str | None = None
    pending, first = "", 0
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        stripped = raw.strip()
        if stripped.startswith("```"):
            fence = stripped[3:].strip() if fence is None else None
            continue
        if fence is None or fence not in _SHELL_FENCES:
            continue
        if not pending:
            first = number
        if raw.rstrip().endswith("\\"):
            pending += raw.rstrip()[:-1].strip() + " "
            continue
        text = _strip_comment(pending + stripped)
        pending = ""
        for part in _split_commands(text):
            out.append(Command(path.relative_to(ROOT).as_posix(), first, part))
    return out


@dataclass(frozen=True)
class Rule:
    pattern: str  #: a regular expression the whole command matches
    kind: str  #: run, slow or elsewhere
    why: str = ""  #: for elsewhere: why not here, and where it is exercised instead


_PKI = "tests/security (spp pki), tests/cellrun (spp cell with a PKI)"
RULES: tuple[Rule, ...] = (
    # --- run here, fast ------------------------------------------------------------------
    Rule(r"\.venv/bin/spp pki init lab-pki .*", "run"),
    Rule(r"\.venv/bin/spp pki show lab-pki", "run"),
    Rule(r"\.venv/bin/spp config check --no-host deploy/config/r1\.toml", "run"),
    Rule(r"\.venv/bin/spp config schema", "run"),
    Rule(r"\.venv/bin/spp warm-up", "run"),
    Rule(r"\.venv/bin/spp --version", "run"),
    Rule(r"\.venv/bin/spp cell render deploy/inventory\.toml --out lab-cell", "run"),
    Rule(r"\.venv/bin/spp epf nmin .*", "run"),
    Rule(r"spp cell render deploy/inventory\.toml --out ~/spp-lab", "run"),
    Rule(r"spp pki init ~/spp-lab-pki .*", "run"),
    Rule(r"spp pki show ~/spp-lab-pki", "run"),
    Rule(r"spp pki issue ~/spp-lab-pki \w+ --role \w+", "run"),
    Rule(r"spp pki revoke ~/spp-lab-pki \w+", "run"),
    # --- run here, under -m slow ---------------------------------------------------------
    Rule(r"\.venv/bin/spp cell --jobs 5 --seed 7 .*", "slow"),
    Rule(r"\.venv/bin/spp cell --insecure", "slow"),
    Rule(r"\.venv/bin/spp cell --inventory deploy/inventory\.toml --jobs 1", "slow"),
    Rule(r"\.venv/bin/spp epf table1", "slow"),
    Rule(r"\.venv/bin/spp bench tick", "slow"),
    # --- not here as written -------------------------------------------------------------
    Rule(r"make (cell|test)", "elsewhere", "builds .venv from PyPI: CI runs it on a fresh clone"),
    Rule(
        r"\.venv/bin/spp cell --jobs 0 --duration 600 --pki lab-pki",
        "elsewhere",
        "an idle cell for ten minutes; test_the_readme_operator_session (slow) runs it "
        "with the operator commands of the second terminal",
    ),
    Rule(
        r'Z="--cell lab --pki lab-pki --as me"'
        r"|\.venv/bin/spp (dispatch|status|watch|estop o(n|ff)) \$Z.*",
        "elsewhere",
        "the second terminal beside the idle cell: test_the_readme_operator_session (slow)",
    ),
    Rule(
        r"\.venv/bin/spp (cancel \$Z JOB_ID|reset \$Z r1 .*)",
        "elsewhere",
        "a placeholder or a synopsis ([--home]); tests/ops (cancel, reset)",
    ),
    Rule(
        r"\.venv/bin/spp journal repair\|new .*",
        "elsewhere",
        "a synopsis (repair|new); tests/service/test_journal_refusal.py",
    ),
    Rule(
        r"\.venv/bin/spp (reproduce|epf (sweep|optimize)) .*(\[|\|).*",
        "elsewhere",
        "a synopsis ([...], a|b); tests/offline, and test_reproduce_in_a_lean_install (slow)",
    ),
    Rule(
        r"\.venv/bin/spp sim-controller --link /tmp/scorbot|\.venv/bin/spp acl --port .*",
        "elsewhere",
        "runs until stopped / a synopsis (a|b); tests/scorbot_acl, tests/sim",
    ),
    Rule(
        r"\.venv/bin/spp service --config deploy/config/r1\.toml",
        "elsewhere",
        "needs r1's PC (/dev/ttyUSB0, /etc/spp/pki); tests/service/test_unit_start.py "
        "runs the same config under the unit",
    ),
    Rule(
        r"\.venv/bin/spp (cell --jobs 5 --console|console .*)",
        "elsewhere",
        "a web page that runs until stopped; tests/console",
    ),
    Rule(
        r"sudo -u spp .*",
        "elsewhere",
        "as the service's user: tests/service/test_unit_start.py runs these lines as "
        "written, as that user, in the unit's sandbox",
    ),
    Rule(
        r"sudo (?!-u spp ).*|sudoedit .*|git clone .*|cd /opt/spp|ssh .*|scp .*"
        r"|systemctl .*|journalctl .*",
        "elsewhere",
        "a robot PC with systemd as PID 1 (root, another PC): the unit is checked by "
        "systemd-analyze verify (tests/service/test_deploy.py) and emulated by "
        "tests/service/test_unit_start.py",
    ),
    Rule(
        r"python3 -m venv \.venv|\.venv/bin/pip install -c requirements\.lock \.",
        "elsewhere",
        "the lean install: test_reproduce_in_a_lean_install (slow) runs these two lines",
    ),
    Rule(
        r'Z="--cell lab --pki ~/\.config/spp/pki .*"'
        r"|spp (status|dispatch|estop o(n|ff)|watch) \$Z.*",
        "elsewhere",
        "an operator's laptop against the lab's PCs (10.10.0.x); the same commands "
        "against a local cell: test_the_readme_operator_session (slow)",
    ),
)


def _rules_for(command: Command) -> list[Rule]:
    return [r for r in RULES if re.fullmatch(r.pattern, command.text)]


def _all_commands() -> list[Command]:
    return [c for doc in DOCS for c in documented_commands(doc)]


def test_every_documented_command_has_a_rule() -> None:
    commands = _all_commands()
    assert len(commands) > 40  # the extraction found the blocks
    unruled = [str(c) for c in commands if len(_rules_for(c)) != 1]
    assert not unruled, "documented commands with no rule (or several):\n" + "\n".join(unruled)
    used = {r for c in commands for r in _rules_for(c)}
    assert set(RULES) - used == set(), "rules that match no documented command"


def test_the_extraction_joins_continuations_and_drops_comments() -> None:
    install = {c.text: c for c in documented_commands(ROOT / "deploy" / "INSTALL.md")}
    init = next(t for t in install if t.startswith("spp pki init ~/spp-lab-pki"))
    assert "--hosts r1=10.10.0.11,r2=10.10.0.12,r3=10.10.0.13" in init
    assert "spp pki show ~/spp-lab-pki" in install  # the comment after it is gone
    readme = [c.text for c in documented_commands(ROOT / "README.md")]
    assert ".venv/bin/spp config schema" in readme and ".venv/bin/spp --version" in readme


def _checkout_folder(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A folder laid out as the checkout, HOME beside it; the environment to run in."""
    work = tmp_path / "checkout"
    work.mkdir()
    (work / ".venv").symlink_to(Path(sys.prefix))
    shutil.copytree(ROOT / "deploy", work / "deploy")
    home = tmp_path / "home"
    home.mkdir()
    env = {
        **os.environ,
        "HOME": str(home),
        "PATH": f"{work / '.venv' / 'bin'}:{os.environ.get('PATH', '/usr/bin:/bin')}",
        "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}",
    }
    return work, env


def _run(command: Command, work: Path, env: dict[str, str], timeout_s: float) -> None:
    result = subprocess.run(
        ["bash", "-c", command.text], cwd=work, env=env, capture_output=True, text=True,
        timeout=timeout_s, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, f"{command}\nexit {result.returncode}\n{result.stderr[-3000:]}"
    assert "Traceback" not in result.stderr, f"{command}\n{result.stderr[-3000:]}"


def _commands_of(kind: str) -> list[Command]:
    return [c for c in _all_commands() if [r.kind for r in _rules_for(c)] == [kind]]


@pytest.mark.timeout(900)
def test_the_documented_commands_run_as_written(tmp_path: Path) -> None:
    work, env = _checkout_folder(tmp_path)
    commands = _commands_of("run")
    assert commands
    for command in commands:
        _run(command, work, env, 300)
    home = Path(env["HOME"])
    # what they made is where the documents say
    assert (home / "spp-lab" / "r1" / "r1.toml").is_file()
    assert (home / "spp-lab" / "r1" / "install.sh").is_file()
    assert not (home / "spp-lab" / "r1" / "pki" / "ca.key").exists()
    assert (work / "lab-cell" / "provisioning" / "pki" / "ca.key").is_file()
    assert (home / "spp-lab-pki" / "carol.pem").is_file()
    assert (work / "lab-pki" / "roles.json").is_file() and (work / "lab-cell").is_dir()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_long_documented_commands_run_as_written(tmp_path: Path) -> None:
    if not _port_free(7447):
        pytest.skip("the README's cells listen on 127.0.0.1:7447, which is in use here")
    work, env = _checkout_folder(tmp_path)
    for command in _commands_of("slow"):
        _run(command, work, env, 900)
    assert (work / "run.jsonl").is_file() and (work / "closest.png").is_file()


def _tracked_copy(target: Path) -> None:
    """The checkout's tracked files as they are now (a fresh clone of this tree)."""
    listed = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = ROOT / name
        if source.is_file() and not source.is_symlink():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)


def _install_line(needle: str) -> Command:
    install = documented_commands(ROOT / "deploy" / "INSTALL.md")
    return next(c for c in install if c.text.startswith(needle))


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_reproduce_in_a_lean_install(tmp_path: Path) -> None:
    """INSTALL §1's venv and pip lines as written (no extras), then the robot PC's commands
    and ``spp reproduce table2 --tasks 2``: each ends by itself, with status 0."""
    work = tmp_path / "clone"
    work.mkdir()
    _tracked_copy(work)
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["HOME"] = str(home)
    for needle in ("python3 -m venv", ".venv/bin/pip install"):
        _run(_install_line(needle), work, env, 1500)
    absent = subprocess.run(
        [str(work / ".venv" / "bin" / "python"), "-c", "import scipy"],
        capture_output=True, timeout=60, check=False,
    )  # fmt: skip
    assert absent.returncode != 0, "the lean install has scipy"
    failed = []
    for text in (
        ".venv/bin/spp --version",
        ".venv/bin/spp config check --no-host deploy/config/r1.toml",
        ".venv/bin/spp warm-up",
        ".venv/bin/spp reproduce table2 --tasks 2",
    ):
        try:
            _run(Command("lean install", 0, text), work, env, 900)
        except AssertionError as exc:
            failed.append(str(exc))
    assert not failed, "\n\n".join(failed)


def _port_free(port: int) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _readme_line(prefix: str) -> str:
    """The README's line (comment removed) that starts with ``prefix``, as written."""
    for raw in (ROOT / "README.md").read_text().splitlines():
        if raw.startswith(prefix):
            return _strip_comment(raw)
    raise AssertionError(f"README.md has no line starting {prefix!r}")


def _bash(script: str, work: Path, env: dict[str, str], timeout_s: float = 300) -> str:
    result = subprocess.run(
        ["bash", "-c", script], cwd=work, env=env, capture_output=True, text=True,
        timeout=timeout_s, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert result.returncode == 0, f"{script}\nexit {result.returncode}\n{result.stderr[-3000:]}"
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_readme_operator_session(tmp_path: Path) -> None:
    """README's idle secured cell, then its second terminal's commands, as written."""
    if not _port_free(7447):
        pytest.skip("the README's cell listens on 127.0.0.1:7447, which is in use here")
    work, env = _checkout_folder(tmp_path)
    _bash(_readme_line(".venv/bin/spp pki init lab-pki"), work, env)
    cell = subprocess.Popen(
        ["bash", "-c", "exec " + _readme_line(".venv/bin/spp cell --jobs 0 --duration 600")],
        cwd=work, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    z = _readme_line('Z="')
    try:
        status = f"{z}\n.venv/bin/spp status $Z"
        deadline = time.monotonic() + 300
        while subprocess.run(["bash", "-c", status], cwd=work, env=env, capture_output=True,
                             timeout=120, check=False).returncode != 0:  # fmt: skip
            assert cell.poll() is None, f"the cell ended with {cell.returncode}"
            assert time.monotonic() < deadline, "the README's cell did not answer in 300 s"
        _bash(f"{z}\n{_readme_line('.venv/bin/spp dispatch $Z')}", work, env)
        line = _readme_line(".venv/bin/spp status $Z ;")
        parts = _split_commands(line)
        assert [p.split()[1] for p in parts] == ["status", "watch", "estop", "estop"], parts
        assert "r1" in _bash(f"{z}\n{parts[0]}", work, env)
        watch = subprocess.Popen(
            ["bash", "-c", f"{z}\nexec {parts[1]}"], cwd=work, env=env,
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        assert watch.stdout is not None
        first = watch.stdout.readline()  # it runs until stopped: one update is enough
        watch.send_signal(signal.SIGINT)
        watch.wait(timeout=60)
        watch.stdout.close()
        assert first.strip(), "spp watch printed nothing"
        _bash(f"{z}\n{parts[2]}", work, env)
        _bash(f"{z}\n{parts[3]}", work, env)
    finally:
        os.killpg(cell.pid, signal.SIGINT)
        try:
            cell.wait(timeout=120)  # a runner that hangs after its summary fails here
        finally:
            if cell.poll() is None:
                os.killpg(cell.pid, signal.SIGKILL)
                cell.wait()
            assert cell.stdout is not None
            cell.stdout.close()
