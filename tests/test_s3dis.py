"""S3DIS export read back the way the S3DIS loaders read it, and against the store.

The loader rules (yanx27's PointNet++ preprocessing and data loader, Pointcept's
preprocessing) are applied by the reader below, written from their documented
behaviour: the class of an annotation file is its name up to the first ``_``
(classes missing from ``meta/class_names.txt`` become clutter), files are read with
``numpy.loadtxt`` and must have six columns, ``meta/anno_paths.txt`` lines are
``Area_k/<room>/Annotations``, test rooms are those whose name contains
``Area_<test_area>``, and Pointcept reads ``Area_1`` .. ``Area_6`` through their
``Area_<i>_alignmentAngle.txt`` (``numpy.loadtxt(dtype=str)``, integer angles).
"""

from __future__ import annotations

import fcntl
import io
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from export_fixtures import HAND_SPLITS, MEMBERS, SUBSETS, hand_frames, make_hand_build, write_split_lists
from test_build import build, make_dataset, tree_bytes

from dustdata.cli import main
from dustdata.dataset.store import iter_frames
from dustdata.errors import InvalidNameError, OutputError, StoreError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED
from dustdata.views.build_input import open_build
from dustdata.views.s3dis import intensity_scale, write_s3dis
from dustdata.views.text import xyz_gray_lines

CLASS_LABELS = {"nondust": LABEL_NONDUST, "dust": LABEL_DUST}


