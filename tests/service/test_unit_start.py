"""``spp service`` as the shipped unit starts it: its user, its sandbox, its notify protocol.

Every setting comes from ``deploy/spp@.service`` itself (parsed, specifiers
expanded for instance ``r1``), so a change of the unit changes what runs
here, and a setting the emulation does not know fails
:func:`test_every_setting_of_the_unit_is_emulated_or_named`. systemd is not
PID 1 on the machines that run the suite, so the unit is emulated with the
tools systemd itself uses, as root in a private mount namespace (``unshare
-m``):

- ``ProtectSystem=strict``: ``/`` re-mounted read-only (``/dev``, ``/proc``,
  ``/sys`` left alone); the install is this checkout bind-mounted read-only
  at the unit's prefix (``/opt/spp``, from ``ExecStart=``).
- ``StateDirectory=``, ``CacheDirectory=`` (with their modes, owned by the
  user) and ``ReadWritePaths=``: the only writable folders, at the paths the
  unit names (``/var/lib/spp/r1``, ``/var/cache/spp``); read-only overlays
  on ``/etc``, ``/var`` and ``/opt`` give them, ``/etc/spp/r1.toml``, the PKI
  folder and the user's passwd line a place without touching the host.
- ``ProtectHome=yes``: empty, inaccessible ``/home``, ``/root``,
  ``/run/user`` — except the Python installation's own folder, read-only,
  because this machine's interpreter lives under ``/root`` (a robot PC's
  lives in ``/usr``).
- ``PrivateTmp=yes``: a fresh ``/tmp`` and ``/var/tmp``.
- ``User=``, ``Group=``, ``SupplementaryGroups=``, ``UMask=``,
  ``NoNewPrivileges=``, ``CapabilityBoundingSet=``: ``setpriv`` with a uid
  no host account has (the user exists in the sandbox's ``/etc/passwd``,
  home and shell as deploy/INSTALL.md's ``useradd`` gives them), a clean
  environment as systemd builds it (``Environment=``, ``HOME``, ``USER``,
  ``NOTIFY_SOCKET``, ``WATCHDOG_USEC``/``WATCHDOG_PID``,
  ``STATE_DIRECTORY``, ``CACHE_DIRECTORY``, ``JOURNAL_STREAM``), working
  directory ``/``.
- ``Type=notify`` with ``NotifyAccess=main``: an abstract datagram socket
  with ``SO_PASSCRED``; every message must come from the main process and
  the unit's user.

Not emulated (kernel filters and cgroups this harness cannot set up; the
unit's syntax is checked by ``systemd-analyze verify`` in test_deploy.py):
``DevicePolicy``/``DeviceAllow``, the ``Protect{Kernel*,ControlGroups,Clock,
Hostname}`` and ``Restrict*`` settings, ``SystemCallFilter`` and friends,
``LockPersonality``, ``RemoveIPC``, the restart policy. The one deviation
in what runs: ``PYTHONPATH`` names the checkout (``/opt/spp``), since the
shared virtualenv's own spp is another tree's; and a checkout that lives
under ``/tmp`` (a fresh clone) stays visible read-only at its own path in
the private ``/tmp``, since its virtualenv's scripts name that path.

The arm is ``spp sim-controller`` on a pty whose device is given group
``dialout``, mode 0660, as a serial adapter's is; the service reads it only
through the unit's ``SupplementaryGroups=dialout``. Zenoh is mutual TLS on
loopback with a PKI made by ``spp pki init``.

The warm start loads the compiled planner from a cache filled by the
install step of deploy/INSTALL.md (``sudo -u spp NUMBA_CACHE_DIR=... spp
warm-up``, run as written in the same sandbox, once per module). That cache
is kept between runs and seeded from this checkout's own (``make
.venv/.compiled`` compiled it beside the sources): numba keys an entry on the
source file's stamp and the function's bytecode, not on its path, so the
warm-up then loads rather than compiles; where the seed is stale it compiles
as on a robot PC (:func:`test_the_install_warm_up_fills_an_empty_cache`, slow,
starts from nothing). A warm start must load every kernel from the cache
(``service.compiled`` names none compiled: numba's cache misses) and take
less than 15 s of CPU; the wall-clock seconds are printed (``-s``). The cold
start begins with an empty cache and must keep telling systemd it is
compiling (``EXTEND_TIMEOUT_USEC`` and ``STATUS=compiling the planner (N s)``,
N growing).

Every wait is a hang guard, not a measurement: :data:`LOADED_FACTOR` times
what systemd would allow (``TimeoutStartSec=``, ``TimeoutStopSec=``), since
the suite runs on machines far more loaded than a robot PC.
"""

from __future__ import annotations

import array
import contextlib
import grp
import hashlib
import json
import os
import pwd
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from spp_service.model.cell import load_cell

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "spp@.service"
INSTALL = ROOT / "deploy" / "INSTALL.md"
INSTANCE = "r1"
#: CPU seconds a warm start may take to READY (the commissioning target: 15 s).
WARM_READY_CPU_S = 15.0
#: How many times systemd's own time limits the waits here allow (hang guards only).
LOADED_FACTOR = 10

