"""croissant.json of a release, read by mlcroissant itself: it validates, and its test split is the test frames."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from dustdata.views.release.assemble import ReleaseRequest, make_release

import split_builds

ROOT = Path(__file__).resolve().parents[1]

#: Every record of each split through mlcroissant's own filter, as (split field, recording, source frame, points).
MLCROISSANT_LOAD = r"""
import json, sys
import mlcroissant as mlc
dataset = mlc.Dataset(jsonld=sys.argv[1])
report = {}
for split in ("train", "validation", "test"):
    rows = []
    for record in dataset.records(record_set="point_clouds", filters={"point_clouds/split": split}):
        text = lambda value: value.decode() if isinstance(value, bytes) else str(value)
        rows.append([
            text(record["point_clouds/split"]),
            text(record["point_clouds/recording"]),
            int(record["point_clouds/source_frame"]),
            len(record["point_clouds/x"]),
            int(record["point_clouds/n_points"]),
        ])
    report[split] = rows
print(json.dumps(report))
"""


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("croissant")
    config = split_builds.make_scenes(root)
    assert split_builds.build(config, root / "out").ok
    make_release(root / "out", root / "release", ReleaseRequest("2.1.0"))
    return root / "release"


def _frames_of(release: Path, split: str) -> list[tuple[str, int, int]]:
    rows = []
    for path in sorted((release / "data").glob(f"{split}-*.parquet")):
        table = pq.read_table(path, columns=["recording", "source_frame", "n_points"]).to_pylist()
        rows += [(row["recording"], row["source_frame"], row["n_points"]) for row in table]
    return rows


def test_croissant_validates(release: Path, mlcroissant_python: Path) -> None:
    result = subprocess.run(
        [mlcroissant_python.parent / "mlcroissant", "validate", "--jsonld", str(release / "croissant.json")],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "error(s)" not in result.stderr


def test_croissant_splits_load_exactly_their_frames(release: Path, mlcroissant_python: Path) -> None:
    result = subprocess.run(
        [mlcroissant_python, "-c", MLCROISSANT_LOAD, str(release / "croissant.json")],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    test_list = (release / "splits" / "hall" / "test.txt").read_text().splitlines()
    loaded_test = sorted((recording, frame) for _, recording, frame, _, _ in report["test"])
    assert loaded_test == sorted((line.split("/")[0], int(line.split("/")[1])) for line in test_list)
    for split in ("train", "validation", "test"):
        rows = report[split]
        assert rows, split
        assert {row[0] for row in rows} == {split}
        assert sorted((recording, frame, count) for _, recording, frame, count, _ in rows) == sorted(
            _frames_of(release, split)
        )
        assert all(points == total for _, _, _, points, total in rows)


def test_croissant_metadata(release: Path) -> None:
    document = json.loads((release / "croissant.json").read_text())
    assert document["conformsTo"] == "http://mlcommons.org/croissant/1.1"
    assert document["version"] == "2.1.0"
    assert document["license"] == "https://creativecommons.org/licenses/by/4.0/"
    assert "@misc{splittest210" in document["citeAs"]
    sums = dict(reversed(line.split("  ", 1)) for line in (release / "SHA256SUMS").read_text().splitlines())
    objects = [entry for entry in document["distribution"] if entry["@type"] == "cr:FileObject"]
    assert sorted(entry["contentUrl"] for entry in objects) == sorted(p for p in sums if p.startswith("data/"))
    assert all(entry["sha256"] == sums[entry["contentUrl"]] for entry in objects)
    splits = next(entry for entry in document["recordSet"] if entry["@id"] == "splits")
    assert splits["dataType"] == "cr:Split"
