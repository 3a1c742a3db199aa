"""SemanticKITTI layout export read back as semantic-kitti-api reads it, and against the store.

The api's rules: a scan is ``np.fromfile(path, np.float32).reshape(-1, 4)`` (x, y,
z, remission); a label file is ``np.fromfile(path, np.uint32)`` with the class in
the low 16 bits and one entry per scan point; the class map YAML has ``labels``,
``color_map`` (bgr), ``content``, ``learning_map``, ``learning_map_inv``,
``learning_ignore`` and ``split`` (train/valid/test sequence numbers).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from export_fixtures import HAND_SPLITS, hand_frames, make_hand_build, write_split_lists
from test_build import build, make_dataset, tree_bytes

from dustdata.cli import main
from dustdata.dataset.store import iter_frames
from dustdata.errors import OutputError, StoreError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED
from dustdata.views.kitti import write_kitti

#: What our labels must read back as: SemanticKITTI class ids.
CLASS_IDS = {LABEL_UNLABELED: 0, LABEL_NONDUST: 1, LABEL_DUST: 2}


def read_sequences(out: Path) -> list[dict[str, str]]:
    lines = (out / "sequences.tsv").read_text(encoding="utf-8").splitlines()
    header = lines[0].split("\t")
    assert header == ["sequence", "recording", "subset", "split", "scans", "first_frame", "first_source_frame"]
    return [dict(zip(header, line.split("\t"), strict=True)) for line in lines[1:]]


def check_scans_equal_the_store(out: Path, frames: dict[str, list], sequences: list[dict[str, str]]) -> None:
    """Every scan and label file read the api's way gives its frame's points and labels exactly."""
    covered = {name: [] for name in frames}
    for row in sequences:
        folder = out / "sequences" / row["sequence"]
        scans = sorted((folder / "velodyne").glob("*.bin"))
        assert [path.stem for path in scans] == [f"{index:06d}" for index in range(int(row["scans"]))]
        assert sorted(path.stem for path in (folder / "labels").glob("*.label")) == [path.stem for path in scans]
        for index, path in enumerate(scans):
            frame = frames[row["recording"]][int(row["first_frame"]) + index]
            covered[row["recording"]].append(frame.frame)
            cloud = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
            expected = np.column_stack([frame.points[axis] for axis in ("x", "y", "z", "intensity")])
            assert np.array_equal(cloud, expected)
            label = np.fromfile(folder / "labels" / f"{path.stem}.label", dtype=np.uint32)
            assert len(label) == len(cloud)
            assert (label >> 16 == 0).all()
            mapped = np.vectorize(CLASS_IDS.__getitem__, otypes=[np.uint32])(frame.points["label"])
            assert np.array_equal(label & 0xFFFF, mapped)
        poses = np.loadtxt(folder / "poses.txt", ndmin=2)
        assert poses.shape == (int(row["scans"]), 12)
        first = frames[row["recording"]][int(row["first_frame"])].pose
        for index, pose in enumerate(poses):
            frame = frames[row["recording"]][int(row["first_frame"]) + index]
            relative = np.linalg.inv(first) @ frame.pose
            assert np.allclose(pose.reshape(3, 4), relative[:3], atol=1e-9)
        times = np.loadtxt(folder / "times.txt", ndmin=1)
        starts = [frames[row["recording"]][int(row["first_frame"]) + i].t_start_ns for i in range(int(row["scans"]))]
        assert np.allclose(times, (np.array(starts) - starts[0]) / 1e9, atol=1e-12)
        calib = dict(line.split(": ") for line in (folder / "calib.txt").read_text(encoding="utf-8").splitlines())
        assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
        assert np.array_equal(np.array(calib["Tr"].split(), dtype=float).reshape(3, 4), np.eye(4)[:3])
    for seen in covered.values():
        assert len(seen) == len(set(seen))  # no frame twice


def check_class_map(out: Path, sequences: list[dict[str, str]], points: dict[int, int]) -> dict:
    document = yaml.safe_load((out / "classes.yaml").read_text(encoding="utf-8"))
    assert document["labels"] == {0: "unlabeled", 1: "nondust", 2: "dust"}
    assert set(document["color_map"]) == set(document["labels"])
    assert all(len(bgr) == 3 and all(0 <= value <= 255 for value in bgr) for bgr in document["color_map"].values())
    assert set(document["learning_map"]) == set(document["labels"])
    assert {document["learning_map_inv"][value]: value for value in document["learning_map_inv"]} == {
        value: key for key, value in document["learning_map"].items()
    }
    assert document["learning_ignore"] == {0: True, 1: False, 2: False}
    total = sum(points.values())
    for key, share in document["content"].items():
        assert share == pytest.approx(points.get(key, 0) / total, abs=1e-9)
    by_split = {"train": "train", "val": "valid", "test": "test"}
    for ours, theirs in by_split.items():
        assert document["split"][theirs] == [int(row["sequence"]) for row in sequences if row["split"] == ours]
    return document


def store_class_points(frames: dict[str, list]) -> dict[int, int]:
    counts = dict.fromkeys(CLASS_IDS.values(), 0)
    for recording_frames in frames.values():
        for frame in recording_frames:
            for label, class_id in CLASS_IDS.items():
                counts[class_id] += int(np.count_nonzero(frame.points["label"] == label))
    return counts


def test_without_split_lists_a_sequence_is_a_recording(tmp_path: Path) -> None:
    frames = hand_frames()
    build_dir = make_hand_build(tmp_path / "build", frames)
    out = tmp_path / "kitti"
    summary = write_kitti(build_dir, out)
    sequences = read_sequences(out)
    assert [(row["sequence"], row["recording"], row["subset"], row["split"]) for row in sequences] == [
        ("00", "alpha", "inside", ""),
        ("01", "gamma", "inside", ""),
        ("02", "beta", "outside", ""),
    ]
    assert [row["first_source_frame"] for row in sequences] == ["0", "0", "10"]
    check_scans_equal_the_store(out, frames, sequences)
    points = store_class_points(frames)
    check_class_map(out, sequences, points)
    assert summary.points == sum(points.values()) == sum(summary.class_points.values())
    assert (out / "sequences" / "00" / "velodyne" / "000003.bin").stat().st_size == 0  # an empty frame, kept


def test_split_lists_cut_recordings_into_sequences_per_split(tmp_path: Path) -> None:
    frames = hand_frames()
    build_dir = make_hand_build(tmp_path / "build", frames)
    write_split_lists(build_dir, HAND_SPLITS)
    out = tmp_path / "kitti"
    write_kitti(build_dir, out)
    sequences = read_sequences(out)
    assert [(row["recording"], row["split"], row["scans"], row["first_source_frame"]) for row in sequences] == [
        ("alpha", "train", "5", "0"),
        ("gamma", "test", "3", "0"),
        ("beta", "train", "2", "10"),
        ("beta", "val", "1", "12"),
        ("beta", "", "1", "13"),  # in no list, like a guard gap: its own sequence, no split
        ("beta", "test", "2", "14"),
    ]
    check_scans_equal_the_store(out, frames, sequences)
    document = check_class_map(out, sequences, store_class_points(frames))
    assert document["split"] == {"train": [0, 2], "valid": [3], "test": [1, 5]}


def test_export_is_deterministic_and_refuses_what_is_not_its_own(tmp_path: Path) -> None:
    build_dir = make_hand_build(tmp_path / "build")
    out = tmp_path / "kitti"
    write_kitti(build_dir, out)
    first = tree_bytes(out)
    write_kitti(build_dir, out)
    assert tree_bytes(out) == first
    s3dis = tmp_path / "s3dis"
    from dustdata.views.s3dis import write_s3dis

    write_s3dis(build_dir, s3dis)
    with pytest.raises(OutputError, match="export s3dis"):
        write_kitti(build_dir, s3dis)
    with pytest.raises(StoreError, match="no such build folder"):
        write_kitti(tmp_path / "missing", out)
    assert tree_bytes(out) == first


def test_cli_exports_a_real_build(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    built = tmp_path / "built"
    assert build(make_dataset(tmp_path), built, jobs=1).ok  # type: ignore[attr-defined]
    out = tmp_path / "kitti"
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "kitti", str(built), "--out", str(out)])
    assert exit_info.value.code == 0
    assert "3 sequences, 22 scans" in capsys.readouterr().out
    frames = {name: list(iter_frames(built, name)) for name in ("s1", "s2", "m1")}
    sequences = read_sequences(out)
    assert [row["recording"] for row in sequences] == ["s1", "s2", "m1"]  # subsets in config order
    assert sequences[0]["first_source_frame"] == "4"  # s1 is sliced "4:"
    check_scans_equal_the_store(out, frames, sequences)
    check_class_map(out, sequences, store_class_points(frames))