#: [Service] settings the sandbox below reproduces.
EMULATED = frozenset(
    {
        "Type", "NotifyAccess", "WatchdogSec", "ExecStartPre", "ExecStart", "KillSignal",
        "TimeoutStartSec", "User", "Group", "SupplementaryGroups", "UMask", "Environment",
        "StateDirectory", "StateDirectoryMode", "CacheDirectory", "CacheDirectoryMode",
        "ReadWritePaths", "ReadOnlyPaths", "ProtectSystem", "ProtectHome", "PrivateTmp",
        "NoNewPrivileges", "CapabilityBoundingSet", "AmbientCapabilities", "Nice",
    }
)  # fmt: skip
#: [Service] settings it does not (seccomp, cgroups, kernel knobs, what happens after a stop).
NOT_EMULATED = frozenset(
    {
        "TimeoutStopSec", "Restart", "RestartSec", "DevicePolicy", "DeviceAllow",
        "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs",
        "ProtectControlGroups", "ProtectClock", "ProtectHostname", "RestrictNamespaces",
        "RestrictRealtime", "RestrictSUIDSGID", "LockPersonality", "RemoveIPC",
        "RestrictAddressFamilies", "SystemCallArchitectures", "SystemCallFilter",
        "SystemCallErrorNumber", "CPUWeight",
    }
)  # fmt: skip


# --- the unit file ----------------------------------------------------------------------


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd's unit syntax: sections of ``Key=value`` (repeatable; an empty value resets)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    logical = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not logical and (not line or line[0] in "#;"):
            continue
        if line.endswith("\\"):
            logical += line[:-1] + " "
            continue
        line, logical = logical + line, ""
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"a setting outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a Key=value line: {line!r}"
        values = current.setdefault(key.strip(), [])
        if value.strip():
            values.append(value.strip())
        else:
            values.clear()
    return sections


def expand(value: str, instance: str = INSTANCE) -> str:
    """systemd's specifiers of a system unit ``spp@<instance>.service`` (systemd.unit(5))."""
    table = {
        "i": instance, "I": instance, "p": "spp", "P": "spp", "n": f"spp@{instance}.service",
        "N": f"spp@{instance}", "C": "/var/cache", "S": "/var/lib", "L": "/var/log",
        "t": "/run", "E": "/etc", "%": "%",
    }  # fmt: skip

    def one(match: re.Match[str]) -> str:
        letter = match.group(1)
        assert letter in table, f"specifier %{letter} not emulated"
        return table[letter]

    return re.sub(r"%(.)", one, value)


@dataclass
class Unit:
    """The [Service] settings of the shipped unit, expanded for one instance."""

    settings: dict[str, list[str]]

    @classmethod
    def load(cls, path: Path = UNIT) -> Unit:
        return cls(parse_unit(path.read_text())["Service"])

    def one(self, key: str, default: str | None = None) -> str:
        values = self.settings.get(key, [])
        if not values:
            assert default is not None, f"the unit sets no {key}="
            return default
        return expand(values[-1])

    def all(self, key: str) -> list[str]:
        return [expand(v) for v in self.settings.get(key, [])]

    def words(self, key: str) -> list[str]:
        return [w for v in self.all(key) for w in v.split()]

    def environment(self) -> dict[str, str]:
        env: dict[str, str] = {}
        for value in self.all("Environment"):
            for word in shlex.split(value):
                name, _, val = word.partition("=")
                env[name] = val
        return env

    def command(self, key: str) -> list[str]:
        """``ExecStart=``-like: words, ``${VAR}`` from ``Environment=``; no privileged prefix."""
        line = self.one(key)
        assert line[0] not in "+!", f"{key}= runs with privileges: not emulated"
        line = line.lstrip("-@:")
        env = self.environment()
        words = []
        for word in shlex.split(line):
            for name, val in env.items():
                word = word.replace("${" + name + "}", val)
            assert "$" not in word, f"{key}=: {word!r} names a variable the unit does not set"
            words.append(word)
        return words

    def yes(self, key: str) -> bool:
        return self.one(key, "no").lower() in ("yes", "true", "on", "1")

    def guard(self, key: str) -> float:
        """A hang guard from the unit's time limit ``key``: :data:`LOADED_FACTOR` times it, s."""
        return LOADED_FACTOR * self.seconds(key)

    def seconds(self, key: str) -> float:
        value = self.one(key)
        match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(s|min|ms)?", value)
        assert match, f"{key}={value}: not a time this test reads"
        number, unit = float(match.group(1)), match.group(2) or "s"
        return number * {"s": 1.0, "min": 60.0, "ms": 1e-3}[unit]

    @property
    def prefix(self) -> Path:
        """The install's root, from ``ExecStart=`` (``<prefix>/.venv/bin/spp``)."""
        program = Path(self.command("ExecStart")[0])
        assert program.parts[-3:] == (".venv", "bin", "spp"), program
        return program.parents[2]

    @property
    def config(self) -> Path:
        argv = self.command("ExecStart")
        return Path(argv[argv.index("--config") + 1])


def test_every_setting_of_the_unit_is_emulated_or_named() -> None:
    unit = Unit.load()
    unknown = set(unit.settings) - EMULATED - NOT_EMULATED
    assert not unknown, f"settings of {UNIT.name} this test neither emulates nor names: {unknown}"
    assert unit.one("Type") == "notify" and unit.one("NotifyAccess") == "main"
    assert unit.one("ProtectSystem") == "strict" and unit.yes("PrivateTmp")
    assert not unit.yes("DynamicUser"), "DynamicUser= is not emulated"
    # the shipped config and the unit agree on the journal's folder and the config's path
    from spp_service.service.config import load_config

    config = load_config(ROOT / "deploy" / "config" / f"{INSTANCE}.toml")
    assert Path(config.state_dir) == Path("/var/lib") / unit.one("StateDirectory")
    assert unit.command("ExecStartPre")[-1] == str(unit.config)
    assert unit.environment()["NUMBA_CACHE_DIR"].startswith(
        str(Path("/var/cache") / unit.one("CacheDirectory"))
    )


