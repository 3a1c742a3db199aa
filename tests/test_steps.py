from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from dustdata.dataset.config import CropBox
from dustdata.frame import UNKNOWN_INDEX, Frame, make_points
from dustdata.steps.distance import filter_distance
from dustdata.steps.echoes import echo_mask, merge_echoes
from dustdata.steps.extract import (
    SOURCE_FRAME_ATTR,
    EmptySelectionError,
    continues_after,
    parse_frame_slice,
    select_frames,
    source_frame,
)


def frame_of(index: int = 0, complete: bool = True, **columns: object) -> Frame:
    n = len(next(iter(columns.values())))  # type: ignore[arg-type]
    return Frame(
        recording="r",
        frame=index,
        frame_id=index,
        t_start_ns=0,
        t_end_ns=1,
        points=make_points(n, **columns),  # type: ignore[arg-type]
        complete=complete,
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("20:", slice(20, None, 1)),
        ("0:20", slice(0, 20, 1)),
        (":-5", slice(None, -5, 1)),
        ("::2", slice(None, None, 2)),
        (" 3 : 9 : 3 ", slice(3, 9, 3)),
        (":", slice(None, None, 1)),
        ("7", slice(7, 8, 1)),
        ("-1", slice(-1, None, 1)),
    ],
)
def test_parse_frame_slice(text: str, expected: slice) -> None:
    assert parse_frame_slice(text) == expected


@pytest.mark.parametrize("text", ["", "a:", "1:2:0", "1:2:-1", "1:2:3:4", "1.5:"])
def test_parse_frame_slice_rejects(text: str) -> None:
    with pytest.raises(ValueError, match="slice"):
        parse_frame_slice(text)


bounds = st.one_of(st.none(), st.integers(-12, 12))


@given(start=bounds, stop=bounds, step=st.integers(1, 4), length=st.integers(0, 10))
def test_select_frames_matches_python_slicing(start: int | None, stop: int | None, step: int, length: int) -> None:
    frames = [frame_of(index, range_mm=[1000]) for index in range(length)]
    picked = list(select_frames(iter(frames), slice(start, stop, step)))
    expected = list(range(length))[start:stop:step]
    assert [source_frame(frame) for frame in picked] == expected
    assert [frame.frame for frame in picked] == list(range(len(expected)))


def test_select_frames_skips_incomplete_sweeps_before_slicing() -> None:
    frames = [frame_of(0, complete=False, range_mm=[1])] + [frame_of(index, range_mm=[1]) for index in range(1, 5)]
    picked = list(select_frames(iter(frames), parse_frame_slice("1:")))
    assert [frame.attrs[SOURCE_FRAME_ATTR] for frame in picked] == ["2", "3", "4"]


