"""Finding a classic pcap file's records: a chain of length fields, followed by guessing ahead in numpy.

Each record's length says where the next starts, so finding records is a
chain of dependent reads, which numpy cannot vectorize as such. A sensor
capture repeats itself, though: the IPv4 fragments of one lidar packet after
another, the same lengths in the same order. So the lengths of the records
found so far are taken as a pattern, the next records' offsets are guessed
from it at once, and every guess is checked against the length field really
there; the guesses up to the first wrong one are records (each was reached
from a checked record by its true length). A record that breaks the pattern
(an IMU packet between two lidar packets) ends one guess, and the pattern
goes on after it; records that follow no pattern are walked one by one. The
headers found are parsed a window at a time (:mod:`dustdata.formats.pcap.windows`).
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: Longest pattern looked for, in records: a 64 KiB datagram in 1500-byte fragments is 45.
MAX_PERIOD = 48
#: Records walked one by one before the pattern is looked for again.
LEARN_RECORDS = 2 * MAX_PERIOD
#: A guess that breaks before this many records cost more than walking them; twice in a row, the
#: pattern is learnt anew.
MIN_GUESSED = 8


class RecordWalk:
    """Walks the records of one mapped classic pcap file, window after window, keeping the pattern between them."""

    def __init__(self, data: npt.NDArray[np.uint8], *, little_endian: bool, limit: int, head_bytes: int) -> None:
        """``data`` is the whole file; a length above ``limit`` ends a walk (the caller reports it)."""
        self.data = data
        self.limit = limit
        self.head_bytes = head_bytes
        # A 32-bit word at every byte offset (unaligned reads, one gather for many length fields).
        self._words = np.ndarray((max(len(data) - 3, 0),), "<u4" if little_endian else ">u4", data, strides=(1,))
        self._unpack = struct.Struct("<I" if little_endian else ">I").unpack_from
        self._pattern: list[int] = []  # record steps (16 + length) of one period
        self._phase = 0  # where in the pattern the next record is
        self._misses = 0  # guesses in a row broken before MIN_GUESSED records
        self._tiled = np.empty(0, dtype=np.int64)  # the pattern repeated, as long as a window
        self._last: npt.NDArray[np.int64] = np.empty(0, dtype=np.int64)  # the last window's offsets

    def window(self, start: int, max_bytes: int, capacity: int) -> tuple[npt.NDArray[np.int64], int]:
        """Record offsets from ``start``, and where the record after the last would start.

        Stops when ``capacity`` records are found, ``max_bytes`` are behind or
        fewer than 16 bytes are left; the last record may run past the end
        (truncated) or claim more than the limit (corrupt): the caller checks,
        with the lengths the offsets imply.
        """
        size = len(self.data)
        stop = start + max_bytes
        if self._pattern and len(self._last) and start <= self._last[-1]:
            # Resumed inside the last window (before a fragment train it cut): step the phase back.
            back = len(self._last) - int(np.searchsorted(self._last, start))
            self._phase = (self._phase - back) % len(self._pattern)
        found: list[npt.NDArray[np.int64]] = []
        walked: list[int] = []
        count, position = 0, start
        while count < capacity and position + 16 <= size and position < stop:
            if self._pattern:
                offsets, position, corrupt = self._guess(position, capacity - count, stop)
            else:
                offsets, position, corrupt = self._step(position, walked, capacity - count, stop)
            found.append(offsets)
            count += len(offsets)
            if corrupt:
                break
        offsets = np.concatenate(found) if found else np.empty(0, dtype=np.int64)
        self._last = offsets
        return offsets, position

    def _lengths(self, offsets: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """The length fields of the records at ``offsets`` (each with its 16-byte header in the file)."""
        return self._words[offsets + 8].astype(np.int64)

    def _guess(self, position: int, most: int, stop: int) -> tuple[npt.NDArray[np.int64], int, bool]:
        """Records guessed from the pattern and checked, up to the first that breaks it (included)."""
        pattern = self._pattern
        period = len(pattern)
        if len(self._tiled) < most + period:
            self._tiled = np.tile(np.array(pattern, dtype=np.int64), -(-(most + period) // period))
        steps = self._tiled[self._phase : self._phase + most]
        guess = np.empty(len(steps), dtype=np.int64)
        guess[0] = position
        np.cumsum(steps[:-1], out=guess[1:])
        guess[1:] += position
        inside = min(int(np.searchsorted(guess, len(self.data) - 16, side="right")), int(np.searchsorted(guess, stop)))
        guess, steps = guess[:inside], steps[:inside]
        actual = self._lengths(guess) + 16
        wrong = np.flatnonzero(actual != steps)
        taken = int(wrong[0]) + 1 if len(wrong) else inside
        last_step = int(actual[taken - 1])
        self._misses = self._misses + 1 if len(wrong) and taken < MIN_GUESSED else 0
        if not len(wrong):
            self._phase = (self._phase + taken) % period
        elif self._misses > 1:
            self._pattern = []  # broken early twice in a row: a new pattern, learnt record by record
        else:
            # The breaking record was inserted: the pattern goes on after it with the record it expected.
            self._phase = (self._phase + taken - 1) % period
        return guess[:taken], int(guess[taken - 1]) + last_step, last_step - 16 > self.limit

    def _step(self, position: int, walked: list[int], most: int, stop: int) -> tuple[npt.NDArray[np.int64], int, bool]:
        """Records followed one by one (at most :data:`LEARN_RECORDS`), then a pattern looked for in them."""
        size, limit, unpack = len(self.data), self.limit, self._unpack
        data = self.data.data
        offsets: list[int] = []
        corrupt = False
        while len(offsets) < min(most, LEARN_RECORDS) and position + 16 <= size and position < stop:
            (length,) = unpack(data, position + 8)
            offsets.append(position)
            walked.append(16 + length)
            position += 16 + length
            if length > limit:
                corrupt = True
                break
        if not corrupt:
            self._learn(walked)
        return np.array(offsets, dtype=np.int64), position, corrupt

    def _learn(self, walked: list[int]) -> None:
        """Take the shortest period the last records repeat (twice at least) as the pattern."""
        recent = walked[-LEARN_RECORDS:]
        for period in range(1, min(MAX_PERIOD, len(recent) // 2) + 1):
            if recent[-period:] == recent[-2 * period : -period]:
                self._pattern = recent[-period:]
                self._tiled = np.empty(0, dtype=np.int64)
                self._phase = self._misses = 0
                return

    def heads(self, offsets: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        """The first ``head_bytes`` of each record, (records, head_bytes), zero-padded at the end of the file.

        Rows of a view with a row at every byte offset, copied in one gather.
        """
        width, data = self.head_bytes, self.data
        rows = np.zeros((len(offsets), width), dtype=np.uint8)
        fits = offsets <= len(data) - width
        if len(data) >= width:
            every = np.ndarray((len(data) - width + 1,), f"V{width}", data, strides=(1,))
            rows[fits] = every[offsets[fits]].view(np.uint8).reshape(-1, width)
        for index in np.flatnonzero(~fits).tolist():
            tail = data[int(offsets[index]) :]
            rows[index, : len(tail)] = tail
        return rows