def test_the_parser_reads_what_systemd_reads() -> None:
    text = UNIT.read_text()
    changed = text.replace("PrivateTmp=yes", "PrivateTmp=yes\nPrivateDevices=yes\nDeviceAllow=")
    settings = parse_unit(changed)["Service"]
    assert "PrivateDevices" in set(settings) - EMULATED - NOT_EMULATED  # would fail the above
    assert settings["DeviceAllow"] == []  # an empty assignment resets the list
    joined = parse_unit("[Service]\nExecStart=/bin/a \\\n  --b c\n# note\n")["Service"]
    assert joined["ExecStart"] == ["/bin/a  --b c"]
    assert expand("%C/spp/%i") == "/var/cache/spp/r1"
    with pytest.raises(AssertionError, match="%h"):
        expand("%h/x")


# --- the host side: user, files, controller, systemd's notify socket ----------------------


def _free_id() -> int:
    taken = {p.pw_uid for p in pwd.getpwall()} | {g.gr_gid for g in grp.getgrall()}
    return next(i for i in range(61100, 62000) if i not in taken)


def _useradd() -> tuple[str, str]:
    """The home and shell deploy/INSTALL.md's ``useradd`` gives the service's user."""
    line = next(ln for ln in INSTALL.read_text().splitlines() if "useradd" in ln)
    words = shlex.split(line)
    return words[words.index("--home") + 1], words[words.index("--shell") + 1]


def _install_doc_command(needle: str) -> list[str]:
    """A ``sudo -u USER [-g G] [VAR=value ...] argv`` line of deploy/INSTALL.md, as words."""
    for line in INSTALL.read_text().splitlines():
        if line.startswith("sudo -u ") and needle in line:
            return shlex.split(line)
    raise AssertionError(f"deploy/INSTALL.md has no 'sudo -u ... {needle}' line")


def _can_emulate() -> str | None:
    if os.geteuid() != 0:
        return "emulating the unit needs root (mount namespaces, setpriv)"
    for tool in ("unshare", "setpriv", "mount"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         "mount -t tmpfs tmpfs /mnt && mount -t overlay overlay -o ro,lowerdir=/mnt:/opt /opt"],
        capture_output=True, check=False,
    )  # fmt: skip
    if probe.returncode != 0:
        return f"no private mount namespace with overlays here: {probe.stderr.decode()[-200:]}"
    return None


_WHY_NOT = _can_emulate()
sandboxed = pytest.mark.skipif(_WHY_NOT is not None, reason=_WHY_NOT or "")

SPP_HOST = [sys.executable, "-m", "spp_service.cli.main"]
HOST_ENV = {**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}"}


class Systemd:
    """The notify socket as systemd listens on it: abstract, datagrams with credentials."""

    def __init__(self) -> None:
        self.address = f"@spp-unit-test-{uuid.uuid4().hex[:12]}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(b"\0" + self.address[1:].encode())
        self.messages: list[tuple[str, int, int]] = []  # text, pid, uid

    def wait_for(self, needle: str, timeout_s: float, proc: subprocess.Popen[bytes]) -> float:
        """Monotonic seconds when a message holding ``needle`` came; AssertionError if none."""
        deadline = time.monotonic() + timeout_s
        size = socket.CMSG_SPACE(4 * 3)  # struct ucred
        while True:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {needle!r} within {timeout_s} s; got {self.texts}"
            self.sock.settimeout(min(remaining, 1.0))
            try:
                data, ancillary, _, _ = self.sock.recvmsg(4096, size)
            except TimeoutError:
                assert proc.poll() is None, f"spp service exited with {proc.returncode}"
                continue
            self.messages.append((data.decode(), *self._credentials(ancillary)))
            if needle in data.decode():
                return time.monotonic()

    def drain(self) -> None:
        """Take the messages that came and were not read yet (after the process ended)."""
        self.sock.setblocking(False)
        size = socket.CMSG_SPACE(4 * 3)
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(4096, size)
            except BlockingIOError:
                return
            self.messages.append((data.decode(), *self._credentials(ancillary)))

    @staticmethod
    def _credentials(ancillary: list[tuple[int, int, bytes]]) -> tuple[int, int]:
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid, uid, _gid = array.array("i", payload[:12])
                return pid, uid
        return -1, -1

    @property
    def texts(self) -> list[str]:
        return [m for m, _, _ in self.messages]

    def close(self) -> None:
        self.sock.close()


