"""Parquet for training: the Hugging Face layout, read back by pyarrow and by `datasets` itself."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dustdata.build.pipeline import build_dataset
from dustdata.cli import main
from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.store import iter_frames
from dustdata.errors import BuildError
from dustdata.frame import LABEL_DUST
from dustdata.views.parquet import HF_SPLITS, ROW_SCHEMA, write_parquet

import build_scene
import split_builds

ROOT = Path(__file__).resolve().parents[1]
SHARD = re.compile(r"^(train|validation|test)-(\d{5})-of-(\d{5})\.parquet$")
#: Columns whose values the digest covers, with the dtype they are hashed in.
DIGEST_COLUMNS = {"x": "float32", "y": "float32", "z": "float32", "intensity": "float32", "label": "uint8"}

DATASETS_LOAD = r"""
import hashlib, json, sys
import datasets
import numpy as np
columns = json.loads(sys.argv[3])
loaded = datasets.load_dataset("parquet", data_dir=sys.argv[1], cache_dir=sys.argv[2])
report = {}
for name, split in loaded.items():
    rows = split.with_format("numpy")
    digests = []
    for index in range(len(split)):
        row = rows[index]
        digest = hashlib.sha256()
        for column, dtype in columns.items():
            digest.update(np.asarray(row[column]).astype(dtype).tobytes())
        digests.append([str(row["recording"]), int(row["frame"]), digest.hexdigest()])
    report[name] = {"rows": len(split), "columns": split.column_names, "digests": digests}
