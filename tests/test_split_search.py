"""The exact split search against a plain enumeration: the same first best, ties and guards included."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dustdata.dataset import split_search
from dustdata.dataset.split_search import Units, scaled_targets, search

TARGETS = [(60, 20, 20), (82, 9, 9), (75, 10, 15), (80, 20, 0), (0, 50, 50), (100, 0, 0), (33.3, 33.3, 33.4)]


def plain_best(units: Units, targets: tuple[float, ...]) -> tuple[list[int], int, int, int]:
    """Every assignment in order (the first free unit most significant), scored unit by unit.

    Returns the first with the lowest (empty, cost), its score and how many assignments share it.
    """
    scaled = scaled_targets(targets)
    allowed = [split for split in range(3) if scaled[split] > 0]
    free = np.flatnonzero(units.pinned < 0)
    rows = np.tile(units.pinned, (len(allowed) ** len(free), 1))
    if len(free):
        rows[:, free] = np.asarray(list(itertools.product(allowed, repeat=len(free))), dtype=np.int64)
    cut = np.zeros(rows.shape, dtype=np.bool_)
    cut[:, 1:] = units.follows[1:] & (rows[:, 1:] != rows[:, :-1])
    dropped = np.where(cut, units.loss, 0)
    kept = np.stack([np.where(rows == split, units.frames - dropped, 0).sum(axis=1) for split in range(3)], axis=1)
    percent = 100 * 1_000_000
    cost = np.abs(kept * percent - kept.sum(axis=1, keepdims=True) * scaled).sum(axis=1)
    cost += 2 * percent * dropped.sum(axis=1)
    empty = ((kept == 0) & (scaled > 0)).sum(axis=1)
    best = int(np.lexsort((cost, empty))[0])  # stable: the first of equals
    ties = int(np.count_nonzero((empty == empty[best]) & (cost == cost[best])))
    return rows[best].tolist(), int(empty[best]), int(cost[best]), ties


def random_units(rng: np.random.Generator, count: int) -> Units:
    """Units with few distinct sizes (many ties), guards that may drop a whole unit, some pins."""
    frames = rng.choice([0, 1, 2, 3, 10, 10, 10], count)
    follows = rng.random(count) < 0.6
    loss = np.where(follows, np.minimum(rng.integers(0, 4, count), frames), 0)
    pinned = np.where(rng.random(count) < 0.15, rng.integers(0, 3, count), -1)
    return Units(frames.astype(np.int64), loss.astype(np.int64), follows, pinned.astype(np.int64))


@pytest.mark.parametrize("probe_cells", [1, 50, split_search.PROBE_CELLS])
@pytest.mark.parametrize("seed", range(4))
def test_exact_search_is_the_plain_enumerations_first_best(
    monkeypatch: pytest.MonkeyPatch, seed: int, probe_cells: int
) -> None:
    # small probes and odd chunks: bounds rule rows and columns out, blocks are cut into many chunks
    monkeypatch.setattr(split_search, "PROBE_CELLS", probe_cells)
    monkeypatch.setattr(split_search, "CHUNK_CELLS", 97)
    rng = np.random.default_rng(seed)
    tied = 0
    for case in range(24):
        units = random_units(rng, int(rng.integers(1, 11)))
        targets = TARGETS[(seed + case) % len(TARGETS)]
        row, empty, cost, ties = plain_best(units, targets)
        found = search(units, targets)
        assert found.exact
        assert (found.splits.tolist(), found.empty, found.cost) == (row, empty, cost), (units, targets)
        tied += ties > 1
    assert tied >= 5  # the tie-break was tested, not only the optimum


def test_exact_search_matches_on_a_grid_with_a_guard_at_the_middle() -> None:
    # 12 blocks of one recording: the halves meet at a guarded cut, and the default probe is small enough to prune
    frames = np.asarray([11, 10, 10, 10, 10, 9, 10, 10, 10, 10, 10, 10], dtype=np.int64)
    loss = np.asarray([0, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1, 1], dtype=np.int64)
    follows = np.arange(len(frames)) > 0
    units = Units(frames, loss, follows, np.full(len(frames), -1, dtype=np.int64))
    for targets in [(75, 10, 15), (82, 9, 9), (34, 33, 33)]:
        row, empty, cost, _ = plain_best(units, targets)
        found = search(units, targets)
        assert (found.splits.tolist(), found.empty, found.cost) == (row, empty, cost)


def test_units_that_lose_more_than_they_have_are_refused() -> None:
    with pytest.raises(ValueError, match="loss <= frames"):
        Units(
            np.asarray([5, 2], dtype=np.int64),
            np.asarray([0, 3], dtype=np.int64),
            np.asarray([False, True]),
            np.asarray([-1, -1], dtype=np.int64),
        )
    with pytest.raises(ValueError, match="loss <= frames"):
        Units.whole([3, -1])
