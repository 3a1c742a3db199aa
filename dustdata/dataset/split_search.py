"""The split search: units of point clouds to train/val/test, as close to a target as possible.

A subset's point clouds come in *units* that go to one split whole: recordings (granularity
``recording``) or blocks of ``segment_s`` seconds of a recording (``segment``). Between two
consecutive blocks of one recording that go to different splits, the later block loses its
point clouds within ``guard_s`` of the earlier block's last one (:attr:`Units.loss`).

An assignment is scored, lower first, by

1. the number of splits with a target above 0 that get no point cloud (so that every such
   split gets one whenever there are units enough);
2. its cost: ``sum over splits |kept_s - target_s * kept / 100|`` (point clouds off target,
   each counted on the split it is missing from and on the one it is extra in) plus twice the
   point clouds the guards drop (a dropped point cloud costs as much as one in the wrong split);
3. the assignment itself, read as a number with the first unit the most significant digit and
   train < val < test: among equal scores the one that puts earlier units into earlier splits.

Free units go only to splits with a target above 0; pinned units stay where they are pinned.
The search is exact (every assignment is scored, vectorized, in chunks, but those a lower
bound rules out) while there are at most :data:`EXACT_ASSIGNMENTS` of them, else a
deterministic local search: the better of two starts (largest units first into the split
furthest below target; the units in order cut at the targets) improved by the best single
move or swap until none improves.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    IntArray = npt.NDArray[np.int64]

#: Most assignments scored one by one; beyond, the local search (3**14: 14 recordings, 3 splits).
EXACT_ASSIGNMENTS = 3**14
#: Cells scored at once (assignments x units; pairs of half-assignments): a chunk's memory stays near 100 MB.
CHUNK_CELLS = 1 << 21
#: Cells scored first, the rows with the lowest lower bounds: their best bounds the rest.
PROBE_CELLS = 1 << 10
#: Free units of a window the local search re-solves exactly (3**8 assignments at 3 splits).
WINDOW_UNITS = 10
#: Units up to which the local search also tries swaps (their number grows with the square).
MAX_SWAP_UNITS = 300
#: Improvement rounds of the local search at most (each applies the best move or swap).
MAX_ROUNDS = 10_000
#: Fixed-point scale of the targets: percent x 10**6 keeps every score an exact integer.
_TARGET_SCALE = 1_000_000
_PERCENT = 100 * _TARGET_SCALE
_NO_PIN = -1
#: ``(empty, cost, row, column)`` of no cell: above every cell's.
_NOTHING = (sys.maxsize, sys.maxsize, 0, 0)


@dataclass(frozen=True, slots=True)
class Units:
    """What the search assigns: per unit its point clouds, guard loss, continuation and pin.

    ``follows[i]`` is True when unit ``i`` continues unit ``i - 1`` in time (the next block of the
    same recording); ``loss[i]`` is how many of unit ``i``'s point clouds the guard drops when
    it goes to another split than unit ``i - 1`` (0 where it does not follow). ``pinned[i]`` is
    a split index or -1.
    """

    frames: IntArray
    loss: IntArray
    follows: npt.NDArray[np.bool_]
    pinned: npt.NDArray[np.int64]

    def __post_init__(self) -> None:
        """Counts the exact search can rely on: none negative, no unit losing more than it has."""
        if not np.all((self.loss >= 0) & (self.loss <= self.frames)):
            msg = f"units need 0 <= loss <= frames, got frames {self.frames.tolist()}, loss {self.loss.tolist()}"
            raise ValueError(msg)

    @classmethod
    def whole(cls, frames: Sequence[int], pinned: Sequence[int] | None = None) -> Units:
        """Units that continue nothing (recording granularity)."""
        count = len(frames)
        return cls(
            frames=np.asarray(frames, dtype=np.int64),
            loss=np.zeros(count, dtype=np.int64),
            follows=np.zeros(count, dtype=np.bool_),
            pinned=np.asarray(pinned if pinned is not None else [_NO_PIN] * count, dtype=np.int64),
        )

    def __len__(self) -> int:
        return len(self.frames)


@dataclass(frozen=True, slots=True)
class Assignment:
    """The search's answer: a split index per unit, its score and how it was found."""

    splits: npt.NDArray[np.int64]
    empty: int
    cost: int
    exact: bool

    @property
    def deviation(self) -> float:
        """Point clouds that would have to change split to hit the target (half the L1 distance)."""
        return self.cost / (2 * _PERCENT)


