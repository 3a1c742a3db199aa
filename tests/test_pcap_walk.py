"""The pcap record walk that guesses ahead finds exactly the records a plain chain of length fields does."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dustdata.formats.pcap.walk import MAX_PERIOD, RecordWalk

LIMIT = 4000


def _capture(lengths: list[int], *, little_endian: bool = True) -> np.ndarray:
    """Record headers with these length fields, each followed by that many bytes (after a 24-byte file header)."""
    order = "<" if little_endian else ">"
    parts = [bytes(24)]
    for index, length in enumerate(lengths):
        parts.append(struct.pack(f"{order}IIII", index, 0, length, length))
        parts.append(bytes([index % 251]) * min(length, LIMIT + 1))
    return np.frombuffer(b"".join(parts), dtype=np.uint8)


def _chain(
    data: np.ndarray, start: int, max_bytes: int, capacity: int, *, little_endian: bool
) -> tuple[list[int], int]:
    """The reference: follow each length field in turn."""
    order = "<I" if little_endian else ">I"
    offsets: list[int] = []
    position = start
    while len(offsets) < capacity and position + 16 <= len(data) and position - start < max_bytes:
        (length,) = struct.unpack_from(order, data, position + 8)
        offsets.append(position)
        position += 16 + length
        if length > LIMIT:
            break
    return offsets, position


def _walk_all(data: np.ndarray, max_bytes: int, capacity: int, *, little_endian: bool) -> RecordWalk:
    """Walk window after window (resuming, as the reader does, sometimes before the last window's end)."""
    walk = RecordWalk(data, little_endian=little_endian, limit=LIMIT, head_bytes=64)
    position = 24
    for turn in range(10_000):
        expected, expected_end = _chain(data, position, max_bytes, capacity, little_endian=little_endian)
        offsets, end = walk.window(position, max_bytes, capacity)
        assert offsets.tolist() == expected
        assert end == expected_end
        heads = walk.heads(offsets)
        for offset, head in zip(offsets.tolist(), heads, strict=True):
            chunk = data[offset : offset + 64]
            assert head[: len(chunk)].tolist() == chunk.tolist()
            assert not head[len(chunk) :].any()
        if not len(offsets) or end >= len(data) or (expected and expected_end - expected[-1] - 16 > LIMIT):
            return walk
        # Every third window resumes at its last record, as a window cut before a fragment train does.
        position = int(offsets[-1]) if turn % 3 == 2 and len(offsets) > 1 else end
    msg = "walk did not end"
    raise AssertionError(msg)


def test_periodic_capture_with_inserted_records() -> None:
    """Fragment trains of one shape, an IMU-sized record now and then, a train of another shape."""
    train = [1480, 1480, 1480, 1480, 1480, 1080]
    lengths: list[int] = []
    for index in range(400):
        lengths += train
        if index % 7 == 3:
            lengths.append(90)
    lengths += [1200, 300] * 50
    _walk_all(_capture(lengths), 4 << 20, 2048, little_endian=True)
    _walk_all(_capture(lengths), 9000, 100, little_endian=True)


def test_corrupt_length_ends_the_walk() -> None:
    """A length above the limit is the last record of a walk, found whether guessed or stepped to."""
    lengths = [1480, 1480, 500] * 100 + [LIMIT + 1] + [1480] * 10
    _walk_all(_capture(lengths), 4 << 20, 2048, little_endian=True)


@settings(max_examples=60, deadline=None)
@given(
    pieces=st.lists(
        st.tuples(st.lists(st.sampled_from([60, 90, 1080, 1480, 1500]), min_size=1, max_size=8), st.integers(1, 30)),
        min_size=1,
        max_size=12,
    ),
    truncate=st.integers(0, 40),
    little_endian=st.booleans(),
    capacity=st.sampled_from([7, 64, 2048]),
)
def test_walk_matches_chain(
    pieces: list[tuple[list[int], int]], truncate: int, little_endian: bool, capacity: int
) -> None:
    """Repeated patterns of random shapes and lengths, a truncated last record, either byte order."""
    lengths = [length for pattern, repeats in pieces for length in pattern * repeats]
    data = _capture(lengths, little_endian=little_endian)
    data = data[: len(data) - truncate] if truncate < len(data) - 24 else data
    _walk_all(data, 6000, capacity, little_endian=little_endian)


def test_patterns_up_to_the_longest_period() -> None:
    """A train of MAX_PERIOD distinct lengths is learnt and guessed."""
    train = [100 + 10 * index for index in range(MAX_PERIOD)]
    _walk_all(_capture(train * 12), 4 << 20, 2048, little_endian=True)


def test_pattern_that_keeps_breaking_is_learnt_anew() -> None:
    """A pattern learnt from the first records, then broken every few records by a longer one."""
    lengths = [1480, 600] * 60 + [1480, 600, 1480, 90] * 300
    _walk_all(_capture(lengths), 4 << 20, 2048, little_endian=True)


def test_pattern_resumes_in_another_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    """An IMU record after every third train, sometimes the fourth; a fragment left out now and then.

    A train more, or one fragment fewer, resumes the pattern in another phase
    (every phase is tried after a break): records are walked one by one only
    to learn it, once.
    """
    train = [1480, 1480, 1480, 1480, 1480, 1080]
    lengths: list[int] = []
    for index in range(300):
        lengths += train * (4 if index % 5 == 2 else 3) + [90]
        if index % 11 == 7:
            del lengths[-3]  # a fragment lost
    data = _capture(lengths)
    learnt: list[list[int]] = []
    learn = RecordWalk._learn

    def counted(walk: RecordWalk, recent: list[int]) -> None:
        learn(walk, recent)
        learnt.append(walk._pattern)

    monkeypatch.setattr(RecordWalk, "_learn", counted)
    _walk_all(data, 4 << 20, 2048, little_endian=True)
    assert len(learnt) == 1
    assert learnt[0]
    _walk_all(data, 9000, 100, little_endian=True)
    _walk_all(data, 4 << 20, 7, little_endian=True)


def test_records_inserted_back_to_back() -> None:
    """Two and three IMU records in a row break every phase at once: the pattern is learnt anew, records found."""
    train = [1480, 1480, 1480, 1080]
    lengths: list[int] = []
    for index in range(200):
        lengths += train * 2 + [90] * (1 + index % 3)
    _walk_all(_capture(lengths), 4 << 20, 2048, little_endian=True)
    _walk_all(_capture(lengths), 20_000, 64, little_endian=True)


def test_guesses_reach_past_a_window_of_breaks() -> None:
    """A guess that held for a long stretch reaches that far again, and an odd record right at a window's end."""
    lengths = ([1200, 300] * 700 + [77]) * 6 + [1200, 300] * 20 + [LIMIT + 1]
    _walk_all(_capture(lengths), 4 << 20, 2048, little_endian=True)
    _walk_all(_capture(lengths), 3 * 1532 + 16 + 77, 2048, little_endian=True)


def test_an_imu_record_drifting_against_the_trains_is_not_searched_for_each_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An IMU record after every sixth train, now and then after the seventh (a sensor's IMU drifts).

    The pattern learnt holds six trains and the IMU record, and breaks the same way each
    time the IMU record comes a train late: the phase the search found the first time is
    tried first, and holds, so the records are found with few searches.
    """
    train = [1514, 1514, 1514, 1514, 1514, 1090]
    lengths: list[int] = []
    for index in range(400):
        lengths += train * (7 if index % 4 == 3 else 6) + [90]
    data = _capture(lengths)
    searches: list[int] = []
    search = RecordWalk._phase_held_longest

    def counted(walk: RecordWalk, position: int, reach: int, bound: int) -> int:
        searches.append(position)
        return search(walk, position, reach, bound)

    monkeypatch.setattr(RecordWalk, "_phase_held_longest", counted)
    _walk_all(data, 4 << 20, 2048, little_endian=True)
    late = 400 // 4  # each breaks the pattern
    assert len(searches) < late // 4
