"""``dustdata stats``: Table 3 of a build, counted again from the store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dustdata.cli import main
from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.stats import build_stats, render
from dustdata.errors import StoreError

import split_builds


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("stats")
    out = root / "out"
    assert split_builds.build(split_builds.make_scenes(root), out).ok
    return out


def recount(build: Path) -> dict[str, dict[str, object]]:
    """Per subset from the point files and the split lists, not from the manifest's counts."""
    subsets = {"hall": [*split_builds.HALL], "spare": ["s1"]}
    counts: dict[str, dict[str, object]] = {}
    for subset, names in subsets.items():
        frames = points = dust = 0
        for name in names:
            part = pq.read_table(build / "points" / f"recording={name}", columns=["frame", "label"])
            frames += len(np.unique(part.column("frame").to_numpy()))
            points += part.num_rows
            dust += int(np.count_nonzero(part.column("label").to_numpy() == 1))
        lists = [build / "splits" / subset / f"{split}.txt" for split in SPLIT_NAMES]
        lengths = [len(path.read_text().splitlines()) for path in lists] if lists[0].exists() else None
        counts[subset] = {"recordings": len(names), "frames": frames, "points": points, "dust": dust, "lists": lengths}
    return counts


def test_stats_equal_the_store(built: Path) -> None:
    rows = {row.subset: row for row in build_stats(built)}
    expected = recount(built)
    for subset, counted in expected.items():
        row = rows[subset]
        assert (row.recordings, row.point_clouds, row.points, row.dust_points) == (
            counted["recordings"],
            counted["frames"],
            counted["points"],
            counted["dust"],
        )
        assert row.formats == ("scene",)
        lengths = counted["lists"]
        if lengths is None:
            assert row.split_percent is None
        else:
            assert isinstance(lengths, list)
            assert row.split_percent == tuple(round(100 * count / sum(lengths), 4) for count in lengths)
    total = rows["total"]
    assert total.points == sum(int(counted["points"]) for counted in expected.values())  # type: ignore[call-overload]
    assert total.dust_percent == pytest.approx(100 * sum(int(c["dust"]) for c in expected.values()) / total.points)  # type: ignore[call-overload]


def test_stats_formats(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rows = build_stats(built)
    markdown = render(rows, "markdown").splitlines()
    assert markdown[0] == "| subset | recordings | point clouds | points | % dust | format | train / val / test (%) |"
    assert markdown[1] == "|---|---:|---:|---:|---:|---|---|"
    hall = rows[0]
    assert hall.split_percent is not None
    shares = " / ".join(f"{share:02.0f}" for share in hall.split_percent)
    assert (
        markdown[2]
        == f"| hall | 6 | {hall.point_clouds:,} | {hall.points:,} | {hall.dust_percent:.1f} | scene | {shares} |"
    )
    assert markdown[-1].startswith("| total | 7 |")
    for output_format in ("table", "json"):
        with pytest.raises(SystemExit) as exited:
            main(["stats", str(built), "--format", output_format])
        assert exited.value.code == 0
        text = capsys.readouterr().out
        if output_format == "json":
            document = json.loads(text)
            assert [entry["subset"] for entry in document["subsets"]] == ["hall", "spare"]
            assert document["subsets"][1]["split_percent"] is None
            assert document["total"]["points"] == rows[-1].points
        else:
            assert text.splitlines()[0].split()[:3] == ["subset", "recordings", "point"]
            assert text.splitlines()[1].startswith("hall ")


def test_stats_of_a_folder_that_is_no_build(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="cannot read the build's manifest"):
        build_stats(tmp_path)