@dataclass
class Sandbox:
    """The unit's user and sandbox for one test: folders on the host, the mount script."""

    folder: Path
    unit: Unit = field(default_factory=Unit.load)
    uid: int = field(default_factory=_free_id)

    def __post_init__(self) -> None:
        u = self.unit
        self.user, self.group = u.one("User"), u.one("Group", u.one("User"))
        self.home, self.shell = _useradd()
        self.layer = self.folder / "layer"
        self.state = self.folder / "state"
        self.stage = self.folder / "stage"
        self.stage.mkdir(parents=True)
        etc = self.layer / "etc"
        etc.mkdir(parents=True)
        (etc / "passwd").write_text(
            Path("/etc/passwd").read_text()
            + f"{self.user}:x:{self.uid}:{self.uid}::{self.home}:{self.shell}\n"
        )
        (etc / "group").write_text(Path("/etc/group").read_text() + f"{self.group}:x:{self.uid}:\n")
        self.state_path = Path("/var/lib") / u.one("StateDirectory")
        self.cache_path = Path("/var/cache") / u.one("CacheDirectory")
        for path in (self.state_path, self.cache_path, u.prefix):
            (self.layer / path.relative_to("/")).mkdir(parents=True, exist_ok=True)
        self.state.mkdir()
        self._own(self.state, u.one("StateDirectoryMode", "0755"))
        self.supplementary = [grp.getgrnam(g).gr_gid for g in u.words("SupplementaryGroups")]

    def _own(self, path: Path, mode: str) -> None:
        os.chown(path, self.uid, self.uid)
        path.chmod(int(mode, 8))

    def own_cache(self, cache: Path) -> None:
        """A cache folder as ``CacheDirectory=`` leaves it: the user's, the unit's mode."""
        for dirpath, dirnames, filenames in os.walk(cache):
            for name in [*dirnames, *filenames]:
                os.lchown(Path(dirpath) / name, self.uid, self.uid)
        self._own(cache, self.unit.one("CacheDirectoryMode", "0755"))

    def put(self, path: Path, text: str | bytes, mode: int = 0o644, owned: bool = False) -> None:
        """A file the sandbox sees at ``path`` (under /etc, /var or the prefix), read-only."""
        target = self.layer / path.relative_to("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, str):
            target.write_text(text)
        else:
            target.write_bytes(text)
        target.chmod(mode)
        if owned:
            os.chown(target, self.uid, self.uid)

    def put_dir(self, path: Path, mode: int, owned: bool = False) -> None:
        target = self.layer / path.relative_to("/")
        target.mkdir(parents=True, exist_ok=True)
        target.chmod(mode)
        if owned:
            os.chown(target, self.uid, self.uid)

    def _protected_home_exposures(self) -> list[Path]:
        """Folders under /root, /home that the interpreter needs (see the module's note)."""
        out = []
        for prefix in {Path(sys.base_prefix).resolve(), Path(sys.prefix).resolve()}:
            if prefix.parts[1] in ("root", "home"):
                out.append(prefix)
        return sorted(out)

    def _private_tmp_exposures(self, top: Path) -> list[Path]:
        """This checkout and its virtualenv when they live under ``top`` (a clone in /tmp):
        their scripts name that path, so it stays, read-only (a robot PC's install
        lives in /opt, never in /tmp)."""
        wanted = sorted(
            {p for p in (ROOT.resolve(), Path(sys.prefix).resolve()) if p.is_relative_to(top)}
        )
        return [p for p in wanted if not any(p != o and p.is_relative_to(o) for o in wanted)]

    def script(
        self,
        cache: Path,
        env: dict[str, str],
        argv: list[str],
        as_user: bool,
        gid: int | None = None,
    ) -> str:
        """The shell commands (as root, in the new namespace) that build the sandbox and exec."""
        u = self.unit
        q = shlex.quote
        lines = ["set -e"]
        for top in sorted({p.relative_to(self.layer).parts[0] for p in self.layer.iterdir()}):
            lower = f"{self.layer / top}:/{top}"
            lines.append(f"mount -t overlay overlay -o ro,lowerdir={q(lower)} /{top}")
        lines.append(f"mount --bind {q(str(ROOT))} {q(str(u.prefix))}")
        lines.append(f"mount -o remount,bind,ro {q(str(u.prefix))}")
        writable = [(self.state, self.state_path), (cache, self.cache_path)]
        writable += [(Path(p), Path(p)) for p in u.words("ReadWritePaths")]
        for source, target in writable:
            lines.append(f"mount --bind {q(str(source))} {q(str(target))}")
        for path in u.words("ReadOnlyPaths"):
            lines.append(f"mount --bind {q(path)} {q(path)} && mount -o remount,bind,ro {q(path)}")
        protect_home = u.one("ProtectHome", "no")
        assert protect_home in ("yes", "tmpfs", "read-only", "no"), protect_home
        if protect_home in ("yes", "tmpfs"):
            exposed = self._protected_home_exposures()
            for i, prefix in enumerate(exposed):
                lines.append(f"mkdir -p {q(str(self.stage / str(i)))}")
                lines.append(f"mount --bind {q(str(prefix))} {q(str(self.stage / str(i)))}")
            for top in ("/home", "/root", "/run/user"):
                inside = [p for p in exposed if p.is_relative_to(top)]
                lines.append(f"mount -t tmpfs -o mode={'0755' if inside else '0000'} tmpfs {top}")
            for i, prefix in enumerate(exposed):
                lines.append(f"mkdir -p {q(str(prefix))}")
                lines.append(f"mount --move {q(str(self.stage / str(i)))} {q(str(prefix))}")
                lines.append(f"mount -o remount,bind,ro {q(str(prefix))}")
            lines += [f"mount -o remount,ro {top}" for top in ("/home", "/root", "/run/user")]
        if u.yes("PrivateTmp"):
            for top in ("/tmp", "/var/tmp"):
                # the fresh folder is built aside, with a checkout that lives under it
                # kept read-only at its own path, then moved over the host's
                fresh = self.stage / f"private{top.replace('/', '-')}"
                lines.append(f"mkdir -p {q(str(fresh))}")
                lines.append(f"mount -t tmpfs -o mode=1777 tmpfs {q(str(fresh))}")
                for kept in self._private_tmp_exposures(Path(top)):
                    kept_at = fresh / kept.relative_to(top)
                    lines.append(f"mkdir -p {q(str(kept_at))}")
                    lines.append(f"mount --bind {q(str(kept))} {q(str(kept_at))}")
                    lines.append(f"mount -o remount,bind,ro {q(str(kept_at))}")
                lines.append(f"mount --move {q(str(fresh))} {top}")
        assert u.one("ProtectSystem") == "strict"
        lines.append("mount -o remount,bind,ro /")
        if "Nice" in u.settings:  # systemd sets it before it drops the privileges
            lines.append(f"renice -n {int(u.one('Nice'))} -p $$ > /dev/null")
        lines.append("cd /")
        if not as_user:
            lines.append("exec " + shlex.join(argv))
            return "\n".join(lines)
        lines.append(f"umask {u.one('UMask', '0022')}")
        priv = [
            "setpriv", f"--reuid={self.uid}", f"--regid={self.uid if gid is None else gid}",
            "--groups=" + ",".join(str(g) for g in self.supplementary) if self.supplementary
            else "--clear-groups",
        ]  # fmt: skip
        if u.yes("NoNewPrivileges"):
            priv.append("--no-new-privs")
        if u.settings.get("CapabilityBoundingSet") == []:
            priv += ["--bounding-set=-all", "--inh-caps=-all"]
        assigns = [f"{k}={v}" for k, v in env.items()]
        lines.append(
            "exec " + shlex.join([*priv, "env", "-i", *assigns]) + " WATCHDOG_PID=$$ "
            + shlex.join(argv)
        )  # fmt: skip
        return "\n".join(lines)

    def environment(self, notify: str | None, journal_fd: int | None = None) -> dict[str, str]:
        """What systemd gives the unit's process (systemd.exec(5) "Environment Variables")."""
        env = {
            "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin",
            "LANG": "C.UTF-8",
            "HOME": self.home,
            "USER": self.user,
            "LOGNAME": self.user,
            "SHELL": self.shell,
            "INVOCATION_ID": uuid.uuid4().hex,
            "STATE_DIRECTORY": str(self.state_path),
            "CACHE_DIRECTORY": str(self.cache_path),
            **self.unit.environment(),
            "PYTHONPATH": f"{self.unit.prefix}:{self.unit.prefix / 'drivers'}",
        }
        if notify is not None:
            env["NOTIFY_SOCKET"] = notify
            env["WATCHDOG_USEC"] = str(round(self.unit.seconds("WatchdogSec") * 1e6))
        if journal_fd is not None:
            st = os.fstat(journal_fd)
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        return env

    def argv(self, script: str) -> list[str]:
        return ["unshare", "-m", "--propagation", "private", "sh", "-c", script]

    def run_as_user(
        self,
        cache: Path,
        argv: list[str],
        extra_env: dict[str, str] | None = None,
        timeout: float | None = None,
        gid: int | None = None,
    ) -> subprocess.CompletedProcess[str]:
        """``argv`` as the unit's user in the sandbox, no notify socket; ``timeout`` (s) is a
        hang guard, by default the unit's start guard."""
        if timeout is None:
            timeout = self.unit.guard("TimeoutStartSec")
        env = {**self.environment(None), **(extra_env or {})}
        for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "INVOCATION_ID"):
            env.pop(name, None)
        return subprocess.run(
            self.argv(self.script(cache, env, argv, as_user=True, gid=gid)),
            capture_output=True, text=True, timeout=timeout, check=False,
            env={"PATH": "/usr/bin:/bin"},
        )  # fmt: skip