@given(
    first_stop=st.integers(0, 8),
    first_step=st.integers(1, 3),
    gap=st.integers(0, 3),
    then_stop=bounds,
    then_step=st.integers(1, 3),
    length=st.integers(0, 12),
)
def test_one_pass_serves_a_reference_and_the_frames_after_it(
    first_stop: int, first_step: int, gap: int, then_stop: int | None, then_step: int, length: int
) -> None:
    """What the build does for ``reference.frames = "0:20"``, ``frames = "20:"``: as if read twice."""
    frames = [frame_of(index, range_mm=[1000]) for index in range(length)]
    frames.insert(length // 3, frame_of(99, complete=False, range_mm=[1000]))
    first, then = slice(0, first_stop, first_step), slice(first_stop + gap, then_stop, then_step)
    assume(first_stop > 0 and not (then_stop is not None and 0 <= then_stop <= then.start))  # what parsing rejects
    assert continues_after(first, then)
    stream = iter(frames)
    read = list(select_frames(stream, first))
    consumed = len(frames) - len(list(frames_left := list(stream)))
    skipped = sum(frame.complete for frame in frames[:consumed])
    named = "x.toml: recordings[0].frames = '?'"
    expected = list(range(length))[then]
    assert [source_frame(frame) for frame in read] == list(range(length))[first]
    continued = select_frames(iter(frames_left), then, named=named, skipped=skipped)
    if expected:
        assert [source_frame(frame) for frame in continued] == expected
        assert [frame.frame for frame in select_frames(iter(frames_left), then, skipped=skipped)] == list(
            range(len(expected))
        )
    else:
        with pytest.raises(EmptySelectionError, match=f"the recording has {length} complete frames"):
            list(continued)


def test_continues_after_needs_a_known_end_before_the_next_start() -> None:
    assert continues_after(parse_frame_slice("0:20"), parse_frame_slice("20:"))
    assert continues_after(parse_frame_slice("5:10"), parse_frame_slice("12:-3"))
    assert not continues_after(parse_frame_slice("0:20"), parse_frame_slice("10:"))  # overlaps
    assert not continues_after(parse_frame_slice(":"), parse_frame_slice("20:"))  # reads to the end
    assert not continues_after(parse_frame_slice("-20:"), parse_frame_slice("20:"))  # counted from the end
    assert not continues_after(parse_frame_slice("0:-5"), parse_frame_slice("20:"))
    assert not continues_after(parse_frame_slice("0:20"), parse_frame_slice("-20:"))


def test_merge_drops_repeated_second_returns_and_zero_ranges() -> None:
    frame = frame_of(
        ring=[0, 0, 1, 1, 2, 2, 3, UNKNOWN_INDEX, UNKNOWN_INDEX],
        column=[5, 5, 5, 5, 5, 5, 5, UNKNOWN_INDEX, UNKNOWN_INDEX],
        echo=[0, 1, 0, 1, 0, 1, 1, 0, 1],
        range_mm=[4000, 4030, 4000, 6000, 0, 7000, 8000, 3000, 3001],
    )
    merged = merge_echoes(frame, "merge", tolerance_mm=50)
    # (0,5) second repeats first -> dropped; (1,5) distinct -> kept; (2,5) first is empty -> second kept;
    # (3,5) lone second kept; unorganized points cannot be paired -> kept.
    assert merged.points["range_mm"].tolist() == [4000, 4000, 6000, 7000, 8000, 3000, 3001]
    tight = merge_echoes(frame, "merge", tolerance_mm=10)
    assert 4030 in tight.points["range_mm"].tolist()
    assert merge_echoes(frame, "first", 50).points["range_mm"].tolist() == [4000, 4000, 3000]
    assert merge_echoes(frame, "second", 50).points["range_mm"].tolist() == [4030, 6000, 7000, 8000, 3001]


def test_merge_is_vectorized_over_large_frames() -> None:
    rng = np.random.default_rng(0)
    pixels = 131072
    ranges = rng.integers(1000, 50000, pixels)
    repeat = rng.random(pixels) < 0.5
    second = np.where(repeat, ranges + 10, ranges + 5000)
    ring = np.tile(np.arange(128), 1024)
    column = np.repeat(np.arange(1024), 128)
    frame = frame_of(
        ring=np.concatenate([ring, ring]),
        column=np.concatenate([column, column]),
        echo=np.concatenate([np.zeros(pixels), np.ones(pixels)]),
        range_mm=np.concatenate([ranges, second]),
    )
    merged = merge_echoes(frame, "merge", 50)
    assert merged.n_points == pixels + int((~repeat).sum())


def _merged_by_pixel(
    ring: list[int], column: list[int], echo: list[int], range_mm: list[int], tolerance: int
) -> list[bool]:
    """What the merge keeps, one point at a time: the plain reading of its rule."""
    earliest: dict[tuple[int, int], int] = {}
    for index, pixel in enumerate(zip(ring, column, strict=True)):
        if echo[index] == 0 and range_mm[index] > 0 and UNKNOWN_INDEX not in pixel:
            earliest.setdefault(pixel, index)
    kept = []
    for index, pixel in enumerate(zip(ring, column, strict=True)):
        first = earliest.get(pixel) if echo[index] != 0 and UNKNOWN_INDEX not in pixel else None
        repeated = first is not None and abs(range_mm[index] - range_mm[first]) <= tolerance
        kept.append(range_mm[index] > 0 and not repeated)
    return kept


@given(
    st.integers(1, 300),
    # pixel spaces (rings, columns): crowded, sparse, too large for an image, an image past 16-bit pixels
    st.sampled_from([(3, 3), (40, 40), (70_000, 70_000), (2, 33_000)]),
    st.booleans(),
    st.booleans(),  # every point has a range (a decoded sweep): the first returns found without masks
    st.integers(0, 2**32 - 1),
)
def test_merge_matches_the_rule_point_by_point(
    points: int, extent: tuple[int, int], first_block: bool, every_range: bool, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    ring = rng.integers(0, min(extent[0], UNKNOWN_INDEX), points)
    column = rng.integers(0, min(extent[1], UNKNOWN_INDEX), points)
    wide = extent == (2, 33_000) and points >= 2
    if wide:  # first returns on both rings and in the widest column: 66,000 pixels
        ring[:2], column[:2] = [0, 1], extent[1] - 1
    unknown = rng.random(points) < 0.05
    ring[unknown], column[rng.random(points) < 0.05] = UNKNOWN_INDEX, UNKNOWN_INDEX
    echo = np.sort(rng.integers(0, 2, points)) if first_block else rng.integers(0, 2, points)
    range_mm = np.where(rng.random(points) < (0.0 if every_range else 0.1), 0, rng.integers(1, 400, points))
    if wide:
        echo[:2], range_mm[:2] = 0, 1
    frame = frame_of(ring=ring, column=column, echo=echo, range_mm=range_mm)
    expected = _merged_by_pixel(ring.tolist(), column.tolist(), echo.tolist(), range_mm.tolist(), 60)
    assert echo_mask(frame, "merge", 60).tolist() == expected


def test_filter_distance_range_window_and_crop_box() -> None:
    frame = frame_of(
        x=[0.1, 1.0, 0.0, -0.5, 60.0],
        y=[0.0, 0.0, 2.0, 0.0, 0.0],
        z=[0.0, 0.0, 0.0, 0.0, 0.0],
        range_mm=[100, 1000, 2000, 500, 60000],
    )
    kept = filter_distance(frame, 0.3, 50.0, None)
    assert kept.points["range_mm"].tolist() == [1000, 2000, 500]
    box = CropBox(min_xyz=(-1.0, -0.2, -0.2), max_xyz=(0.0, 0.2, 0.2))
    cropped = filter_distance(frame, 0.3, 50.0, box)
    assert cropped.points["range_mm"].tolist() == [1000, 2000]


@pytest.mark.parametrize("text", ["5:5", "9:3", ":0", "3:0", "-2:-5", "-1:-1", "-4:0", "0:0:3"])
def test_parse_frame_slice_rejects_slices_empty_for_every_length(text: str) -> None:
    with pytest.raises(ValueError, match="selects no frames whatever the recording's length"):
        parse_frame_slice(text)
    parts = [int(part) if part else None for part in text.split(":")]
    assert not any(list(range(length))[slice(*parts)] for length in range(40))


@pytest.mark.parametrize("text", ["-5:3", "3:-5", "-3:-2", "0:1"])
def test_parse_frame_slice_keeps_slices_some_length_fills(text: str) -> None:
    selection = parse_frame_slice(text)
    assert any(list(range(length))[selection] for length in range(12))


@given(start=bounds, stop=bounds, step=st.integers(1, 4), length=st.integers(0, 10))
def test_named_selection_raises_exactly_when_it_is_empty(
    start: int | None, stop: int | None, step: int, length: int
) -> None:
    frames = [frame_of(index, range_mm=[1000]) for index in range(length)]
    frames.insert(length // 2, frame_of(99, complete=False, range_mm=[1000]))  # never counted
    expected = list(range(length))[start:stop:step]
    picked = select_frames(iter(frames), slice(start, stop, step), named="x.toml: recordings[0].frames = '?'")
    if expected:
        assert [source_frame(frame) for frame in picked] == expected
    else:
        with pytest.raises(EmptySelectionError) as caught:
            list(picked)
        assert str(caught.value) == (
            f"x.toml: recordings[0].frames = '?' selects no frames: the recording has {length} complete frames"
        )


@given(st.integers(0, 400), st.integers(0, 400), st.integers(0, 2**32 - 1))
def test_select_keeps_what_boolean_indexing_keeps(points: int, block: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    frame = frame_of(range_mm=rng.integers(1, 10_000, points), x=rng.random(points), echo=rng.integers(0, 2, points))
    mask = rng.random(points) < 0.9
    mask[: min(block, points)] = True  # a first block kept whole (the block copy) or not
    for chosen in (mask, np.ones(points, dtype=bool), np.zeros(points, dtype=bool), np.flatnonzero(mask)):
        selected = frame.select(chosen)
        assert selected.points.keys() == frame.points.keys()
        for name, values in frame.points.items():
            assert selected.points[name].dtype == values.dtype
            assert selected.points[name].tobytes() == values[chosen].tobytes()
    with pytest.raises(IndexError):
        frame.select(np.ones(points + 1, dtype=bool))
