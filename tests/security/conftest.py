"""A secured idle cell and the identities that try it: its own, a foreign CA's, an expired
one, the previous generation of a rotated one and a revoked one (their keys kept as a thief
would keep them)."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import signal
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from spp_service.cellrun.process import CellProcess, alive
from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.security.pki import Pki, Role

CELL = "sec"
ROBOTS = ("r1", "r2", "r3")


@dataclass(frozen=True)
class Pkis:
    """The cell's PKI (with an expired operator ``late``), a foreign one (``op`` too), and
    ``stolen``: folders holding the rotated-out ``op2`` (generation 1 of an operator now at
    generation 2) and the revoked operator ``gone``, each with the roles.json of its day."""

    cell: Pki
    foreign: Pki
    stolen: dict[str, Path]


@pytest.fixture(scope="module")
def pkis(tmp_path_factory: pytest.TempPathFactory) -> Pkis:
    folder = tmp_path_factory.mktemp("pki")
    identities = [(r, Role.ROBOT) for r in ROBOTS]
    identities += [("cell", Role.OPERATOR), ("op", Role.OPERATOR), ("obs", Role.OBSERVER)]
    cell = Pki.init(folder / "cell", CELL, identities)
    past = dt.datetime.now(dt.UTC) - dt.timedelta(days=10)
    cell.issue("late", Role.OPERATOR, days=1, not_before=past)
    for name in ("op2", "gone"):
        cell.issue(name, Role.OPERATOR)
    stolen = {}
    for name in ("op2", "gone"):
        copy = stolen[name] = folder / f"stolen-{name}"
        copy.mkdir()
        for f in ("ca.pem", "roles.json", f"{name}.pem", f"{name}.key"):
            shutil.copy(cell.folder / f, copy / f)
    cell.issue("op2", Role.OPERATOR)  # rotated: generation 2
    cell.remove("gone")  # revoked
    foreign = Pki.init(folder / "foreign", CELL, [("op", Role.OPERATOR), ("r2", Role.ROBOT)])
    return Pkis(cell, foreign, stolen)


@dataclass(frozen=True)
class SecuredCell:
    """A running ``spp cell --pki`` with no jobs of its own: endpoints and PKI."""

    process: CellProcess
    endpoint: str
    pki: Pki
    service_endpoints: dict[str, str]

    def client(self, identity: str = "op", timeout_s: float = 3.0) -> OperatorClient:
        return OperatorClient(
            CELL,
            ConnectOptions(
                endpoints=(self.endpoint,),
                timeout_s=timeout_s,
                pki=self.pki.folder,
                identity=identity,
            ),
        )


def _service_endpoints(process: CellProcess) -> dict[str, str]:
    """Each robot's own listen endpoint, read from the configs the runner wrote."""
    import tomllib

    out: dict[str, str] = {}
    for command in process.children().values():
        if " service --config " in command:
            path = Path(command.split(" service --config ", 1)[1].split()[0])
            config = tomllib.loads(path.read_text(encoding="utf-8"))
            out[config["robot"]] = config["zenoh"]["listen"][0]
    return out


@pytest.fixture(scope="module")
def secured_cell(pkis: Pkis) -> Iterator[SecuredCell]:
    """An idle secured cell for the module; at the end SIGTERM stops it and every child."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tls/127.0.0.1:{sock.getsockname()[1]}"
    # the run outlasts the module on a loaded machine (the end here is the SIGTERM below)
    argv = ["--jobs", "0", "--duration", "900", "--name", CELL, "--listen", endpoint]
    with CellProcess([*argv, "--pki", str(pkis.cell.folder), "--quiet", "--json"]) as cell:
        cell.wait_ready()
        family = cell.children()
        yield SecuredCell(cell, endpoint, pkis.cell, _service_endpoints(cell))
        cell.signal(signal.SIGTERM)
        status, out = cell.finish(60)
        assert status == 128 + signal.SIGTERM
        assert json.loads(out)["overlaps"] == 0
        assert not [pid for pid in family if alive(pid)]
