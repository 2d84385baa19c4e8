"""The preflight: every config the service cannot run is refused before anything opens."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from sim_backend.pty_controller import SimController
from spp_service.model.cell import load_cell
from spp_service.security.pki import Pki, Role
from spp_service.service.config import load_config
from spp_service.service.preflight import preflight, waypoint_bytes

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def provisioning(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    folder = tmp_path_factory.mktemp("provisioning") / "pki"
    return Pki.init(
        folder, "lab", [("r1", Role.ROBOT), ("r2", Role.ROBOT), ("alice", Role.OPERATOR)]
    )


def _robot_pc_pki(provisioning: Pki, folder: Path, name: str = "r1") -> Path:
    """What INSTALL.md copies to a robot PC: ca.pem, roles.json, the robot's cert and key."""
    folder.mkdir()
    for file in ("ca.pem", "roles.json", f"{name}.pem", f"{name}.key"):
        shutil.copy2(provisioning.folder / file, folder / file)
    return folder


def _config(tmp_path: Path, pki: Path | None, extra: str = "", zenoh: str = "") -> Path:
    path = tmp_path / "r1.toml"
    lines = [
        'robot = "r1"',
        'state_dir = "state"',
        "[cell]",
        'name = "lab"',
        "[serial]",
        'port = "/dev/null"',  # a character device this user may read and write
        extra,
        "[zenoh]",
        'listen = ["tls/127.0.0.1:7447"]' if pki is not None else "",
        f'pki_dir = "{pki}"' if pki is not None else "",
        zenoh,
        "",
    ]
    path.write_text("\n".join(lines))
    return path


def _fields(path: Path, host: bool = True) -> list[str]:
    return [p.field for p in preflight(load_config(path), host=host)]


def test_a_robot_pc_config_with_its_pki_passes(tmp_path: Path, provisioning: Pki) -> None:
    pki = _robot_pc_pki(provisioning, tmp_path / "pki")
    assert preflight(load_config(_config(tmp_path, pki))) == []


def test_a_missing_pki_folder_is_refused(tmp_path: Path) -> None:
    problems = preflight(load_config(_config(tmp_path, tmp_path / "nowhere")))
    assert [p.field for p in problems] == ["zenoh.pki_dir"]
    assert "no such folder" in problems[0].reason
    # for a config written for another PC, the folder is not looked for
    assert _fields(_config(tmp_path, tmp_path / "nowhere"), host=False) == []


def test_the_ca_key_on_a_robot_pc_is_refused(tmp_path: Path, provisioning: Pki) -> None:
    pki = _robot_pc_pki(provisioning, tmp_path / "pki")
    shutil.copy2(provisioning.ca_key, pki / "ca.key")
    problems = preflight(load_config(_config(tmp_path, pki)))
    assert [p.field for p in problems] == ["zenoh.pki_dir"]
    assert "ca.key" in problems[0].reason


def test_another_robots_identity_is_refused(tmp_path: Path, provisioning: Pki) -> None:
    pki = _robot_pc_pki(provisioning, tmp_path / "pki", name="r2")
    fields = _fields(_config(tmp_path, pki, zenoh='identity = "r2"'))
    assert "zenoh.identity" in fields


def test_missing_identity_files_are_named(tmp_path: Path, provisioning: Pki) -> None:
    pki = _robot_pc_pki(provisioning, tmp_path / "pki")
    (pki / "r1.key").unlink()
    (pki / "ca.pem").unlink()
    text = "\n".join(map(str, preflight(load_config(_config(tmp_path, pki)))))
    assert "r1.key" in text and "ca.pem" in text


def test_a_pki_of_another_cell_is_refused(tmp_path: Path) -> None:
    other = Pki.init(tmp_path / "other", "kitchen", [("r1", Role.ROBOT)])
    (other.ca_key).unlink()
    problems = preflight(load_config(_config(tmp_path, other.folder)))
    assert [p.field for p in problems] == ["zenoh.pki_dir"]
    assert "kitchen" in problems[0].reason


