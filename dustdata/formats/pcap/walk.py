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
goes on after it, in whichever phase then holds longest; records that follow
no pattern are walked one by one. A guess reaches about twice as far as the
pattern last held, so breaks every few dozen records cost a few dozen checks
each, not a window's. The headers found are parsed a window at a time
(:mod:`dustdata.formats.pcap.windows`).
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
#: A guess in every phase that breaks before this many records, twice in a row: the pattern is learnt anew.
MIN_GUESSED = 8
#: Records a guess checks in every phase of the pattern, and one phase at least.
MIN_REACH = 32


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
        self._search = True  # the phase is not known: the next guess tries every one
        self._resume_step = 0  # the last search's phase less the expected one (:meth:`_resumed_phase`)
        self._misses = 0  # guesses in a row that tried every phase and broke before MIN_GUESSED records
        self._held = 0  # records the pattern held since it last broke
        self._reach = MIN_REACH  # records the next guess checks, at most
        # The pattern repeated: each record's length field, and where it starts from the first (one more).
        self._tiled_lengths = np.empty(0, dtype=np.uint32)
        self._tiled_starts = np.zeros(1, dtype=np.int64)
        # Every phase's first MIN_REACH records as a row: where each starts from the first, its length field.
        self._phase_starts = np.zeros((0, MIN_REACH), dtype=np.int64)
        self._phase_lengths = np.zeros((0, MIN_REACH), dtype=np.uint32)

    def window(self, start: int, max_bytes: int, capacity: int) -> tuple[npt.NDArray[np.int64], int]:
        """Record offsets from ``start``, and where the record after the last would start.

        Stops when ``capacity`` records are found, ``max_bytes`` are behind or
        fewer than 16 bytes are left; the last record may run past the end
        (truncated) or claim more than the limit (corrupt): the caller checks,
        with the lengths the offsets imply.
        """
        size = len(self.data)
        stop = start + max_bytes
        self._search = True  # a window may resume inside the last one (before a fragment train it cut)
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
        return offsets, position

    def _guess(self, position: int, most: int, stop: int) -> tuple[npt.NDArray[np.int64], int, bool]:
        """Records guessed from the pattern and checked, up to the first that breaks it (included).

        The guess reaches twice as far as the pattern last held (doubling
        while it holds): what it checks past its first wrong record is wasted.
        After a break, and in a new window, the phase is chosen among every one
        (:meth:`_phase_held_longest`), unless the expected phase holds for the
        records that choice looks at: then it is the one chosen anyway (of
        equal phases, the expected), and the search is saved (a record
        inserted between two trains, an IMU packet, is the common break).
        """
        period, search = len(self._pattern), self._search
        reach = min(most, self._reach)
        if len(self._tiled_lengths) < period + reach:
            self._tile(period + reach)
        bound = min(len(self.data) - 15, stop)  # a record starts before both (16 bytes of header left)
        phase, searched = self._phase, min(reach, MIN_REACH)  # searched: the records the phase search compares
        try_expected = search
        if search and self._unpack(self.data.data, position + 8)[0] != int(self._tiled_lengths[phase]):
            phase, try_expected = self._resumed_phase(position, searched, bound), False  # it breaks at once
        guess, actual, wrong = self._checked(position, phase, reach, bound)
        if try_expected and (int(wrong[0]) if len(wrong) else len(guess)) < searched:
            phase = self._phase_held_longest(position, searched, bound)
            guess, actual, wrong = self._checked(position, phase, reach, bound)
        taken = int(wrong[0]) + 1 if len(wrong) else len(guess)
        last_length = int(actual[taken - 1])
        self._held += taken
        self._misses = self._misses + 1 if len(wrong) and search and taken < MIN_GUESSED else 0
        if not len(wrong):
            self._phase, self._search = (phase + taken) % period, False
            if taken == self._reach:
                self._reach *= 2
        elif self._misses > 1:
            self._pattern = []  # no phase held for long, twice: a new pattern, learnt record by record
        else:
            # The breaking record is taken as inserted: the next guess tries the phase it expected first.
            self._phase, self._search = (phase + taken - 1) % period, True
            self._reach, self._held = max(MIN_REACH, 2 * self._held), 0
        return guess[:taken], int(guess[taken - 1]) + 16 + last_length, last_length > self.limit

    def _checked(
        self, position: int, phase: int, reach: int, bound: int
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint32], npt.NDArray[np.intp]]:
        """The next ``reach`` records guessed in ``phase`` (those before ``bound``), as read and as they differ.

        Returns the guessed offsets, the length fields there, and where these differ from the pattern's.
        """
        starts = self._tiled_starts[phase : phase + reach]
        guess = starts + (position - int(starts[0]))
        inside = reach if int(guess[-1]) < bound else int(np.searchsorted(guess, bound))
        if inside < reach:
            guess = guess[:inside]
        actual = self._words[guess + 8]
        wrong = np.flatnonzero(actual != self._tiled_lengths[phase : phase + inside])
        return guess, actual, wrong

    def _resumed_phase(self, position: int, reach: int, bound: int) -> int:
        """The phase to go on in when the expected one breaks at once: the last search's step from it, if it holds.

        A sensor's IMU packets drift against its lidar packets, so a pattern that holds one
        breaks again and again the same way, and the search found the same step from the
        expected phase each time: that phase is tried first, for the ``reach`` records a
        search compares, and searched for only when one of them breaks it. Any phase whose
        guesses are checked finds the same records (:meth:`_guess`); the one tried first only
        saves the search.
        """
        period = len(self._pattern)
        tried = (self._phase + self._resume_step) % period
        guess = self._phase_starts[tried, :reach] + position
        if (
            len(guess)
            and int(guess[-1]) < bound
            and (self._words[guess + 8] == self._phase_lengths[tried, :reach]).all()
        ):
            return tried
        found = self._phase_held_longest(position, reach, bound)
        self._resume_step = (found - self._phase) % period
        return found

    def _phase_held_longest(self, position: int, reach: int, bound: int) -> int:
        """The phase of the pattern whose guesses from ``position`` hold longest; of equal ones, the expected.

        Every phase is guessed at once, a row each, so a record inserted or
        left out, or a train more or less between two inserted ones, resumes
        the pattern without learning it anew.
        """
        guess = self._phase_starts[:, :reach] + position
        lengths = self._phase_lengths[:, :reach]
        if int(guess[:, -1].max()) < bound:
            holds = self._words[guess + 8] == lengths
        else:  # near the end: guesses past it hold not, and are not read
            inside = guess < bound
            holds = (self._words[np.where(inside, guess, position) + 8] == lengths) & inside
        held = np.where(holds.all(axis=1), reach, holds.argmin(axis=1))
        expected = self._phase
        return expected if held[expected] == held.max() else int(held.argmax())

    def _tile(self, records: int) -> None:
        """Repeat the pattern for at least ``records`` records; each phase's first :data:`MIN_REACH` as a row."""
        steps = np.array(self._pattern, dtype=np.int64)
        period = len(steps)
        tiled = np.tile(steps, -(-max(records, period + MIN_REACH) // period))
        self._tiled_lengths = (tiled - 16).astype(np.uint32)
        self._tiled_starts = np.concatenate([np.zeros(1, dtype=np.int64), np.cumsum(tiled)])
        index = np.arange(period)[:, None] + np.arange(MIN_REACH)
        self._phase_starts = self._tiled_starts[index] - self._tiled_starts[:period, None]
        self._phase_lengths = self._tiled_lengths[index]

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
            self._learn(walked[-LEARN_RECORDS:])
        return np.array(offsets, dtype=np.int64), position, corrupt

    def _learn(self, recent: list[int]) -> None:
        """Take the period repeated longest in the last records (two periods at least) as the pattern.

        The longest stretch anywhere, not only at the end: records walked
        just after an inserted one repeat little, and a short period (two
        equal fragments in a row) would win there. Its phase is searched by
        the next guess.
        """
        count = len(recent)
        periods = np.arange(1, min(MAX_PERIOD, count // 2) + 1)
        if not len(periods):
            return
        steps = np.array(recent, dtype=np.int64)
        earlier = np.arange(count) - periods[:, None]
        # repeats[p - 1, i]: record i repeats the one p before it.
        repeats = (earlier >= 0) & (steps == steps[np.maximum(earlier, 0)])
        # Each record's run of repeats ending there: its index less that of the last record that did not repeat.
        runs = np.arange(count) - np.maximum.accumulate(np.where(repeats, -1, np.arange(count)), axis=1)
        longest = runs.max(axis=1)
        eligible = np.where(longest >= periods, longest, -1)  # two periods at least
        row = int(np.argmax(eligible))  # the longest run; of equal ones, the shortest period
        if eligible[row] < 0:
            return
        end = int(np.argmax(runs[row])) + 1  # the stretch ends before record ``end``
        self._pattern = recent[end - int(periods[row]) : end]
        self._tiled_lengths = np.empty(0, dtype=np.uint32)
        self._phase, self._search, self._misses, self._held, self._reach = 0, True, 0, 0, MIN_REACH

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