print(json.dumps(report))
"""


def digest(points: dict[str, np.ndarray]) -> str:
    value = hashlib.sha256()
    for column, dtype in DIGEST_COLUMNS.items():
        value.update(np.asarray(points[column]).astype(dtype).tobytes())
    return value.hexdigest()


def store_digests(build: Path) -> dict[tuple[str, int], str]:
    frames = json.loads((build / "manifest.json").read_text())["recordings"]
    return {
        (frame.recording, frame.frame): digest(frame.points)
        for entry in frames
        for frame in iter_frames(build, entry["name"])
    }


def listed(build: Path) -> dict[str, set[tuple[str, int]]]:
    """The lists on disk as HF split -> (recording, store frame)."""
    table = pq.read_table(build / "frames.parquet").to_pylist()
    to_frame = {(row["recording"], int(json.loads(row["attrs"])["source_frame"])): row["frame"] for row in table}
    result: dict[str, set[tuple[str, int]]] = {}
    for split in SPLIT_NAMES:
        lines = (build / "splits" / "hall" / f"{split}.txt").read_text().splitlines()
        keys = [(line.rpartition("/")[0], int(line.rpartition("/")[2])) for line in lines]
        result[HF_SPLITS[split]] = {(name, to_frame[name, source]) for name, source in keys}
    return result


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("export")
    config = split_builds.make_scenes(
        root, '[exports]\nformats = ["parquet"]\n[exports.parquet]\nshard_points = 2500\n'
    )
    out = root / "out"
    result = split_builds.build(config, out)
    assert result.ok
    assert any(line.startswith("export parquet: ") and "written" in line for line in result.notes)
    return out


def test_export_layout_rows_and_row_groups(built: Path) -> None:
    export = built / "exports" / "parquet"
    names = sorted(path.name for path in (export / "data").iterdir())
    assert names
    assert all(SHARD.match(name) for name in names)
    for split in HF_SPLITS.values():
        mine = [SHARD.match(name) for name in names if name.startswith(f"{split}-")]
        assert [int(match[2]) for match in mine if match] == list(range(len(mine)))
        assert {int(match[3]) for match in mine if match} == {len(mine)}
    expected = listed(built)
    digests = store_digests(built)
    for split in HF_SPLITS.values():
        seen: list[tuple[str, int]] = []
        for path in sorted((export / "data").glob(f"{split}-*.parquet")):
            parquet = pq.ParquetFile(path)
            assert parquet.metadata.num_row_groups == parquet.metadata.num_rows  # one point cloud per row group
            assert parquet.metadata.row_group(0).column(8).compression == "ZSTD"
            table = parquet.read()
            assert len(set(table.column("recording").to_pylist())) == 1  # one recording per file
            assert sum(table.column("n_points").to_pylist()) <= 2500 or table.num_rows == 1
            for row in table.to_pylist():
                key = (row["recording"], row["frame"])
                assert digest({column: np.asarray(row[column]) for column in DIGEST_COLUMNS}) == digests[key]
                assert row["n_points"] == len(row["x"])
                seen.append(key)
        assert len(seen) == len(set(seen))
        assert set(seen) == expected[split]
    card = (export / "README.md").read_text()
    assert "  - split: validation\n    path: data/validation-*" in card
    assert "license: cc-by-4.0" in card


def test_rows_carry_the_labels_not_the_pre_labelers_score_and_cue(built: Path) -> None:
    stored = {name for path in (built / "points").glob("recording=*/*.parquet") for name in pq.read_schema(path).names}
    assert {"prelabel_score", "prelabel_cue"} <= stored  # the build has them ...
    for path in sorted((built / "exports" / "parquet" / "data").iterdir()):
        assert pq.read_schema(path).names == ROW_SCHEMA.names  # ... the training rows do not (docs/formats.md)


def test_datasets_loads_the_three_splits_with_the_right_rows(
    built: Path, datasets_python: Path, tmp_path: Path
) -> None:
    export = built / "exports" / "parquet"
    run = subprocess.run(
        [str(datasets_python), "-c", DATASETS_LOAD, str(export), str(tmp_path / "cache"), json.dumps(DIGEST_COLUMNS)],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    report = json.loads(run.stdout)
    expected = listed(built)
    digests = store_digests(built)
    assert set(report) == {"train", "validation", "test"}
    for split, rows in report.items():
        assert rows["rows"] == len(expected[split]) > 0
        assert {(name, frame) for name, frame, _ in rows["digests"]} == expected[split]
        assert all(digests[name, frame] == value for name, frame, value in rows["digests"])
        assert {"x", "y", "z", "intensity", "reflectivity", "echo", "ring", "column", "label"} <= set(rows["columns"])


def _files(export: Path) -> dict[str, tuple[int, int]]:
    return {path.name: (path.stat().st_ino, path.stat().st_mtime_ns) for path in (export / "data").iterdir()}


def test_rebuild_rewrites_only_the_recording_whose_labels_changed(tmp_path: Path) -> None:
    config = split_builds.make_scenes(tmp_path, '[exports]\nformats = ["parquet"]\n')
    out = tmp_path / "out"
    split_builds.build(config, out)
    export = out / "exports" / "parquet"
    before = _files(export)
    by_recording = {
        name: pq.read_table(export / "data" / name, columns=["recording"]).column("recording")[0].as_py()
        for name in before
    }
    again = split_builds.build(config, out)
    assert "(0 written," in "\n".join(again.notes)
    assert _files(export) == before
    frame = next(iter_frames(out, "h2"))
    pick = np.arange(5)
    labels = pa.table(
        {
            "frame": np.zeros(5, dtype=np.uint32),
            "ring": frame.points["ring"][pick],
            "column": frame.points["column"][pick],
            "echo": frame.points["echo"][pick],
            "label": np.full(5, LABEL_DUST, dtype=np.uint8),
        }
    )
    write_manual_labels(out, "h2", labels)
    relabeled = split_builds.build(config, out)
    assert [outcome.name for outcome in relabeled.outcomes if not outcome.cached] == ["h2"]
    after = _files(export)
    assert set(after) == set(before)
    for name, recording in by_recording.items():
        assert (after[name] == before[name]) == (recording != "h2"), name
    h2 = next(name for name, recording in by_recording.items() if recording == "h2")
    row = pq.read_table(export / "data" / h2).to_pylist()[0]
    assert row["frame"] == 0
    assert (np.asarray(row["label"])[pick] == LABEL_DUST).all()


def test_a_changed_split_renames_files_and_rewrites_none(tmp_path: Path) -> None:
    config = split_builds.make_scenes(tmp_path)
    out = tmp_path / "out"
    split_builds.build(config, out)
    export = tmp_path / "export"
    first = write_parquet(out, export)
    assert first.written == first.files
    train = {pq.read_table(path, columns=["recording"]).column(0)[0].as_py() for path in export.glob("data/train-*")}
    moved = min(train)
    config.write_text(split_builds.config_text(f'[splits]\npin = {{ {moved} = "test" }}\n'), encoding="utf-8")
    split_builds.build(config, out)
    second = write_parquet(out, export)
    assert second.written == 0
    tests = {pq.read_table(path, columns=["recording"]).column(0)[0].as_py() for path in export.glob("data/test-*")}
    assert moved in tests
    assert second.point_clouds != first.point_clouds
    assert not list(export.rglob(".*.tmp-*"))


def test_export_command_and_its_errors(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["export", "parquet", str(built), "--out", str(tmp_path / "hf"), "--shard-points", "2500"])
    assert exited.value.code == 0
    assert "files (" in capsys.readouterr().out
    assert sorted(path.name for path in (tmp_path / "hf" / "data").iterdir()) == sorted(
        path.name for path in (built / "exports" / "parquet" / "data").iterdir()
    )
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit) as exited:
        main(["export", "parquet", str(built), "--out", str(foreign)])
    assert exited.value.code == 2
    assert "was not made by dustdata export parquet" in capsys.readouterr().err
    assert sorted(path.name for path in foreign.iterdir()) == ["notes.txt"]
    with pytest.raises(SystemExit) as exited:
        main(["export", "parquet", str(tmp_path / "hf"), "--out", str(tmp_path / "x")])
    assert exited.value.code == 2
    assert "has no split lists" in capsys.readouterr().err


def test_build_without_writers_refuses_configured_exports(tmp_path: Path) -> None:
    config = split_builds.make_scenes(tmp_path, '[exports]\nformats = ["parquet"]\n')
    with pytest.raises(BuildError, match=r"exports\.formats: no writer for 'parquet'"):
        build_dataset(config, tmp_path / "out", jobs=1, opener=build_scene.open_scene)