@pytest.mark.parametrize(("baud", "refused"), [(1200, True), (4800, True), (9600, False)])
def test_a_baud_rate_too_slow_for_a_waypoint_per_tick_is_refused(
    tmp_path: Path, baud: int, refused: bool
) -> None:
    path = _config(tmp_path, None, extra=f"baud = {baud}")
    problems = preflight(load_config(path))
    assert ("serial.baud" in [p.field for p in problems]) is refused
    assert all("use 9600 baud or faster" in p.reason for p in problems)
    # 9600 baud carries 192 bytes per 0.2 s tick, 1200 baud 24
    assert 24 < waypoint_bytes(load_config(path)) < 192 * 0.8


def test_h_below_the_planners_bound_is_refused(tmp_path: Path) -> None:
    path = _config(tmp_path, None)
    path.write_text(path.read_text() + "[planner]\nh_m = 0.001\n")
    problems = preflight(load_config(path))
    assert [p.field for p in problems] == ["planner.h_m"]
    assert "bound 0.09" in problems[0].reason
    path.write_text(path.read_text().replace("h_m = 0.001", "h_m = 0.12"))
    assert preflight(load_config(path)) == []


@pytest.mark.parametrize(
    ("port", "needle"),
    [
        ("/dev/ttyNOSUCH9", "no such device"),
        ("/tmp", "not a character device"),
        ("bogus://x", "no URL handler"),
    ],
)
def test_the_serial_port_is_checked(tmp_path: Path, port: str, needle: str) -> None:
    path = _config(tmp_path, None)
    path.write_text(path.read_text().replace('"/dev/null"', f'"{port}"'))
    problems = preflight(load_config(path))
    assert [p.field for p in problems] == ["serial.port"]
    assert needle in problems[0].reason


def test_cell_file_and_strategy_table_are_checked(tmp_path: Path) -> None:
    path = _config(tmp_path, None)
    text = path.read_text()
    path.write_text(text.replace('name = "lab"', 'name = "lab"\nlayout = "nosuch.toml"'))
    assert _fields(path) == ["cell.layout"]
    (tmp_path / "table.json").write_text("{}")
    path.write_text(text + '[planner]\nstrategy_table = "table.json"\n')
    assert _fields(path) == ["planner.strategy_table"]
    path.write_text(text.replace('robot = "r1"', 'robot = "r9"').replace("r1", "r9"))
    assert "robot" in _fields(path)