def scaled_targets(targets: Sequence[float]) -> IntArray:
    """Targets in percent as exact integers (percent x 10**6)."""
    return np.asarray([round(float(target) * _TARGET_SCALE) for target in targets], dtype=np.int64)


def score(units: Units, targets: IntArray, rows: IntArray) -> tuple[IntArray, IntArray]:
    """``(empty, cost)`` of each assignment in ``rows`` (one row per assignment, one column per unit).

    ``targets`` come from :func:`scaled_targets`; see the module docstring for the two numbers.
    """
    kept, dropped = _kept(units, rows, len(targets))
    return _rank(list(kept.T), dropped, targets)


def _kept(units: Units, rows: IntArray, splits: int) -> tuple[IntArray, IntArray]:
    """Point clouds each split keeps (rows x splits) and the guards drop (rows), per assignment."""
    previous = np.concatenate([rows[:, :1], rows[:, :-1]], axis=1)
    dropped_per_unit = np.where(units.follows & (rows != previous), units.loss, 0)
    kept_per_unit = units.frames - dropped_per_unit
    kept = np.stack([np.where(rows == split, kept_per_unit, 0).sum(axis=1) for split in range(splits)], axis=1)
    return kept, dropped_per_unit.sum(axis=1)


def _rank(kept: list[IntArray], dropped: IntArray, targets: IntArray) -> tuple[IntArray, IntArray]:
    """``(empty, cost)`` from each split's kept point clouds and the dropped ones (arrays of one shape)."""
    total = sum(kept[1:], start=kept[0].copy())
    cost = 2 * _PERCENT * dropped
    empty = np.zeros(dropped.shape, dtype=np.int64)
    for split, target in enumerate(targets.tolist()):
        cost += np.abs(kept[split] * _PERCENT - target * total)
        if target > 0:
            empty += kept[split] == 0
    return empty, cost


def search(units: Units, targets: Sequence[float], *, exact_assignments: int = EXACT_ASSIGNMENTS) -> Assignment:
    """The best assignment of ``units`` for ``targets`` (train, val, test percent); deterministic."""
    scaled = scaled_targets(targets)
    allowed = np.flatnonzero(scaled > 0)
    if len(allowed) == 0:
        msg = f"split targets {list(targets)} give no split a share"
        raise ValueError(msg)
    free = np.flatnonzero(units.pinned == _NO_PIN)
    if len(allowed) ** len(free) <= exact_assignments:
        return _exhaustive(units, scaled, allowed, free)
    return _local_search(units, scaled, allowed, free)


@dataclass(frozen=True, slots=True)
class _Half:
    """Every assignment of the free units among ``units[start:stop]``, in order: rows and sums."""

    rows: IntArray
    kept: IntArray
    dropped: IntArray


