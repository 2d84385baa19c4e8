"""Atomic writes: readers see the old file or the new one, with plain-write permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from spp_service.atomic import atomic_path, check_writable
from spp_service.errors import ConfigError


def test_new_file_gets_the_permissions_of_a_plain_write(tmp_path: Path) -> None:
    target = tmp_path / "table.json"
    old = os.umask(0o022)
    try:
        with atomic_path(target, "the table") as tmp:
            tmp.write_text("{}")
    finally:
        os.umask(old)
    assert target.read_text() == "{}"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # readable by the service user


def test_replacing_keeps_the_mode_and_a_failure_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "table.json"
    target.write_text("old")
    target.chmod(0o640)
    with pytest.raises(RuntimeError), atomic_path(target, "the table") as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.json"]  # no temporary left
    with atomic_path(target, "the table") as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and stat.S_IMODE(target.stat().st_mode) == 0o640


def test_a_missing_folder_is_a_config_error_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "trace.jsonl"
    with pytest.raises(ConfigError, match="nowhere"):
        check_writable(missing, "the trace")
    with pytest.raises(ConfigError, match="the trace"), atomic_path(missing, "the trace"):
        pass
