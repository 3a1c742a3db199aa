"""The Parquet store: schemas, round trips, streaming, atomicity."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from dustdata.dataset.store import (
    FRAMES_FILE,
    PART_NAME,
    POINT_FIELD_DOCS,
    RecordingWriter,
    iter_frames,
    new_store,
    open_points,
    read_frames,
    schema_documents,
    write_frames,
    write_recording,
)
from dustdata.errors import StoreError
from dustdata.frame import Frame, make_points
from dustdata.steps.prelabel import Cue

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"


def frame(index: int, n_points: int, recording: str = "rec", **extra) -> Frame:
    rng = np.random.default_rng(index)
    points = make_points(
        n_points,
        ring=rng.integers(0, 32, n_points),
        column=rng.integers(0, 1024, n_points),
        x=rng.normal(size=n_points),
        range_mm=rng.integers(1, 100_000, n_points),
        **extra,
    )
    pose = np.eye(4)
    pose[:3, 3] = [index, 2 * index, 0.5]
    return Frame(
        recording, index, 1000 + index, index * 100, index * 100 + 99, points, pose=pose, attrs={"k": str(index)}
    )


def test_schema_documents_match_code() -> None:
    # every document in schemas/ is generated: a hand edit of it, or of its source, fails here
    assert {path.name for path in SCHEMAS.glob("*.json")} == set(schema_documents())
    for name, document in schema_documents().items():
        assert json.loads((SCHEMAS / name).read_text()) == document, (
            f"regenerate with python -m dustdata.dataset.store schemas ({name})"
        )


def test_round_trip_many_row_groups(tmp_path: Path) -> None:
    frames = [frame(i, n) for i, n in enumerate([500, 0, 1200, 3, 800])]
    with new_store(tmp_path / "s") as tmp:
        with RecordingWriter(tmp, "rec", row_group_points=700) as writer:
            for item in frames:
                writer.add(item)
            rows = writer.close()
        write_frames(tmp, rows)
    parquet = pq.ParquetFile(tmp_path / "s" / "points" / "recording=rec" / PART_NAME)
    assert parquet.num_row_groups == 2
    back = list(iter_frames(tmp_path / "s", "rec"))
    assert [f.frame for f in back] == [0, 1, 2, 3, 4]
    for original, loaded in zip(frames, back, strict=True):
        assert loaded.n_points == original.n_points
        assert loaded.frame_id == original.frame_id
        np.testing.assert_array_equal(loaded.pose, original.pose)
        assert loaded.attrs == original.attrs
        for name, values in original.points.items():
            np.testing.assert_array_equal(loaded.points[name], values)
            assert loaded.points[name].dtype == values.dtype


@pytest.mark.parametrize("row_group_size", [1, 7, 500, 1000, 1299])
def test_frames_split_across_row_groups_are_joined(tmp_path: Path, row_group_size: int) -> None:
    # our writer keeps frames whole in a row group; a point file rewritten by another tool may not
    frames = [frame(i, n) for i, n in enumerate([500, 0, 1200, 3, 800])]
    with new_store(tmp_path / "s") as tmp:
        rows = write_recording(tmp, "rec", frames)
        write_frames(tmp, rows)
    part = tmp_path / "s" / "points" / "recording=rec" / PART_NAME
    pq.write_table(pq.read_table(part), part, row_group_size=row_group_size)
    assert pq.ParquetFile(part).num_row_groups > 1
    back = list(iter_frames(tmp_path / "s", "rec"))
    assert [f.n_points for f in back] == [500, 0, 1200, 3, 800]
    for original, loaded in zip(frames, back, strict=True):
        for name, values in original.points.items():
            np.testing.assert_array_equal(loaded.points[name], values)


def test_hive_dataset_and_frames_table(tmp_path: Path) -> None:
    with new_store(tmp_path / "s") as tmp:
        rows = write_recording(tmp, "a", [frame(0, 10, "a"), frame(1, 5, "a")])
        rows += write_recording(tmp, "b", [frame(0, 7, "b")])
        write_frames(tmp, rows)
    table = ds.dataset(tmp_path / "s" / "points", partitioning="hive").to_table()
    assert table.num_rows == 22
    counts = {name: table.column("recording").to_pylist().count(name) for name in ("a", "b")}
    assert counts == {"a": 15, "b": 7}
    assert str(open_points(tmp_path / "s").schema.field("recording").type).startswith("dictionary")
    frames = read_frames(tmp_path / "s").to_pylist()
    assert [(row["recording"], row["frame"], row["n_points"]) for row in frames] == [
        ("a", 0, 10),
        ("a", 1, 5),
        ("b", 0, 7),
    ]
    assert len(frames[0]["pose"]) == 16


def test_optional_prelabel_score_is_written(tmp_path: Path) -> None:
    with new_store(tmp_path / "s") as tmp:
        write_frames(tmp, write_recording(tmp, "rec", [frame(0, 4, prelabel_score=np.linspace(0, 1, 4))]))
    (loaded,) = iter_frames(tmp_path / "s", "rec")
    np.testing.assert_allclose(loaded.points["prelabel_score"], np.linspace(0, 1, 4), rtol=1e-6)


def test_failed_build_leaves_nothing(tmp_path: Path) -> None:
    def broken():
        yield frame(0, 10)
        msg = "source broke"
        raise RuntimeError(msg)

    with pytest.raises(RuntimeError), new_store(tmp_path / "s") as tmp:
        write_frames(tmp, write_recording(tmp, "rec", broken()))
    assert list(tmp_path.iterdir()) == []


def test_wrong_recording_rejected(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="written into recording"), new_store(tmp_path / "s") as tmp:
        write_recording(tmp, "rec", [frame(0, 3, "other")])


def test_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="not a dustdata store"):
        read_frames(tmp_path)


def test_same_frames_same_bytes(tmp_path: Path) -> None:
    outputs = []
    for name in ("x", "y"):
        with new_store(tmp_path / name) as tmp:
            write_frames(tmp, write_recording(tmp, "rec", [frame(i, 100) for i in range(3)]))
        outputs.append(
            [(tmp_path / name / rel).read_bytes() for rel in (FRAMES_FILE, f"points/recording=rec/{PART_NAME}")]
        )
    assert outputs[0] == outputs[1]


def test_frame_rejects_bad_columns() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        Frame("r", 0, 0, 0, 0, {"x": np.zeros(3, np.float32), "y": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="expected float32"):
        Frame("r", 0, 0, 0, 0, {"x": np.zeros(3, np.float64)})


def test_point_columns_are_encoded_as_documented_and_exact(tmp_path: Path) -> None:
    # every value back bit for bit, including NaN payloads and signed zeros of the float columns
    frames = [frame(i, 900) for i in range(3)]
    frames[1].points["x"][:3] = [np.nan, -0.0, np.float32(1e-42)]
    with new_store(tmp_path / "s") as tmp:
        write_frames(tmp, write_recording(tmp, "rec", frames))
    for original, loaded in zip(frames, iter_frames(tmp_path / "s", "rec"), strict=True):
        for name, values in original.points.items():
            assert loaded.points[name].tobytes() == values.tobytes(), name
    metadata = pq.ParquetFile(tmp_path / "s" / "points" / "recording=rec" / PART_NAME).metadata
    documented = {entry["name"]: entry["encoding"] for entry in schema_documents()["points.schema.json"]["fields"][1:]}
    group = metadata.row_group(0)
    for index in range(group.num_columns):
        chunk = group.column(index)
        encoding, codec = documented[chunk.path_in_schema].split(", ")
        assert chunk.compression == "ZSTD"
        assert codec in {"zstd level 1", "zstd level -1"}
        if encoding != "PLAIN":
            assert encoding in chunk.encodings, chunk.path_in_schema
    assert "BYTE_STREAM_SPLIT" in documented["x"]
    assert documented["t_ns"] == "PLAIN, zstd level 1"
    assert documented["x"] == "BYTE_STREAM_SPLIT, zstd level -1"


def test_a_failed_background_write_names_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the row groups are written on a second thread: its error still reaches the caller, as a StoreError
    def full_disk(*_args: object, **_kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full_disk)
    match = r"part-00000\.parquet: cannot write the point file: No space left"
    with pytest.raises(StoreError, match=match), new_store(tmp_path / "s") as tmp:
        write_frames(tmp, write_recording(tmp, "rec", (frame(index, 150) for index in range(3))))
    assert list(tmp_path.iterdir()) == []


def test_the_cue_column_documents_every_cue_code() -> None:
    # the store's column description lists the codes by hand (the store does not import the steps)
    listed = {int(code) for code in re.findall(r"(\d+) [a-z]", POINT_FIELD_DOCS["prelabel_cue"])}
    assert listed == {int(cue) for cue in Cue}