def test_config_check_refuses_the_broken_configs_naming_the_field(
    tmp_path: Path,
    provisioning: Pki,
    capsys: pytest.CaptureFixture[str],
    spp_config_cli: Callable[[list[str]], int],
) -> None:
    pki = _robot_pc_pki(provisioning, tmp_path / "pki")
    shutil.copy2(provisioning.ca_key, pki / "ca.key")
    path = _config(tmp_path, pki, extra="baud = 1200", zenoh='identity = "r2"')
    assert spp_config_cli(["config", "check", "--json", str(path)]) == 2
    doc = json.loads(capsys.readouterr().out)
    fields = {p["field"] for p in doc["files"][0]["problems"]}
    assert {"zenoh.identity", "zenoh.pki_dir", "serial.baud"} <= fields
    assert spp_config_cli(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "serial.baud = 1200" in err and "zenoh.identity = 'r2'" in err


def _break(case: str, tmp_path: Path, provisioning: Pki) -> Path:
    """A robot PC's config of r1, broken one way; the config file's path."""
    pki = _robot_pc_pki(provisioning, tmp_path / "pki")
    extra, zenoh = "", ""
    if case == "pki_dir missing":
        shutil.rmtree(pki)
    elif case == "roles.json missing":
        (pki / "roles.json").unlink()
    elif case == "another robot's identity":
        zenoh = 'identity = "r2"'
    elif case == "the CA's key on the robot PC":
        shutil.copy2(provisioning.ca_key, pki / "ca.key")
    elif case == "an operator's identity":
        shutil.copy2(provisioning.folder / "alice.pem", pki / "alice.pem")
        shutil.copy2(provisioning.folder / "alice.key", pki / "alice.key")
        zenoh = 'identity = "alice"'
    elif case == "no serial device":
        extra = 'port = "/dev/ttyNOSUCH9"'
    elif case == "a baud rate too slow":
        extra = "baud = 1200"
    path = _config(tmp_path, pki, zenoh=zenoh)
    text = path.read_text()
    if extra.startswith("port"):
        text = text.replace('port = "/dev/null"', extra)
    elif extra:
        text = text.replace('port = "/dev/null"', f'port = "/dev/null"\n{extra}')
    if case == "no cell file":
        text = text.replace('name = "lab"', 'name = "lab"\nlayout = "nosuch.toml"')
    elif case == "a broken strategy table":
        (tmp_path / "table.json").write_text("{}")
        text += '[planner]\nstrategy_table = "table.json"\n'
    elif case == "a robot the cell lacks":
        text = text.replace('robot = "r1"', 'robot = "r9"')
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("case", "field", "reason"),
    [
        ("pki_dir missing", "zenoh.pki_dir", "no such folder"),
        ("roles.json missing", "zenoh.pki_dir", "roles.json"),
        ("another robot's identity", "zenoh.identity", "'r2'"),
        ("an operator's identity", "zenoh.identity", "'alice'"),
        ("the CA's key on the robot PC", "zenoh.pki_dir", "holds ca.key"),
        ("no serial device", "serial.port", "no such device"),
        ("a baud rate too slow", "serial.baud", "1200"),
        ("no cell file", "cell.layout", "no such file"),
        ("a broken strategy table", "planner.strategy_table", "table.json"),
        ("a robot the cell lacks", "robot", "'r9'"),
    ],
)
def test_config_check_refuses_each_broken_config_naming_the_field(
    case: str,
    field: str,
    reason: str,
    tmp_path: Path,
    provisioning: Pki,
    capsys: pytest.CaptureFixture[str],
    spp_config_cli: Callable[[list[str]], int],
) -> None:
    path = _break(case, tmp_path, provisioning)
    assert spp_config_cli(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    lines = [ln.strip() for ln in err.splitlines() if ln.strip().startswith(f"{field} = ")]
    assert lines and any(reason in ln for ln in lines), err
    # mended, the same config passes: the refusal was that field's
    mended = _config(tmp_path, _repair(tmp_path, provisioning))
    assert spp_config_cli(["config", "check", str(mended)]) == 0, capsys.readouterr().err


def _repair(tmp_path: Path, provisioning: Pki) -> Path:
    shutil.rmtree(tmp_path / "pki", ignore_errors=True)
    return _robot_pc_pki(provisioning, tmp_path / "pki")


def test_the_service_refuses_a_missing_pki_folder_before_it_touches_the_arm(
    tmp_path: Path, sim_controller: Callable[..., SimController]
) -> None:
    """``spp service`` runs the same preflight first: no byte to the arm, no journal folder."""
    with sim_controller(load_cell("paper-1.1"), tmp_path) as sim:
        path = _config(tmp_path, tmp_path / "nowhere")
        path.write_text(path.read_text().replace('"/dev/null"', f'"{sim.port}"'))
        result = subprocess.run(
            [sys.executable, "-m", "spp_service.cli.main", "service", "--config", str(path)],
            capture_output=True, text=True, timeout=120, check=False,
            env={**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'drivers'}"},
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert "zenoh.pki_dir = " in result.stderr and "no such folder" in result.stderr
        assert sim.bytes_in == 0 and sim.command_log() == []
    assert not (tmp_path / "state").exists()
    events = [json.loads(ln)["event"] for ln in result.stderr.splitlines() if ln.startswith("{")]
    assert not [e for e in events if e.startswith(("driver.", "zenoh.", "journal."))], events