def read_like_the_loaders(root: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per yanx27 output name (``Area_k_<room>``): each class's rows (x y z r g b), by the loaders' rules."""
    class_names = (root / "meta" / "class_names.txt").read_text(encoding="utf-8").split()
    rooms: dict[str, dict[str, np.ndarray]] = {}
    for line in (root / "meta" / "anno_paths.txt").read_text(encoding="utf-8").splitlines():
        area, room, leaf = line.split("/")
        assert leaf == "Annotations"
        annotations = root / line
        assert annotations.is_dir(), line
        classes: dict[str, np.ndarray] = {}
        for path in sorted(annotations.glob("*.txt")):
            name = path.name.split("_")[0]
            assert name in class_names, f"{path.name} would become clutter"
            rows = np.loadtxt(path)
            assert rows.ndim == 2, f"{path}: a lone line loads as a 1-D array"
            assert rows.shape[1] == 6, f"{path}: {rows.shape[1]} columns"
            classes[name] = rows
        key = f"{area}_{room}"
        assert key not in rooms
        rooms[key] = classes
    return rooms


def pointcept_rooms(root: Path) -> list[str]:
    """The rooms Pointcept's preprocessing would parse: Area_1 .. Area_6 through their alignment files."""
    rooms = []
    for index in range(1, 7):
        path = root / f"Area_{index}" / f"Area_{index}_alignmentAngle.txt"
        assert path.is_file(), f"Pointcept stops at a missing {path.name}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty area: "input contained no data"
            info = np.loadtxt(path, dtype=str)
        if info.size == 0:
            continue
        assert info.ndim == 2, f"{path}: one room gives a 1-D array, which Pointcept reads as characters"
        for room, angle in info:
            assert int(angle) == 0
            assert (root / f"Area_{index}" / room / "Annotations").is_dir()
            rooms.append(f"Area_{index}/{room}")
    return rooms


def expected_gray(intensity: np.ndarray, high: float) -> np.ndarray:
    clipped = np.clip(np.where(intensity > 0, intensity, 0.0).astype(np.float64), 0.0, high)
    return np.rint(clipped * 255.0 / high)


@pytest.fixture(scope="module")
def hand_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_hand_build(tmp_path_factory.mktemp("hand") / "build")


def test_subset_areas_read_back_with_the_loaders_rules_equal_the_store(hand_build: Path, tmp_path: Path) -> None:
    out = tmp_path / "s3dis"
    summary = write_s3dis(hand_build, out)
    rooms = read_like_the_loaders(out)
    high = json.loads((out / "meta" / "intensity_scale.json").read_text(encoding="utf-8"))["high"]
    expected_rooms = {}
    unlabeled = lone = 0
    for recording, frames in hand_frames().items():
        area = SUBSETS.index(MEMBERS[recording]) + 1
        for frame in frames:
            label = frame.points["label"]
            unlabeled += int(np.count_nonzero(label == LABEL_UNLABELED))
            classes = {}
            for name, value in CLASS_LABELS.items():
                chosen = label == value
                if np.count_nonzero(chosen) == 1:
                    lone += 1
                elif chosen.any():
                    classes[name] = chosen
            if classes:
                expected_rooms[f"Area_{area}_{recording}_{frame.frame:05d}"] = (frame, classes)
    assert sorted(rooms) == sorted(expected_rooms)
    for key, (frame, classes) in expected_rooms.items():
        assert sorted(rooms[key]) == sorted(classes)
        for name, chosen in classes.items():
            rows = rooms[key][name]
            assert len(rows) == np.count_nonzero(chosen)
            xyz = np.column_stack([frame.points[axis][chosen] for axis in "xyz"]).astype(np.float64)
            assert np.abs(rows[:, :3] - xyz).max() <= 0.0005 + 1e-6  # millimetres, in store order
            gray = expected_gray(frame.points["intensity"][chosen], high)
            assert (rows[:, 3:] == gray[:, np.newaxis]).all()  # r = g = b
        # the room file holds the same lines as its class files, nondust first
        room = key.split("_", 2)[2]
        whole = np.loadtxt(out / key[: key.index("_", 5)] / room / f"{room}.txt")
        assert np.array_equal(
            whole, np.concatenate([rooms[key][name] for name in ("nondust", "dust") if name in classes])
        )
    assert summary.unlabeled == unlabeled > 0
    assert summary.lone == lone == 1
    assert summary.skipped_frames == 2  # alpha 2: every point unlabeled; alpha 3: no point at all
    assert summary.points == sum(len(rows) for room in rooms.values() for rows in room.values())
    assert sorted(pointcept_rooms(out)) == sorted(line.rsplit("/", 1)[0] for line in _anno_paths(out))
    assert (out / "meta" / "class_names.txt").read_text(encoding="utf-8") == "nondust\ndust\n"
    assert (out / "Area_3" / "Area_3_alignmentAngle.txt").read_text(encoding="utf-8") == ""  # subset without recordings
    assert (out / "meta" / "areas.tsv").read_text(
        encoding="utf-8"
    ) == "area\tsubset\nArea_1\tinside\nArea_2\toutside\nArea_3\tnothing\n"


def _anno_paths(out: Path) -> list[str]:
    return (out / "meta" / "anno_paths.txt").read_text(encoding="utf-8").splitlines()


def test_rooms_table_names_every_room_and_its_source_frame(hand_build: Path, tmp_path: Path) -> None:
    out = tmp_path / "s3dis"
    write_s3dis(hand_build, out)
    lines = (out / "meta" / "rooms.tsv").read_text(encoding="utf-8").splitlines()
    assert lines[0] == "area\troom\tsubset\trecording\tframe\tsource_frame\tpoints\tdust"
    rows = [line.split("\t") for line in lines[1:]]
    assert [f"{row[0]}/{row[1]}/Annotations" for row in rows] == _anno_paths(out)
    beta = [row for row in rows if row[3] == "beta"]
    assert [(row[4], row[5]) for row in beta] == [(str(index), str(10 + index)) for index in range(6)]
    for row in rows:
        dust = out / row[0] / row[1] / "Annotations" / "dust_1.txt"
        assert int(row[7]) == (len(np.loadtxt(dust)) if dust.exists() else 0)


def test_split_areas_hold_exactly_the_split_lists(hand_build: Path, tmp_path: Path) -> None:
    build_dir = tmp_path / "build"
    make_hand_build(build_dir)
    write_split_lists(build_dir, HAND_SPLITS)
    out = tmp_path / "s3dis"
    summary = write_s3dis(build_dir, out, areas="split")
    rooms = read_like_the_loaders(out)
    source = {
        name: {int(f.attrs.get("source_frame", f.frame)): f.frame for f in frames}
        for name, frames in hand_frames().items()
    }

    def rooms_of(split: str) -> set[str]:
        names = set()
        for subset, by_split in HAND_SPLITS.items():
            for entry in by_split.get(split, []):
                recording, frame = entry.split("/")
                names.add(f"{subset}_{recording}_{source[recording][int(frame)]:05d}")
        return names

    kept = {room.split("_", 2)[2] for room in rooms}  # alpha 2 and 3 have nothing to write
    for area, split in ((1, "train"), (2, "val"), (3, "test")):
        in_area = {key.split("_", 2)[2] for key in rooms if key.startswith(f"Area_{area}_")}
        assert in_area == rooms_of(split) & kept
    # yanx27 with test_area=3: test rooms are those whose name contains Area_3, training is the rest
    test = {key for key in rooms if "Area_3" in key}
    assert {key.split("_", 2)[2] for key in test} == rooms_of("test") & kept
    assert not any(key.endswith("beta_00003") for key in rooms)
    assert (out / "meta" / "areas.tsv").read_text(
        encoding="utf-8"
    ) == "area\tsplit\nArea_1\ttrain\nArea_2\tval\nArea_3\ttest\n"
    assert "Area_2 hold one room" in summary.describe()  # Pointcept needs two per area


def test_split_areas_without_split_lists_is_one_line(hand_build: Path, tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=r"no split lists \(splits/\); run dustdata split .* first"):
        write_s3dis(hand_build, tmp_path / "s3dis", areas="split")
    assert not (tmp_path / "s3dis").exists()


@pytest.mark.parametrize(
    ("lists", "message"),
    [
        (
            {"inside": {"train": ["alpha/0", "nobody/1"]}},
            r"inside/train.txt: line 2: nobody/1: recording 'nobody' is not in",
        ),
        ({"inside": {"val": ["beta/10"]}}, r"inside/val.txt: line 1: beta/10: recording 'beta' is in subset 'outside'"),
        ({"outside": {"test": ["beta/9"]}}, r"outside/test.txt: line 1: beta/9: the build holds no source frame 9"),
        ({"inside": {"train": ["alpha/0"], "test": ["alpha/0"]}}, r"inside/test.txt: line 1: alpha/0: .* listed twice"),
    ],
)
def test_split_lists_that_contradict_the_build_are_one_line(tmp_path: Path, lists: dict, message: str) -> None:
    build_dir = make_hand_build(tmp_path / "build")
    write_split_lists(build_dir, lists)
    with pytest.raises(StoreError, match=message):
        write_s3dis(build_dir, tmp_path / "s3dis", areas="split")


def test_export_is_deterministic_and_replaces_only_its_own_output(hand_build: Path, tmp_path: Path) -> None:
    out = tmp_path / "s3dis"
    write_s3dis(hand_build, out)
    first = tree_bytes(out)
    write_s3dis(hand_build, out)
    assert tree_bytes(out) == first
    other = tmp_path / "other"
    write_s3dis(hand_build, other)
    assert tree_bytes(other) == first
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(OutputError, match=r"notes\.txt"):
        write_s3dis(hand_build, out)
    assert (out / "notes.txt").read_text(encoding="utf-8") == "mine"
    with pytest.raises(OutputError):
        write_s3dis(hand_build, hand_build)  # the build itself is not an export


def test_unknown_and_empty_builds_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no such build folder"):
        write_s3dis(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreError, match=r"not a dustdata build \(no manifest.json\)"):
        write_s3dis(tmp_path / "plain", tmp_path / "out")
    empty = make_hand_build(tmp_path / "empty", {})
    with pytest.raises(StoreError, match="holds no point clouds; nothing to export"):
        write_s3dis(empty, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_intensity_scale_is_the_builds_quantile_to_a_log_bin(hand_build: Path) -> None:
    intensities = np.concatenate([f.points["intensity"] for frames in hand_frames().values() for f in frames])
    with open_build(hand_build) as built:
        scale = intensity_scale(built)
    share_below = np.count_nonzero(intensities < scale.high) / len(intensities)
    share_below_bin = np.count_nonzero(intensities < scale.high / (1 + 2**-7)) / len(intensities)
    assert share_below >= scale.quantile > share_below_bin


def test_lines_equal_savetxt_with_the_same_format() -> None:
    rng = np.random.default_rng(7)
    xyz = rng.normal(0.0, 30.0, (5000, 3)).astype(np.float32)
    xyz[:6] = [
        [0.0005, -0.0005, 0.0015],
        [0.0025, -0.0025, 1e5],
        [0, -0.0, 123.4565],
        [0.1, 0.2, 0.3],
        [-1, 1, 9.9995],
        [0, 0, 0],
    ]
    gray = rng.integers(0, 256, 5000).astype(np.uint8)
    ours = xyz_gray_lines(xyz[:, 0], xyz[:, 1], xyz[:, 2], gray, 3)
    buffer = io.BytesIO()
    np.savetxt(buffer, np.column_stack([xyz.astype(np.float64), gray, gray, gray]), fmt="%.3f %.3f %.3f %d %d %d")
    # printf rounds the same exact values half to even; it alone writes "-0.000"
    reference = b"\n".join(line.replace(b"-0.000", b"0.000") for line in buffer.getvalue().split(b"\n"))
    assert ours == reference
    assert b"-0.000" not in ours
    assert xyz_gray_lines(*(np.zeros(0, np.float32),) * 3, np.zeros(0, np.uint8), 3) == b""


def test_cli_exports_a_real_build_and_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    built = tmp_path / "built"
    assert build(make_dataset(tmp_path), built, jobs=1).ok  # type: ignore[attr-defined]
    out = tmp_path / "s3dis"
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "s3dis", str(built), "--out", str(out)])
    assert exit_info.value.code == 0
    assert "S3DIS by subset: Area_1 = interior, Area_2 = yard" in capsys.readouterr().out
    rooms = read_like_the_loaders(out)
    total = 0
    for recording in ("s1", "s2", "m1"):
        for frame in iter_frames(built, recording):
            label = frame.points["label"]
            area = 2 if recording == "m1" else 1
            room = rooms[f"Area_{area}_{recording}_{frame.frame:05d}"]
            for name, value in CLASS_LABELS.items():
                assert len(room.get(name, ())) == np.count_nonzero(label == value)
            total += frame.n_points
    assert sum(len(rows) for room in rooms.values() for rows in room.values()) == total
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "s3dis", str(tmp_path / "nowhere"), "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err.count("\n") == 1
    assert err.startswith("dustdata: error: ")
    assert "no such build folder" in err


def test_a_room_name_the_loaders_would_misread_is_refused(tmp_path: Path) -> None:
    frames = {"xArea_2": [frame.with_meta(recording="xArea_2") for frame in hand_frames()["alpha"]]}
    build_dir = tmp_path / "build"
    make_hand_build(build_dir, frames, members={"xArea_2": "inside"})
    with pytest.raises(InvalidNameError, match=r"room 'xArea_2_00000': the recording name contains 'Area_'"):
        write_s3dis(build_dir, tmp_path / "s3dis")


def test_a_build_being_written_is_not_exported(hand_build: Path, tmp_path: Path) -> None:
    lock = hand_build / ".lock"
    lock.touch()
    try:
        with lock.open("rb") as handle:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
            with pytest.raises(StoreError, match="a build is writing here"):
                write_s3dis(hand_build, tmp_path / "s3dis")
    finally:
        lock.unlink()
    assert not (tmp_path / "s3dis").exists()
