"""Which strategy table a service loads when its config names none."""

from __future__ import annotations

from pathlib import Path

from spp_service.planner.strategy_table import cell_table_path, default_table_path
from spp_service.service.strategies import load_chooser


def test_a_cell_with_its_own_shipped_table_uses_it() -> None:
    chooser = load_chooser(None, "line-6")
    assert "strategies-line-6.json" in chooser.source
    assert cell_table_path("line-6").is_file()


def test_the_paper_cell_and_a_cell_without_a_table_use_the_default() -> None:
    default = str(default_table_path())
    assert default in load_chooser(None, "paper-1.1").source
    assert not cell_table_path("ring-8").is_file()
    assert default in load_chooser(None, "ring-8").source


def test_a_named_table_wins(tmp_path: Path) -> None:
    named = tmp_path / "mine.json"
    named.write_bytes(cell_table_path("line-6").read_bytes())
    assert str(named) in load_chooser(named, "paper-1.1").source
