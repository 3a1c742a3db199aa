"""Integer voxel coordinates packed into one int64 key per point (the world map's cells)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: Bits per axis of a packed voxel key (keys cover +-2**20 voxels).
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)


#: One field of a packed key.
_FIELD = (1 << KEY_BITS) - 1
#: A :class:`CellIndex` is dense while its grid has at most this many columns (and slots) a key, plus ``_DENSE_BASE``.
_DENSE_PER_KEY = 16
_DENSE_BASE = 1 << 16


def voxel_cells(xyz: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """Integer voxel coordinates (n, 3) of the points, offset and clipped to a key's fields."""
    scaled = np.divide(xyz, voxel_m)
    cells = np.floor(scaled, out=scaled).astype(np.int64)  # in place: one temporary, not four
    cells += KEY_OFFSET
    np.clip(cells, 0, _FIELD, out=cells)
    return cells


def voxel_keys(xyz: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """Pack integer voxel coordinates into one int64 per point."""
    return pack_cells(voxel_cells(xyz, voxel_m))


def pack_cells(cells: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """One key per row of :func:`voxel_cells`."""
    keys: npt.NDArray[np.int64] = cells[:, 0] << (2 * KEY_BITS)
    keys |= cells[:, 1] << KEY_BITS
    keys |= cells[:, 2]
    return keys


def key_cells(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The rows of :func:`voxel_cells` a key packs; any int64 (a wrapped neighbour key too) has one."""
    return np.stack([keys >> (2 * KEY_BITS), (keys >> KEY_BITS) & _FIELD, keys & _FIELD], axis=1)


def neighbour_keys(keys: npt.NDArray[np.int64], offset: tuple[int, int, int]) -> npt.NDArray[np.int64]:
    """Keys of the voxels ``offset`` (cells along x, y, z) away (fields wrap at the key range's edge)."""
    step = (offset[0] << (2 * KEY_BITS)) + (offset[1] << KEY_BITS) + offset[2]
    shifted: npt.NDArray[np.int64] = keys + np.int64(step)
    return shifted


def reduce_voxels(
    keys: npt.NDArray[np.int64], sums: npt.NDArray[np.float64], counts: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Per unique key: the sum of the (n, 3) ``sums`` and of ``counts`` (voxel centroids are sums / counts)."""
    unique, inverse = np.unique(keys, return_inverse=True)
    reduced: npt.NDArray[np.float64] = np.stack(
        [np.bincount(inverse, weights=sums[:, axis], minlength=len(unique)) for axis in range(3)], axis=1
    )
    summed: npt.NDArray[np.int64] = np.bincount(inverse, weights=counts, minlength=len(unique)).astype(np.int64)
    return unique, reduced, summed


def find_keys(
    sorted_keys: npt.NDArray[np.int64], keys: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """Slot of each of ``keys`` in ``sorted_keys`` and whether it is there (a slot is valid only where found)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=np.intp), np.zeros(len(keys), dtype=bool)
    slot = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    found: npt.NDArray[np.bool_] = sorted_keys[slot] == keys
    return slot, found


@dataclass(frozen=True, slots=True)
class CellIndex:
    """Where each of a set of sorted keys is, by table look-up: :func:`find_keys` without the binary search.

    A dense grid over the keys' (x, y) columns, with a border of empty columns,
    numbers the occupied columns; each occupied column has a dense run of
    slots from its lowest z to its highest (-1 where no key is). A look-up is
    a handful of gathers from arrays that fit in cache, not the ~17 probes
    into the keys a search makes per point. Keys too scattered for a compact
    grid (more than ``_DENSE_PER_KEY`` columns or slots a key) are searched.
    """

    sorted_keys: npt.NDArray[np.int64]
    origin: tuple[int, int] = (0, 0)
    width: int = 1
    columns: npt.NDArray[np.int32] | None = None
    lowest: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    heights: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    starts: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    slots: npt.NDArray[np.intp] = field(default_factory=lambda: np.full(1, -1, dtype=np.intp))

    @classmethod
    def build(cls, sorted_keys: npt.NDArray[np.int64]) -> CellIndex:
        """Index sorted unique keys (sorted by x, then y, then z: each column is a run)."""
        cells = key_cells(sorted_keys)
        if len(cells) == 0:
            return cls(sorted_keys)
        low = cells[:, :2].min(axis=0) - 1  # a border of empty columns on every side
        size = cells[:, :2].max(axis=0) - low + 2
        limit = _DENSE_PER_KEY * len(cells) + _DENSE_BASE
        if size[0] * size[1] > limit:
            return cls(sorted_keys)
        column = (cells[:, 0] - low[0]) * size[1] + (cells[:, 1] - low[1])
        first = np.flatnonzero(np.diff(column, prepend=-1) != 0)
        last = np.append(first[1:], len(column)) - 1
        heights = np.concatenate([[0], cells[last, 2] - cells[first, 2] + 1]).astype(np.int64)
        if heights.sum() > limit:
            return cls(sorted_keys)
        columns = np.zeros(int(size[0] * size[1]), dtype=np.int32)  # 0: the empty column
        columns[column[first]] = np.arange(1, len(first) + 1, dtype=np.int32)
        lowest = np.concatenate([[0], cells[first, 2]]).astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(heights)[:-1]]).astype(np.int64)
        slots = np.full(int(heights.sum()) + 1, -1, dtype=np.intp)  # the last: where misses look
        run = np.repeat(np.arange(1, len(first) + 1), last - first + 1)
        slots[starts[run] + cells[:, 2] - lowest[run]] = np.arange(len(cells), dtype=np.intp)
        return cls(sorted_keys, (int(low[0]), int(low[1])), int(size[1]), columns, lowest, heights, starts, slots)

    def find(self, cells: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        """:func:`find_keys` of ``pack_cells(cells)``: rows of :func:`voxel_cells` or :func:`key_cells` (y, z in range).

        A slot is 0 where not found.
        """
        if self.columns is None:
            searched, hit = find_keys(self.sorted_keys, pack_cells(cells))
            searched[~hit] = 0
            return searched, hit
        rows = self.columns.size // self.width
        x = np.clip(cells[:, 0] - self.origin[0], 0, rows - 1)  # outside: the border, empty columns
        y = np.clip(cells[:, 1] - self.origin[1], 0, self.width - 1)
        x *= self.width
        x += y
        column = self.columns.take(x)
        z = cells[:, 2] - self.lowest.take(column)
        inside = z.view(np.uint64) < self.heights.take(column).view(np.uint64)  # 0 <= z < height
        z += self.starts.take(column)
        z[~inside] = len(self.slots) - 1
        slot: npt.NDArray[np.intp] = self.slots.take(z)
        found: npt.NDArray[np.bool_] = slot >= 0
        np.maximum(slot, 0, out=slot)
        return slot, found
