"""``python -m dustdata.demo``: a fresh folder, the longest chain, a per-subset summary."""

from __future__ import annotations

from pathlib import Path

import pytest

from dustdata.demo import fresh_folder, run_demo
from dustdata.errors import DustdataError
from dustdata.files import MARKER, marker_kind


def test_fresh_folder_replaces_an_earlier_demo_and_nothing_else(tmp_path: Path) -> None:
    earlier = tmp_path / "earlier"
    fresh_folder(earlier)
    (earlier / "sim").mkdir()
    (earlier / "sim" / "dataset.toml").write_text("x")
    (earlier / "notes.txt").write_text("the user's")
    fresh_folder(earlier)
    # the demo's own outputs are gone, the user's file is not
    assert sorted(item.name for item in earlier.iterdir()) == [MARKER, "notes.txt"]
    assert marker_kind(earlier) == "demo"
    placeholder = tmp_path / "placeholder"  # what the demo wrote before the simulator and before markers
    (placeholder / "store").mkdir(parents=True)
    (placeholder / ".dustdata-demo").write_text("old marker")
    fresh_folder(placeholder)
    assert sorted(item.name for item in placeholder.iterdir()) == [MARKER]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(DustdataError, match="not made by dustdata demo"):
        fresh_folder(foreign)
    assert sorted(item.name for item in foreign.iterdir()) == ["thesis.tex"]
    assert (foreign / "thesis.tex").read_text() == "keep me"


def test_demo_simulates_builds_and_summarises(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    run_demo(out, seed=3, scale=0.1)
    printed = capsys.readouterr().out
    assert (out / "sim" / "dataset.toml").is_file()
    assert (out / "dataset").is_dir() or (out / "stores").is_dir()
    for subset in ("interior-1", "interior-2", "exterior-1", "exterior-2", "caren"):
        assert sum(line.startswith(subset) for line in printed.splitlines()) >= 2  # build table and truth table
    solid = next(line for line in printed.splitlines() if line.startswith("solid-object (people, carts) returns"))
    assert all(f"{subset} " in solid for subset in ("interior-1", "interior-2", "exterior-1", "exterior-2", "caren"))
    assert "demo done" in printed
