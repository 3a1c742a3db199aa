"""Ground-truth look-ups: the table over a frame's pixel space and the search give ``np.isin``'s answer.

Frames are random (organized ones, some with the unorganized sentinel ring and
column), truths are random keys of the frame, of its neighbours and outside its
pixel space; every answer is checked against a brute-force ``np.isin`` of the
points' keys. The counts are checked against a brute-force count too, and bad
truth files against their one-line errors.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dustdata.dataset import truth
from dustdata.dataset.labels import FRAME_SHIFT, frame_point_keys, key_pixels, point_keys
from dustdata.dataset.manifest import RecordingSummary, TruthCounts
from dustdata.dataset.truth import OBJECTS_METADATA, TruthLookup, TruthWriter
from dustdata.errors import BuildError
from dustdata.frame import UNKNOWN_INDEX, Frame, make_points

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

SOURCE_FRAME = 7


def random_frame(rng: np.random.Generator, count: int, rings: int, columns: int, sentinel: float = 0.0) -> Frame:
    """``count`` returns of source frame 7 on a ``rings`` x ``columns`` image; a ``sentinel`` share unorganized."""
    ring = rng.integers(0, rings, count)
    column = rng.integers(0, columns, count)
    unknown = rng.random(count) < sentinel
    ring[unknown], column[unknown] = UNKNOWN_INDEX, UNKNOWN_INDEX
    echo = rng.integers(0, 2, count)
    label = rng.choice([0, 1, 255, 7], count)
    points = make_points(count, ring=ring, column=column, echo=echo, label=label)
    return Frame("r", 3, 3, 0, 1, points, attrs={"source_frame": str(SOURCE_FRAME)})


def random_keys(rng: np.random.Generator, frame: Frame, count: int) -> npt.NDArray[np.int64]:
    """Sorted keys: some of the frame's points, the same pixels in the frames before and after, keys just
    past the frame's largest ring, column and echo, and keys anywhere in the key space (the sentinel too)."""
    own = rng.choice(frame_point_keys(frame), size=min(count, frame.n_points)) if frame.n_points else []
    neighbours = [key + (shift << truth.FRAME_SHIFT) for key in own[: count // 4] for shift in (-1, 1)]
    top = [int(frame.points[name].max(initial=0)) % UNKNOWN_INDEX for name in ("ring", "column", "echo")]
    near = [rng.integers(0, largest + 3, count) for largest in top]
    anywhere = [rng.integers(0, UNKNOWN_INDEX + 1, count), rng.integers(0, UNKNOWN_INDEX + 1, count)]
    anywhere[int(rng.integers(0, 2))][: count // 2] = UNKNOWN_INDEX
    outside = [
        point_keys(np.full(count, SOURCE_FRAME), *near),
        point_keys(np.full(count, SOURCE_FRAME), *anywhere, rng.integers(0, 256, count)),
    ]
    parts = [np.asarray(own, dtype=np.int64), np.asarray(neighbours, dtype=np.int64), *outside]
    return np.unique(np.concatenate(parts))


def brute_force(lookup: TruthLookup, frame: Frame) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_] | None]:
    keys = frame_point_keys(frame)
    confounders = lookup.confounder_keys
    return np.isin(keys, lookup.dust_keys), None if confounders is None else np.isin(keys, confounders)


def _refuse(*_args: Any) -> Any:
    raise AssertionError("the other path was taken")


def assert_classified(lookup: TruthLookup, frame: Frame) -> None:
    dust, confounder = lookup.classify(frame)
    expected_dust, expected_confounder = brute_force(lookup, frame)
    assert dust.dtype == bool
    assert dust.shape == (frame.n_points,)
    np.testing.assert_array_equal(dust, expected_dust)
    if expected_confounder is None:
        assert confounder is None
    else:
        assert confounder is not None
        np.testing.assert_array_equal(confounder, expected_confounder)


@pytest.mark.parametrize("seed", range(12))
def test_the_table_matches_isin_on_random_organized_frames(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(seed)
    rings, columns = int(rng.choice([1, 16, 128])), int(rng.choice([1, 300, 1024]))
    frame = random_frame(rng, int(rng.integers(1, 5000)), rings, columns)
    lookup = TruthLookup(random_keys(rng, frame, 400), random_keys(rng, frame, int(rng.integers(0, 50))))
    assert lookup.classify(frame)[0].any()  # the frame holds truth keys: not the empty shortcut
    monkeypatch.setattr(truth, "_searched", _refuse)  # an organized frame is looked up in the table
    assert_classified(lookup, frame)
    assert_classified(TruthLookup(lookup.dust_keys), frame)  # truth without objects


@pytest.mark.parametrize("seed", range(6))
def test_frames_with_the_sentinel_are_searched_and_match_isin(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(100 + seed)
    frame = random_frame(rng, 3000, 32, 512, sentinel=float(rng.choice([0.01, 0.5, 1.0])))
    sentinel_keys = frame_point_keys(frame)[frame.points["ring"] == UNKNOWN_INDEX][:50]
    lookup = TruthLookup(np.union1d(random_keys(rng, frame, 300), sentinel_keys), random_keys(rng, frame, 30))
    assert lookup.classify(frame)[0][frame.points["ring"] == UNKNOWN_INDEX].any()
    monkeypatch.setattr(truth._FrameKeys, "_tabled", _refuse)  # too large a pixel space: searched
    assert_classified(lookup, frame)


@pytest.mark.parametrize("seed", range(6))
def test_the_table_and_the_search_agree(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(200 + seed)
    frame = random_frame(rng, 4000, 64, 1024)
    lookup = TruthLookup(random_keys(rng, frame, 1000), random_keys(rng, frame, 100))
    tabled = lookup.classify(frame)
    monkeypatch.setattr(truth, "TABLE_CELLS_MAX", 0)
    searched = lookup.classify(frame)
    for fast, slow in zip(tabled, searched, strict=True):
        assert fast is not None
        assert slow is not None
        np.testing.assert_array_equal(fast, slow)


def test_empty_frames_and_empty_truth() -> None:
    rng = np.random.default_rng(300)
    frame = random_frame(rng, 500, 32, 512)
    empty_frame = random_frame(rng, 0, 32, 512)
    nothing = np.zeros(0, dtype=np.int64)
    for lookup in (
        TruthLookup(nothing),
        TruthLookup(nothing, nothing),
        TruthLookup(random_keys(rng, frame, 50), nothing),
        TruthLookup(nothing, random_keys(rng, frame, 50)),
    ):
        assert_classified(lookup, frame)
        assert_classified(lookup, empty_frame)


def test_keys_outside_the_frames_pixel_space_match_no_point() -> None:
    """Keys one past the frame's largest ring, column and echo, and the frame's pixels in other frames."""
    rng = np.random.default_rng(400)
    frame = random_frame(rng, 2000, 32, 512)
    points = frame.points
    top = [int(points[name].max()) for name in ("ring", "column", "echo")]
    keys = frame_point_keys(frame)
    beyond = np.concatenate(
        [
            point_keys(
                np.full(3, SOURCE_FRAME),
                np.array([top[0] + 1, 0, 0]),
                np.array([0, top[1] + 1, 0]),
                np.array([0, 0, top[2] + 1]),
            ),
            keys + (1 << truth.FRAME_SHIFT),
            keys - (1 << truth.FRAME_SHIFT),
        ]
    )
    lookup = TruthLookup(np.unique(beyond), np.unique(beyond))
    dust, confounder = lookup.classify(frame)
    assert not dust.any()
    assert confounder is not None
    assert not confounder.any()


def test_load_reads_one_recordings_dust_and_confounders(tmp_path: Path) -> None:
    rng = np.random.default_rng(500)
    path = tmp_path / "truth.parquet"
    rows = {}
    with TruthWriter(path, "a", [("wall", False), ("person", True)]) as writer:
        for frame in range(3):
            ring, column, echo = rng.integers(0, 32, 900), rng.integers(0, 512, 900), rng.integers(0, 2, 900)
            label, target = rng.integers(0, 2, 900), rng.integers(0, 3, 900)
            writer.add(frame, ring, column, echo, label, target)
            rows[frame] = (ring, column, echo, label, target)
    keys = {frame: point_keys(np.full(900, frame), *values[:3]) for frame, values in rows.items()}
    dust = np.unique(np.concatenate([keys[frame][values[3] == 1] for frame, values in rows.items()]))
    people = np.unique(np.concatenate([keys[frame][values[4] == 2] for frame, values in rows.items()]))
    lookup = TruthLookup.load(path, "a")
    np.testing.assert_array_equal(np.unique(lookup.dust_keys), dust)
    assert lookup.confounder_keys is not None
    np.testing.assert_array_equal(np.unique(lookup.confounder_keys), people)
    assert TruthLookup.load(path, "b").dust_keys.size == 0  # another recording's rows are not read


def test_a_truth_file_without_key_columns_or_with_a_bad_object_list_is_named(tmp_path: Path) -> None:
    lacking = tmp_path / "lacking.parquet"
    pq.write_table(pa.table({"frame": [0], "label": [1]}), lacking)
    with pytest.raises(BuildError, match=r"lacking\.parquet: ground truth lacks columns \['ring', 'column', 'echo'\]$"):
        TruthLookup.load(lacking, "a")
    columns = {name: [0] for name in ("frame", "ring", "column", "echo", "label", "object")}
    for objects, name in ((b"[{}]", "keyless"), (b"{", "broken"), (json.dumps([1]).encode(), "numbers")):
        path = tmp_path / f"{name}.parquet"
        pq.write_table(pa.table(columns).replace_schema_metadata({OBJECTS_METADATA: objects}), path)
        with pytest.raises(BuildError, match=rf"{name}\.parquet: ground truth has a malformed object list: ") as error:
            TruthLookup.load(path, "a")
        assert "\n" not in str(error.value)
    garbage = tmp_path / "garbage.parquet"
    garbage.write_bytes(b"not parquet")
    with pytest.raises(BuildError, match=r"garbage\.parquet: cannot read ground truth: "):
        TruthLookup.load(garbage, "a")


@pytest.mark.parametrize("seed", range(4))
def test_counts_match_a_brute_force_count(seed: int) -> None:
    rng = np.random.default_rng(600 + seed)
    summary = RecordingSummary("r", "s", "static", "", "", [])
    counts, expected = TruthCounts(), np.zeros(6, dtype=np.int64)
    label_counts, echoes, manual, total = np.zeros(256, dtype=np.int64), [0, 0], 0, 0
    for count in (0, *rng.integers(1, 3000, 5)):
        frame = random_frame(rng, int(count), 32, 512)
        echo = rng.integers(0, 3, frame.n_points).astype(np.uint8)  # an echo past the second counts as second
        source = rng.integers(0, 4, frame.n_points).astype(np.uint8)
        frame = frame.with_points(echo=echo, label_source=source)
        summary.add(frame)
        label = frame.points["label"]
        label_counts += np.bincount(label, minlength=256)
        echoes = [echoes[0] + int(np.sum(echo == 0)), echoes[1] + int(np.sum(echo != 0))]
        manual += int(np.sum(source == 2))
        total += frame.n_points
        predicted, actual, confounder = label == 1, rng.random(frame.n_points) < 0.3, rng.random(frame.n_points) < 0.1
        counts.add(predicted, actual, confounder)
        pairs = [predicted & actual, predicted & ~actual, ~predicted & actual, ~predicted & ~actual]
        expected += [
            *(int(np.sum(pair)) for pair in pairs),
            int(np.sum(confounder)),
            int(np.sum(confounder & predicted)),
        ]
    assert (summary.points, summary.frames, summary.manual, summary.echoes) == (total, 6, manual, echoes)
    assert (summary.dust, summary.nondust, summary.unlabeled) == (label_counts[1], label_counts[0], label_counts[255])
    found = (counts.true_positive, counts.false_positive, counts.false_negative, counts.true_negative)
    assert (*found, counts.confounder_points, counts.confounder_as_dust) == tuple(expected)


LAYOUTS = {
    "mixed": [["a"] * 500, ["a", "b"] * 250, ["b"] * 500],
    "nulls": [["a"] * 500, ["a", None] * 250, ["b"] * 500],
}


@pytest.mark.parametrize("statistics", [True, False])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_load_picks_one_recording_out_of_several(tmp_path: Path, statistics: bool, layout: str) -> None:
    """Row groups of one recording, of two, with a null name: each recording gets its own rows only."""
    rng = np.random.default_rng(700)
    names = LAYOUTS[layout]
    columns: dict[str, Any] = {"recording": [name for group in names for name in group]}
    count = len(columns["recording"])
    for name, high in (("frame", 4), ("ring", 32), ("column", 512), ("echo", 2), ("label", 2), ("object", 3)):
        columns[name] = rng.integers(0, high, count)
    table = pa.table(columns).replace_schema_metadata(
        {OBJECTS_METADATA: json.dumps([{"name": "cart", "confounder": True}] * 2).encode()}
    )
    path = tmp_path / "several.parquet"
    pq.write_table(table, path, row_group_size=500, write_statistics=statistics)
    keys = point_keys(columns["frame"], columns["ring"], columns["column"], columns["echo"])
    for recording in ("a", "b", "c"):
        mine = np.array([name == recording for name in columns["recording"]])
        lookup = TruthLookup.load(path, recording)
        np.testing.assert_array_equal(lookup.dust_keys, np.sort(keys[mine & (columns["label"] == 1)]))
        assert lookup.confounder_keys is not None
        np.testing.assert_array_equal(lookup.confounder_keys, np.sort(keys[mine & (columns["object"] > 0)]))


def test_dust_and_confounder_alone_are_classifys_halves() -> None:
    rng = np.random.default_rng(800)
    frame = random_frame(rng, 3000, 32, 512)
    lookup = TruthLookup(random_keys(rng, frame, 300), random_keys(rng, frame, 30))
    dust, confounder = lookup.classify(frame)
    assert confounder is not None
    np.testing.assert_array_equal(lookup.dust(frame), dust)
    np.testing.assert_array_equal(lookup.confounder(frame), confounder)
    assert TruthLookup(lookup.dust_keys).confounder(frame) is None


def test_key_pixels_undo_point_keys_below_the_frame_bits() -> None:
    rng = np.random.default_rng(5)
    ring, column, echo = rng.integers(0, 1 << 16, 500), rng.integers(0, 1 << 16, 500), rng.integers(0, 256, 500)
    keys = point_keys(np.full(500, 7), ring, column, echo) - (7 << FRAME_SHIFT)
    back = key_pixels(keys)
    assert all(np.array_equal(got, want) for got, want in zip(back, (ring, column, echo), strict=True))


@pytest.mark.parametrize("statistics", [True, False])
def test_load_skips_row_groups_without_dust_or_confounders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, statistics: bool
) -> None:
    """Reference frames first (no dust, no confounder), then dusty ones: the same keys, the clean groups unread."""
    rng = np.random.default_rng(900)
    count = 3000
    label = rng.integers(0, 2, count)
    target = rng.integers(1, 4, count)  # object 3 is the confounder
    label[:1000], target[:1000] = 0, rng.integers(1, 3, 1000)  # the first two row groups: clean, no confounder
    columns = {
        "frame": np.repeat(np.arange(6), 500),
        "ring": rng.integers(0, 32, count),
        "column": rng.integers(0, 512, count),
        "echo": rng.integers(0, 2, count),
        "label": label,
        "object": target.astype(np.uint16),
    }
    objects = [{"name": "wall", "confounder": False}, {"name": "pole", "confounder": False}]
    table = pa.table(columns).replace_schema_metadata(
        {OBJECTS_METADATA: json.dumps([*objects, {"name": "cart", "confounder": True}]).encode()}
    )
    path = tmp_path / "clean_first.parquet"
    pq.write_table(table, path, row_group_size=500, write_statistics=statistics)
    read: list[list[int]] = []
    iter_batches = pq.ParquetFile.iter_batches

    def counted(self: pq.ParquetFile, *args: Any, **kwargs: Any) -> Any:
        read.append(list(kwargs["row_groups"]))
        return iter_batches(self, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "iter_batches", counted)
    lookup = TruthLookup.load(path, "a")
    keys = point_keys(columns["frame"], columns["ring"], columns["column"], columns["echo"])
    np.testing.assert_array_equal(lookup.dust_keys, np.sort(keys[label == 1]))
    assert lookup.confounder_keys is not None
    np.testing.assert_array_equal(lookup.confounder_keys, np.sort(keys[target == 3]))
    assert read == [[2, 3, 4, 5] if statistics else [0, 1, 2, 3, 4, 5]]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32, np.int16, np.float64])
@pytest.mark.parametrize(
    "wanted",  # looked up in a table (three runs and more), compared (one or two runs), none
    [[3, 17, 249, 300, -1], [7], [11, 8, 9, 10, 9], [5, 6, 20, 21, 22, 256], [249, 250, 251], [-1], []],
)
def test_objects_table_is_isin(dtype: type, wanted: list[int]) -> None:
    """The confounder objects looked up answer as ``np.isin``, out-of-range wanted ids included."""
    values = np.random.default_rng(901).integers(0, 250, 5000).astype(dtype)
    np.testing.assert_array_equal(truth._on_objects(values, wanted), np.isin(values, wanted))
