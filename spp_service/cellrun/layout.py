"""The processes and files of a simulated cell: ports, links, service configs.

``spp cell`` runs everything on loopback. The Zenoh topology (docs/design.md §8,
no router): the cell runner's own session is a peer listening on the
``--listen`` endpoint (outside clients such as ``spp dispatch`` connect
there in client mode and the runner's peer routes for them); every service
is a peer listening on its own free loopback port and connecting to the
runner and to every other service (a full mesh, since peers do not forward
to each other). Multicast scouting is off everywhere.

Each robot gets a folder in the run's temporary directory with its pty link
(made by ``spp sim-controller --link``), its generated service config (TOML,
validated by :func:`spp_service.service.config.parse_config` before it is
written) and its state directory (the job journal). The run's PKI (unless
``--insecure``) lives in the run folder's ``pki/``. The folder is removed
with the run, so no stale link outlives it.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spp_service.errors import ConfigError
from spp_service.service.config import ServiceConfig, load_config, parse_config

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def free_tcp_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports that were free on ``host`` a moment ago.

    All sockets stay bound until every port is read, so the kernel cannot hand
    out one port twice (one at a time, it may). There is an unavoidable race
    with other programs between this call and the real bind; the service then
    fails to listen and the runner reports it.
    """
    with contextlib.ExitStack() as stack:
        ports: list[int] = []
        for _ in range(count):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            sock.bind((host, 0))
            ports.append(sock.getsockname()[1])
        return ports


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r}: TOML config values must be finite")
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        if any(ord(c) < 0x20 for c in escaped):
            raise ConfigError(f"{where} = {value!r}: control characters are not allowed")
        return f'"{escaped}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v, f"{where}[{i}]") for i, v in enumerate(value)) + "]"
    raise ConfigError(f"{where}: cannot write a {type(value).__name__} to TOML")


def to_toml(data: Mapping[str, Any], _prefix: str = "") -> str:
    """TOML text of a nested mapping of scalars, lists of scalars and sub-tables.

    ``None`` values are left out (TOML has no null; our models default them).
    Raises ConfigError for a value TOML cannot hold (NaN, a control character).
    """
    scalars: list[str] = []
    tables: list[str] = []
    for key, value in data.items():
        if not _BARE_KEY.fullmatch(key):
            raise ConfigError(f"{_prefix}{key}: not a bare TOML key")
        if value is None:
            continue
        if isinstance(value, Mapping):
            name = f"{_prefix}{key}"
            body = to_toml(value, f"{name}.")
            tables.append(f"[{name}]\n{body}" if body else f"[{name}]\n")
        else:
            scalars.append(f"{key} = {_toml_value(value, _prefix + key)}\n")
    return "".join(scalars) + "".join("\n" + t for t in tables)


@dataclass(frozen=True)
class RobotFiles:
    """The per-robot paths of a run: pty link, config file, state dir, logs."""

    robot: str
    folder: Path

    @property
    def link(self) -> Path:
        return self.folder / "tty"

    @property
    def config(self) -> Path:
        return self.folder / "service.toml"

    @property
    def state_dir(self) -> Path:
        return self.folder / "state"

    @property
    def pki(self) -> Path:
        """The robot PC's PKI folder (no CA key): :func:`robot_pki`."""
        return self.folder / "pki"

    @property
    def service_log(self) -> Path:
        return self.folder / "service.log"

    @property
    def controller_log(self) -> Path:
        return self.folder / "controller.log"


def robot_pki(pki_dir: Path, robot: str, folder: Path) -> Path:
    """A robot PC's copy of the cell's PKI in ``folder``: ca.pem, roles.json, its cert and key.

    What deploy/INSTALL.md copies to each robot PC, never the CA's key (a
    service refuses a PKI folder holding ``ca.key``). Returns ``folder``.
    Raises ConfigError when one of the files is missing.
    """
    import shutil

    folder.mkdir(parents=True, exist_ok=True)
    for name in ("ca.pem", "roles.json", f"{robot}.pem", f"{robot}.key"):
        try:
            shutil.copy2(pki_dir / name, folder / name)
        except OSError as exc:
            raise ConfigError(f"pki {pki_dir}: cannot copy {name} for {robot}: {exc}") from exc
    return folder


def service_config(
    robot: str,
    cell_name: str,
    layout: str,
    files: RobotFiles,
    listen: str,
    connect: Sequence[str],
    tick_period_s: float = 0.2,
    pki_dir: Path | None = None,
    mode: str = "peer",
) -> ServiceConfig:
    """The validated config of one robot's service in the simulated cell.

    ``listen`` is this service's own endpoint, ``connect`` the runner's and
    the other services' endpoints; ``mode`` ``"client"``: a client of the router
    at ``connect`` (``listen`` empty, nothing else to connect to); ``pki_dir``
    the cell's PKI folder (mutual TLS and access control; the endpoints are
    then ``tls/``), None for plain links. Paths (the PKI folder, a cell file)
    are made absolute here, from the working directory: the config is read
    from the run folder, where a relative path would name another place.
    Raises ConfigError naming any bad field.
    """
    if "/" in layout or layout.endswith(".toml"):
        layout = str(Path(layout).expanduser().resolve())
    if pki_dir is not None:
        pki_dir = Path(pki_dir).expanduser().resolve()
    data: dict[str, Any] = {
        "robot": robot,
        "state_dir": str(files.state_dir),
        "cell": {"name": cell_name, "layout": layout},
        "serial": {"port": str(files.link)},
        "zenoh": {
            "mode": mode,
            "listen": [listen] if listen else [],
            "connect": list(connect),
            "multicast_scouting": False,
            "pki_dir": str(pki_dir) if pki_dir is not None else None,
        },
        "tick": {"period_s": tick_period_s},
        "metrics": {"port": 0},  # three services on one host: no shared default port
    }
    return parse_config(data)


def write_service_config(config: ServiceConfig, path: Path) -> None:
    """Write ``config`` as TOML and read it back through the service's loader.

    The read-back makes sure the service will see exactly this config;
    raises ConfigError if it would not.
    """
    text = to_toml(config.model_dump(mode="json"))
    path.write_text(text, encoding="utf-8")
    again = load_config(path)
    if again != config:
        raise ConfigError(f"{path}: the written service config does not read back the same")