# --- the pieces a start needs -------------------------------------------------------------

#: The hang guard of a start (READY, a first WATCHDOG, a tool run as the user), s.
START_GUARD_S = Unit.load().guard("TimeoutStartSec")


@contextlib.contextmanager
def _controller(folder: Path) -> Iterator[Path]:
    """``spp sim-controller`` on a pty; yields the device, group dialout, mode 0660."""
    cell = load_cell("paper-1.1")
    start = [float(x) for x in np.degrees(cell.spot(INSTANCE, "L1"))]
    sim_config = folder / "controller.json"
    sim_config.write_text(json.dumps({"initial_deg": start}))
    link = folder / "tty"
    proc = subprocess.Popen(
        [*SPP_HOST, "sim-controller", "--link", str(link), "--config", str(sim_config)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env=HOST_ENV,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + START_GUARD_S
        while not link.exists():  # the emulator makes the link once its pty is open
            assert proc.poll() is None, f"spp sim-controller exited with {proc.returncode}"
            assert time.monotonic() < deadline, f"spp sim-controller made no link in {deadline} s"
            time.sleep(0.02)
        device = link.resolve()
        os.chown(device, -1, grp.getgrnam("dialout").gr_gid)
        device.chmod(0o660)
        yield device
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=START_GUARD_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture(scope="module")
def lab_pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cell's PKI as INSTALL §2 makes it (``spp pki init``), once for the module."""
    pki = tmp_path_factory.mktemp("pki") / "lab-pki"
    made = subprocess.run(
        [*SPP_HOST, "pki", "init", str(pki), "--cell", "lab", "--robots", "r1,r2,r3",
         "--operators", "alice", "--observers", "wall", "--hosts", "r1=127.0.0.1"],
        capture_output=True, text=True, timeout=START_GUARD_S, check=False, env=HOST_ENV,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    return pki


def _install_config_and_pki(box: Sandbox, device: Path, pki: Path) -> None:
    """The shipped r1.toml at the unit's config path, edited as INSTALL §3 says (the serial
    port, this machine's addresses), and r1's PKI folder as INSTALL §2 installs it."""
    text = (ROOT / "deploy" / "config" / f"{INSTANCE}.toml").read_text()
    port = _free_port()
    edits = [
        (r'(?m)^port = "/dev/ttyUSB0"$', f'port = "{device}"'),
        (r"(?m)^listen = \[.*\]$", f'listen = ["tls/127.0.0.1:{port}"]'),
        (r"(?m)^connect = \[.*\]$", "connect = []"),
        (r"(?m)^port = 9464$", "port = 0"),
    ]
    for pattern, new in edits:
        text, count = re.subn(pattern, new, text)
        assert count == 1, f"deploy/config/{INSTANCE}.toml has no line {pattern!r}"
    box.put(box.unit.config, text)
    folder = Path(re.search(r'(?m)^pki_dir = "(.*)"$', text).group(1))  # type: ignore[union-attr]
    box.put_dir(folder, 0o750, owned=True)
    for name in ("ca.pem", "roles.json", f"{INSTANCE}.pem"):
        box.put(folder / name, (pki / name).read_bytes(), 0o644, owned=True)
    box.put(folder / f"{INSTANCE}.key", (pki / f"{INSTANCE}.key").read_bytes(), 0o600, owned=True)


def _numba_folder(unit: Unit) -> Path:
    """Where the unit's ``NUMBA_CACHE_DIR`` lies inside its ``CacheDirectory=``."""
    cache_path = Path("/var/cache") / unit.one("CacheDirectory")
    return Path(unit.environment()["NUMBA_CACHE_DIR"]).relative_to(cache_path)


def _seed_cache(cache: Path, unit: Unit) -> int:
    """Copy this checkout's numba cache to where the unit's ``NUMBA_CACHE_DIR`` keeps the
    entries of the install at the unit's prefix; the files copied.

    numba files a function's entries by its source folder's path and checks them by the
    source file's stamp (modification time, size) and the function's bytecode: the
    prefix is this checkout bind-mounted, so the entries hold there. A stale or missing
    entry only means the warm-up compiles it."""
    from numba.core.caching import UserProvidedCacheLocator

    def subpath(source_file: Path) -> str:
        folder: str = UserProvidedCacheLocator.get_suitable_cache_subpath(  # type: ignore[no-untyped-call]
            str(source_file)
        )
        return folder

    here = os.environ.get("NUMBA_CACHE_DIR")
    copied = 0
    for init in (ROOT / "spp_service").rglob("__init__.py"):
        package = init.parent
        # with NUMBA_CACHE_DIR set, this checkout's entries live there, not beside the sources
        source = Path(here) / subpath(init) if here else package / "__pycache__"
        entries = sorted([*source.glob("*.nbi"), *source.glob("*.nbc")])
        if not entries:
            continue
        installed = unit.prefix / package.relative_to(ROOT) / "__init__.py"
        target = cache / _numba_folder(unit)
        target /= subpath(installed)
        target.mkdir(parents=True, exist_ok=True)
        for entry in entries:
            partial = target / f".{entry.name}.seeding"
            shutil.copyfile(entry, partial)
            partial.replace(target / entry.name)
            copied += 1
    return copied


def _warm_cache(box: Sandbox, cache: Path) -> None:
    """INSTALL §1's warm-up line, as written, as the unit's user, into ``cache``."""
    box.own_cache(cache)
    words = _install_doc_command("warm-up")
    assert words[:3] == ["sudo", "-u", box.user], words
    words = words[3:]
    extra = {}
    while "=" in words[0]:
        name, _, value = words.pop(0).partition("=")
        extra[name] = value
    assert extra.get("NUMBA_CACHE_DIR") == box.unit.environment()["NUMBA_CACHE_DIR"]
    # a cold cache compiles for minutes on a loaded machine
    result = box.run_as_user(cache, [*words, "--json"], extra, timeout=3 * START_GUARD_S)
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads(result.stdout)["cache_dir"] == extra["NUMBA_CACHE_DIR"]


@pytest.fixture(scope="module")
def warm_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache INSTALL's warm-up line filled, kept between runs, seeded from this checkout's.

    Once per module; a test gives it to its own sandbox's user (:meth:`Sandbox.own_cache`)."""
    key = hashlib.sha1(str(ROOT).encode()).hexdigest()[:12]
    cache = Path(tempfile.gettempdir()) / f"spp-test-unit-cache-{key}"
    cache.mkdir(exist_ok=True)
    box = Sandbox(tmp_path_factory.mktemp("warm-up"))
    _seed_cache(cache, box.unit)
    _warm_cache(box, cache)
    return cache


def _config_check(box: Sandbox, cache: Path) -> None:
    """INSTALL §3's check as written (``sudo -u spp -g dialout ... spp config check``) and the
    unit's ``ExecStartPre=``, in the sandbox, as the user: both must pass."""
    words = _install_doc_command("config check")
    assert words[:3] == ["sudo", "-u", box.user], words
    gid = None
    if words[3] == "-g":
        gid = grp.getgrnam(words[4]).gr_gid
        words = words[2:]
    assert words[3:] == box.unit.command("ExecStartPre"), "INSTALL §3 and the unit differ"
    for argv, group in ((words[3:], gid), (box.unit.command("ExecStartPre"), None)):
        result = box.run_as_user(cache, argv, gid=group)
        assert result.returncode == 0, result.stderr[-3000:]
        assert f"robot {INSTANCE}" in result.stdout


def _start(
    box: Sandbox, cache: Path, systemd: Systemd, broken_stderr: bool = False
) -> tuple[subprocess.Popen[bytes], Path]:
    """``ExecStart=`` in the sandbox. Its output goes to a log file that plays the journal's
    stream (``JOURNAL_STREAM`` names it), or with ``broken_stderr`` into a pipe nobody reads
    (every write fails with EPIPE)."""
    log = box.folder / "service.log"
    argv = box.unit.command("ExecStart")
    if broken_stderr:
        read_end, write_end = os.pipe()
        os.close(read_end)
        try:
            env = box.environment(systemd.address)
            script = box.script(cache, env, argv, as_user=True)
            proc = subprocess.Popen(
                box.argv(script), stdin=subprocess.DEVNULL, stdout=write_end, stderr=write_end,
                env={"PATH": "/usr/bin:/bin"},
            )  # fmt: skip
        finally:
            os.close(write_end)
        return proc, log
    with log.open("wb") as out:
        env = box.environment(systemd.address, out.fileno())
        script = box.script(cache, env, argv, as_user=True)
        proc = subprocess.Popen(
            box.argv(script), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
            env={"PATH": "/usr/bin:/bin"},
        )  # fmt: skip
    return proc, log


def _stop(box: Sandbox, proc: subprocess.Popen[bytes]) -> int:
    proc.send_signal(getattr(signal, box.unit.one("KillSignal", "SIGTERM")))
    try:
        return proc.wait(timeout=box.unit.guard("TimeoutStopSec"))
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _journal(log: Path) -> list[dict[str, Any]]:
    """The log's events; every line must be ``<N>{json}`` (the journal's stream, priorities)."""
    out = []
    for line in log.read_text(errors="replace").splitlines():
        match = re.fullmatch(r"<(\d)>(\{.*\})", line)
        assert match, f"not a journald line: {line!r}"
        event = json.loads(match.group(2))
        event["_priority"] = int(match.group(1))
        out.append(event)
    return out


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ids(pid: int) -> tuple[int, set[int]]:
    status = Path(f"/proc/{pid}/status").read_text()
    uid = int(re.search(r"(?m)^Uid:\s+(\d+)", status).group(1))  # type: ignore[union-attr]
    groups = re.search(r"(?m)^Groups:(.*)$", status).group(1).split()  # type: ignore[union-attr]
    return uid, {int(g) for g in groups}


# --- the tests ----------------------------------------------------------------------------

_PROBE = """
import json, os, sys
out = {}
for path in sys.argv[1:]:
    try:
        with open(os.path.join(path, ".spp-probe"), "w"):
            pass
        os.unlink(os.path.join(path, ".spp-probe"))
        out[path] = "writable"
    except OSError as exc:
        out[path] = type(exc).__name__
listed = {}
for path in ("/root", "/home", "/run/user"):
    try:
        listed[path] = sorted(os.listdir(path))
    except OSError as exc:
        listed[path] = type(exc).__name__
print(json.dumps({"write": out, "list": listed}))
"""


@sandboxed
def test_the_sandbox_is_the_units(tmp_path: Path) -> None:
    """The harness itself: as the user, only the unit's writable paths can be written."""
    box = Sandbox(tmp_path)
    cache = tmp_path / "cache"
    cache.mkdir()
    box.own_cache(cache)
    prefix = box.unit.prefix
    paths = [str(box.state_path), str(box.cache_path), "/tmp", "/var/tmp",  # writable
             str(prefix), str(prefix / "spp_service"), "/etc", "/var/lib", box.home, "/usr",
             "/root", "/home", "/var/cache", "/opt"]  # fmt: skip
    result = box.run_as_user(cache, [sys.executable, "-c", _PROBE, *paths])
    assert result.returncode == 0, result.stderr
    seen = json.loads(result.stdout)
    assert [p for p, v in seen["write"].items() if v == "writable"] == paths[:4], seen
    # ProtectHome=yes: empty and inaccessible, but for the interpreter's folder (see above)
    listed = seen["list"]
    assert listed["/home"] == listed["/run/user"] == "PermissionError", listed
    exposed = {p.parts[2] for p in box._protected_home_exposures() if p.parts[1] == "root"}
    assert listed["/root"] == sorted(exposed), listed
    who = box.run_as_user(cache, ["id", "-u", "-n"])
    assert who.stdout.strip() == box.user


def _kernels(events: list[dict[str, Any]]) -> tuple[int, int]:
    """(loaded, compiled) kernels of the start's ``service.compiled`` line."""
    done = [e for e in events if e["event"] == "service.compiled"]
    assert len(done) == 1, [e["event"] for e in events]
    return done[0]["kernels_loaded"], done[0]["kernels_compiled"]


def _warm_start(box: Sandbox, cache: Path, pki: Path) -> tuple[Systemd, list[dict[str, Any]]]:
    """A start with ``cache`` as the unit's cache, READY and a first WATCHDOG, then a stop:
    systemd's messages and the journal. Checks the user, groups and CPU seconds on the way."""
    systemd = Systemd()
    with _controller(box.folder) as device:
        _install_config_and_pki(box, device, pki)
        _config_check(box, cache)
        t0 = time.monotonic()
        proc, log = _start(box, cache, systemd)
        try:
            ready = systemd.wait_for("READY=1", START_GUARD_S, proc)
            cpu = _cpu_s(proc.pid)
            uid, groups = _ids(proc.pid)
            print(
                f"\nwarm start, as the unit: READY {ready - t0:.1f} s after spawn, {cpu:.1f} s CPU"
            )
            assert cpu < WARM_READY_CPU_S
            assert uid == box.uid and set(box.supplementary) <= groups
            systemd.wait_for("WATCHDOG=1", START_GUARD_S, proc)  # WatchdogSec=: the tick loop
            assert _stop(box, proc) == 0, log.read_text()[-3000:]
            systemd.drain()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            systemd.close()
    # NotifyAccess=main: every message from the main process, as the unit's user
    assert {(pid, uid) for _, pid, uid in systemd.messages} == {(proc.pid, box.uid)}
    return systemd, _journal(log)


@sandboxed
@pytest.mark.timeout(1800)  # a hang guard: a cold cache compiles for minutes under load
def test_the_service_is_ready_under_the_unit_with_a_warm_cache(
    tmp_path: Path, warm_cache: Path, lab_pki: Path
) -> None:
    box = Sandbox(tmp_path)
    box.own_cache(warm_cache)
    systemd, events = _warm_start(box, warm_cache, lab_pki)
    texts = systemd.texts
    assert any(t.startswith("EXTEND_TIMEOUT_USEC=") for t in texts)
    assert any("STOPPING=1" in t for t in texts)
    names = [e["event"] for e in events]
    assert "service.ready" in names, names
    assert names[-1] == "service.stopped", names
    loaded, compiled = _kernels(events)
    assert compiled == 0 and loaded > 0, (loaded, compiled)  # warm: every kernel from the cache
    assert "service.compiling" not in names and "compiling" not in "".join(texts)
    assert all(e["_priority"] <= 6 for e in events)
    # the journal was written where the unit keeps state, by the user, under UMask=
    written = [p for p in box.state.rglob("*") if p.is_file()]
    assert written and all(p.stat().st_uid == box.uid for p in written)
    assert all(p.stat().st_mode & 0o007 == 0 for p in written)


@sandboxed
@pytest.mark.timeout(1800)
def test_a_stderr_nobody_reads_does_not_stop_the_service(
    tmp_path: Path, warm_cache: Path, lab_pki: Path
) -> None:
    box = Sandbox(tmp_path)
    box.own_cache(warm_cache)
    systemd = Systemd()
    with _controller(tmp_path) as device:
        _install_config_and_pki(box, device, lab_pki)
        proc, _ = _start(box, warm_cache, systemd, broken_stderr=True)
        try:
            systemd.wait_for("READY=1", START_GUARD_S, proc)
            systemd.wait_for("WATCHDOG=1", START_GUARD_S, proc)  # the tick loop lives on
            assert proc.poll() is None
            # the unit's Nice=: the service's threads come first on a busy PC
            main_pid = next(pid for text, pid, _uid in systemd.messages if "READY=1" in text)
            assert os.getpriority(os.PRIO_PROCESS, main_pid) == int(Unit.load().one("Nice"))
            assert _stop(box, proc) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            systemd.close()


def _progress(texts: list[str]) -> list[int]:
    return [
        int(m.group(1))
        for t in texts
        for m in [re.search(r"STATUS=compiling the planner \((\d+) s\)", t)]
        if m
    ]


def _cold_start(
    box: Sandbox, pki: Path, until: str, count: int = 1
) -> tuple[Systemd, list[dict[str, Any]], float]:
    cache = box.folder / "cache"
    cache.mkdir()
    box.own_cache(cache)
    systemd = Systemd()
    with _controller(box.folder) as device:
        _install_config_and_pki(box, device, pki)
        t0 = time.monotonic()
        proc, log = _start(box, cache, systemd)
        try:
            seen = t0
            while sum(until in t for t in systemd.texts) < count:
                seen = systemd.wait_for(until, 3 * START_GUARD_S, proc)
            _stop(box, proc)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            systemd.close()
    return systemd, _journal(log), seen - t0


@sandboxed
@pytest.mark.timeout(1800)
def test_a_cold_start_reports_progress_to_systemd_while_it_compiles(
    tmp_path: Path, lab_pki: Path
) -> None:
    box = Sandbox(tmp_path)
    systemd, events, _ = _cold_start(box, lab_pki, "STATUS=compiling the planner (", count=2)
    texts = systemd.texts
    progress = _progress(texts)
    assert len(progress) >= 2 and progress == sorted(progress) and progress[0] < progress[-1]
    for text in texts:  # every progress line pushes systemd's start timeout back
        if "the planner (" in text:
            assert "EXTEND_TIMEOUT_USEC=" in text, text
    assert "READY=1" not in "".join(texts)
    compiling = [e for e in events if e["event"] == "service.compiling"]
    assert compiling and all(e["_priority"] == 6 for e in compiling)
    assert all(e["kernels_compiled"] > 0 for e in compiling)  # said only once one compiles


@sandboxed
@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_cold_start_becomes_ready(tmp_path: Path, lab_pki: Path) -> None:
    box = Sandbox(tmp_path)
    systemd, events, seconds = _cold_start(box, lab_pki, "READY=1")
    print(f"\ncold start under the unit: READY {seconds:.1f} s after spawn")
    names = [e["event"] for e in events]
    assert "service.compiling" in names and "service.compiled" in names
    assert _kernels(events)[1] > 0
    assert len(_progress(systemd.texts)) >= 1


@sandboxed
@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_install_warm_up_fills_an_empty_cache(tmp_path: Path, lab_pki: Path) -> None:
    """INSTALL's warm-up line on an empty cache (not seeded) compiles what a start loads."""
    box = Sandbox(tmp_path)
    cache = tmp_path / "cache"
    cache.mkdir()
    _warm_cache(box, cache)
    box.own_cache(cache)
    _, events = _warm_start(box, cache, lab_pki)
    loaded, compiled = _kernels(events)
    assert compiled == 0 and loaded > 0, (loaded, compiled)
