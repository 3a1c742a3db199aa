"""``python -m dustdata.demo``: a fresh folder, the longest chain, a per-subset summary."""

from __future__ import annotations

from pathlib import Path

import pytest

from dustdata.demo import MARKER, fresh_folder, run_demo
from dustdata.errors import DustdataError


def test_fresh_folder_replaces_an_earlier_demo_and_nothing_else(tmp_path: Path) -> None:
    earlier = tmp_path / "earlier"
    fresh_folder(earlier)
    (earlier / "left-over.txt").write_text("x")
    fresh_folder(earlier)
    assert sorted(item.name for item in earlier.iterdir()) == [MARKER]
    placeholder = tmp_path / "placeholder"  # what the demo wrote before the simulator
    (placeholder / "store").mkdir(parents=True)
    fresh_folder(placeholder)
    assert sorted(item.name for item in placeholder.iterdir()) == [MARKER]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(DustdataError, match="not an earlier demo"):
        fresh_folder(foreign)
    assert (foreign / "thesis.tex").read_text() == "keep me"


def test_demo_simulates_builds_and_summarises(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    run_demo(out, seed=3, scale=0.1)
    printed = capsys.readouterr().out
    assert (out / "sim" / "dataset.toml").is_file()
    assert (out / "dataset").is_dir() or (out / "stores").is_dir()
    for subset in ("interior-1", "interior-2", "exterior-1", "exterior-2", "caren"):
        assert sum(line.startswith(subset) for line in printed.splitlines()) >= 2  # build table and truth table
    assert "demo done" in printed