def _enumerate(units: Units, allowed: IntArray, splits: int, start: int, stop: int) -> _Half:
    """All assignments of one half of the units, the first free unit the most significant digit."""
    part = Units(
        units.frames[start:stop],
        units.loss[start:stop],
        np.concatenate([[False], units.follows[start + 1 : stop]]),
        units.pinned[start:stop],
    )
    free = np.flatnonzero(part.pinned == _NO_PIN)
    base = len(allowed)
    powers = base ** np.arange(len(free) - 1, -1, -1, dtype=np.int64)
    index = np.arange(base ** len(free), dtype=np.int64)
    rows = np.broadcast_to(part.pinned, (len(index), len(part))).copy()
    rows[:, free] = allowed[(index[:, np.newaxis] // powers) % base]
    kept, dropped = _kept(part, rows, splits)
    return _Half(rows, kept, dropped)


def _exhaustive(units: Units, targets: IntArray, allowed: IntArray, free: IntArray) -> Assignment:
    """Score every assignment that can be the best, in order, and keep the first with the lowest score.

    Meet in the middle: an assignment is a row of the first half's assignments and a column
    of the second's, and its cost is a sum of per-row and per-column terms (:class:`_Terms`),
    so a cell costs a few operations per split. Past :data:`PROBE_CELLS` cells, the rows with
    the lowest lower bounds are scored first; their best score then rules out every row and
    column whose lower bound is above it (:func:`_lower_bounds`), and the rest is scored:
    the same first best, as no cell of a row or column ruled out can equal it.
    """
    middle = int(free[len(free) // 2]) if len(free) else len(units)
    first = _enumerate(units, allowed, len(targets), 0, middle)
    second = _enumerate(units, allowed, len(targets), middle, len(units))
    rows = _terms(first.kept, first.dropped, targets)
    groups = _groups(units, targets, middle, first, second)
    every_row, every_column = np.ones(len(first.rows), dtype=np.bool_), np.ones(len(second.rows), dtype=np.bool_)
    if len(first.rows) * len(second.rows) <= PROBE_CELLS:
        best = _best_in(rows, groups, every_row, every_column)
    else:
        row_bound, column_bound = _lower_bounds(rows, groups)
        probe = np.zeros(len(first.rows), dtype=np.bool_)
        probe[np.argsort(row_bound, kind="stable")[: max(1, PROBE_CELLS // len(second.rows))]] = True
        best = _best_in(rows, groups, probe, every_column)
        if best[0] == 0:  # no cell scores below (0, cost of the best) where a bound is above it
            every_row, every_column = row_bound <= best[1], column_bound <= best[1]
        best = min(best, _best_in(rows, groups, every_row, every_column))
    splits = np.concatenate([first.rows[best[2]], second.rows[best[3]]])
    return Assignment(splits, best[0], best[1], exact=True)


@dataclass(frozen=True, slots=True)
class _Terms:
    """Per row of one half, its share of the score of any assignment it is part of.

    With ``kept_s = a_s + b_s`` and ``kept = A + B`` (the halves' parts), a split's term
    ``|kept_s * 100 % - target_s * kept|`` is ``|deviation_s(a) + deviation_s(b)|``, and the
    guards' ``2 * 100 % * dropped`` is ``base(a) + base(b)``: exact integers, added per cell.
    ``zero`` marks, for each split with a target above 0, the rows that keep none in it: an
    assignment leaves that split empty where both its halves do (counts are not negative).
    """

    base: IntArray
    deviation: IntArray
    zero: npt.NDArray[np.bool_]


def _terms(kept: IntArray, dropped: IntArray, targets: IntArray) -> _Terms:
    """A half's terms from its rows' kept point clouds (rows x splits) and dropped ones."""
    total = kept.sum(axis=1)
    deviation = kept * _PERCENT - total[:, np.newaxis] * targets
    return _Terms(2 * _PERCENT * dropped, deviation, kept[:, targets > 0] == 0)


#: Rows of the first half (indices, increasing) and the second half's terms as those rows see them.
_Group = tuple["IntArray", _Terms]


def _groups(units: Units, targets: IntArray, middle: int, first: _Half, second: _Half) -> list[_Group]:
    """The first half's rows by the split of their last unit, when a guard joins the halves.

    A column whose first unit goes to another split than the row's last loses the guard's
    point clouds in that split, so its terms depend on that split of the row.
    """
    joined = _terms(second.kept, second.dropped, targets)
    if not (0 < middle < len(units) and bool(units.follows[middle])):
        return [(np.arange(len(first.rows)), joined)]
    loss = int(units.loss[middle])
    kept = second.kept.copy()
    kept[np.arange(len(kept)), second.rows[:, 0]] -= loss
    cut = _terms(kept, second.dropped + loss, targets)
    groups = []
    for split in np.flatnonzero(np.bincount(first.rows[:, -1])).tolist():  # np.unique imports numpy.ma
        same = second.rows[:, 0] == split
        terms = _Terms(
            np.where(same, joined.base, cut.base),
            np.where(same[:, np.newaxis], joined.deviation, cut.deviation),
            np.where(same[:, np.newaxis], joined.zero, cut.zero),
        )
        groups.append((np.flatnonzero(first.rows[:, -1] == split), terms))
    return groups


def _lower_bounds(rows: _Terms, groups: Sequence[_Group]) -> tuple[IntArray, IntArray]:
    """Per row and per column, a cost no cell of it goes below (each term at its own minimum)."""
    row_bound = rows.base.copy()
    column_bound = np.full(len(groups[0][1].base), np.iinfo(np.int64).max, dtype=np.int64)
    for members, columns in groups:
        row_bound[members] += int(columns.base.min())
        bound = columns.base + int(rows.base[members].min())
        for split in range(rows.deviation.shape[1]):
            mine = rows.deviation[members, split]
            row_bound[members] += _nearest(mine, np.sort(columns.deviation[:, split]))
            bound += _nearest(columns.deviation[:, split], np.sort(mine))
        np.minimum(column_bound, bound, out=column_bound)
    return row_bound, column_bound


def _nearest(values: IntArray, ordered: IntArray) -> IntArray:
    """``min |value + other|`` over ``ordered`` (sorted), for each of ``values``."""
    above = np.searchsorted(ordered, -values)
    below = np.maximum(above - 1, 0)
    above = np.minimum(above, len(ordered) - 1)
    nearest: IntArray = np.minimum(np.abs(values + ordered[below]), np.abs(values + ordered[above]))
    return nearest


def _best_in(
    rows: _Terms, groups: Sequence[_Group], keep_rows: npt.NDArray[np.bool_], keep_columns: npt.NDArray[np.bool_]
) -> tuple[int, int, int, int]:
    """The lowest ``(empty, cost, row, column)`` among the rows and columns kept, the first of equals."""
    columns = np.flatnonzero(keep_columns)
    return min(_best_cell(rows, terms, members[keep_rows[members]], columns) for members, terms in groups)


def _best_cell(first: _Terms, second: _Terms, rows: IntArray, columns: IntArray) -> tuple[int, int, int, int]:
    """The lowest ``(empty, cost, row, column)`` of ``rows x columns`` (increasing), rows in chunks."""
    best = _NOTHING
    if not len(rows) or not len(columns):
        return best
    base, deviation = second.base[columns], second.deviation[columns]
    zero = [(split, second.zero[columns, split].nonzero()[0]) for split in range(second.zero.shape[1])]
    zero = [(split, members) for split, members in zero if len(members)]
    step = max(1, CHUNK_CELLS // len(columns))
    for start in range(0, len(rows), step):
        chunk = rows[start : start + step]
        cost = first.base[chunk, np.newaxis] + base
        term = np.empty_like(cost)
        for split in range(deviation.shape[1]):
            np.add(first.deviation[chunk, split, np.newaxis], deviation[:, split], out=term)
            cost += np.abs(term, out=term)
        empty = None
        for split, members in zero:
            held = first.zero[chunk, split].nonzero()[0]
            if len(held):
                empty = np.zeros(cost.shape, dtype=np.int8) if empty is None else empty
                empty[held[:, np.newaxis], members] += 1
        flat_cost = cost.ravel()
        if empty is None:
            low, pick = 0, int(np.argmin(flat_cost))
        else:
            flat_empty = empty.ravel()
            low = int(flat_empty.min())
            candidates = np.flatnonzero(flat_empty == low)
            pick = int(candidates[np.argmin(flat_cost[candidates])])
        found = (low, int(flat_cost[pick]), int(chunk[pick // len(columns)]), int(columns[pick % len(columns)]))
        best = min(best, found)
    return best


def _local_search(units: Units, targets: IntArray, allowed: IntArray, free: IntArray) -> Assignment:
    """Improve the better of two starts until neither a move, a swap nor a window re-solved exactly helps.

    A window is :data:`WINDOW_UNITS` free units (consecutive in order, or in size order) whose
    assignment is searched exactly with every other unit held where it is.
    """
    starts = [_greedy_start(units, targets, allowed, free), _ordered_start(units, targets, allowed, free)]
    current = _best_of(units, targets, np.stack(starts))
    for _ in range(MAX_ROUNDS):
        current = _descend(units, targets, allowed, free, current)
        improved = False
        for window in _windows(units, free):
            held = units.pinned.copy()
            rest = free[~np.isin(free, window)]  # np.setdiff1d would import numpy.ma (20 ms)
            held[rest] = current[rest]
            candidate = _exhaustive(
                Units(units.frames, units.loss, units.follows, held), targets, allowed, window
            ).splits
            if _key(units, targets, candidate) < _key(units, targets, current):
                current, improved = candidate, True
        if not improved:
            break
    empty, cost = _key(units, targets, current)
    return Assignment(current, empty, cost, exact=False)


def _key(units: Units, targets: IntArray, row: IntArray) -> tuple[int, int]:
    empty, cost = score(units, targets, row[np.newaxis])
    return int(empty[0]), int(cost[0])


def _descend(units: Units, targets: IntArray, allowed: IntArray, free: IntArray, current: IntArray) -> IntArray:
    """Apply the best single move or swap while one improves the score."""
    for _ in range(MAX_ROUNDS):
        candidates = _neighbours(current, allowed, free)
        if len(candidates) == 0:
            break
        better = _best_of(units, targets, np.concatenate([current[np.newaxis], candidates]))
        if np.array_equal(better, current):
            break
        current = better
    return current


def _windows(units: Units, free: IntArray) -> list[IntArray]:
    """Overlapping runs of :data:`WINDOW_UNITS` free units: in order, then largest first."""
    width = min(WINDOW_UNITS, len(free))
    step = max(1, width // 2)
    by_size = free[np.argsort(-units.frames[free], kind="stable")]
    starts = sorted({*range(0, max(len(free) - width, 0) + 1, step), max(len(free) - width, 0)})
    return [np.sort(order[start : start + width]) for order in (free, by_size) for start in starts]


def _chunk_rows(units: Units) -> int:
    """Assignments scored at once, so that a chunk's arrays stay near :data:`CHUNK_CELLS` cells."""
    return max(1, CHUNK_CELLS // max(len(units), 1))


def _best_of(units: Units, targets: IntArray, rows: IntArray) -> IntArray:
    """The row with the lowest score; the first of equals (rows are scored in chunks)."""
    best: tuple[int, int] | None = None
    pick_row = rows[0]
    size = _chunk_rows(units)
    for start in range(0, len(rows), size):
        chunk = rows[start : start + size]
        empty, cost = score(units, targets, chunk)
        order = np.lexsort((cost, empty))
        found = (int(empty[order[0]]), int(cost[order[0]]))
        if best is None or found < best:
            best, pick_row = found, chunk[order[0]]
    chosen: IntArray = pick_row.copy()
    return chosen


def _neighbours(current: IntArray, allowed: IntArray, free: IntArray) -> IntArray:
    """Every assignment one move (a free unit to another allowed split) or one swap away."""
    moves = []
    for unit in free.tolist():
        for split in allowed.tolist():
            if split != current[unit]:
                row = current.copy()
                row[unit] = split
                moves.append(row)
    if len(free) > MAX_SWAP_UNITS:
        return np.stack(moves) if moves else np.empty((0, len(current)), dtype=np.int64)
    first, second = np.triu_indices(len(free), k=1)
    first, second = free[first], free[second]
    differ = current[first] != current[second]
    first, second = first[differ], second[differ]
    swaps = np.broadcast_to(current, (len(first), len(current))).copy()
    rows = np.arange(len(first))
    swaps[rows, first] = current[second]
    swaps[rows, second] = current[first]
    if not moves:
        return swaps
    return np.concatenate([np.stack(moves), swaps])


def _greedy_start(units: Units, targets: IntArray, allowed: IntArray, free: IntArray) -> IntArray:
    """Largest units first (then in order), each into the allowed split furthest below its target."""
    rows = units.pinned.copy()
    kept = np.zeros(len(targets), dtype=np.int64)
    pinned = units.pinned >= 0
    np.add.at(kept, units.pinned[pinned], units.frames[pinned])
    total = int(units.frames.sum())
    order = free[np.argsort(-units.frames[free], kind="stable")]
    for unit in order.tolist():
        deficit = targets[allowed] * total - kept[allowed] * _PERCENT
        split = int(allowed[int(np.argmax(deficit))])
        rows[unit] = split
        kept[split] += units.frames[unit]
    return rows


def _ordered_start(units: Units, targets: IntArray, allowed: IntArray, free: IntArray) -> IntArray:
    """The free units in order, cut into contiguous runs at the allowed splits' cumulative targets."""
    rows = units.pinned.copy()
    shares = targets[allowed]
    bounds = np.cumsum(shares) * int(units.frames[free].sum())
    before = np.cumsum(units.frames[free]) - units.frames[free] / 2  # each unit's midpoint
    slot = np.searchsorted(bounds, before * _PERCENT, side="right")
    rows[free] = allowed[np.minimum(slot, len(allowed) - 1)]
    return rows
