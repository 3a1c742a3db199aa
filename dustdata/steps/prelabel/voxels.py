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
    return _scaled_cells(np.divide(xyz, voxel_m))


def axes_cells(axes: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """:func:`voxel_cells` of points given axis by axis (3, n), likewise axis by axis: its transpose, the same bits.

    Each axis a contiguous row: packing and looking cells up then reads
    contiguous memory, not every third element of (n, 3) rows.
    """
    return _scaled_cells(np.divide(axes, voxel_m))


def axis_cells(values: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """One column of :func:`voxel_cells` (the same bits), computed in ``values`` (overwritten: a scratch array)."""
    values /= voxel_m
    return _scaled_cells(values)


def _scaled_cells(scaled: npt.NDArray[np.float64]) -> npt.NDArray[np.int64]:
    """Coordinates in voxel lengths (overwritten) as cells, offset and clipped to a key's fields."""
    cells = np.floor(scaled, out=scaled).astype(np.int64)  # in place: one temporary, not four
    cells += KEY_OFFSET
    np.maximum(cells, 0, out=cells)  # not ``np.clip``: its checks cost more than the two passes
    np.minimum(cells, _FIELD, out=cells)
    return cells


def voxel_keys(xyz: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """Pack integer voxel coordinates into one int64 per point."""
    return pack_cells(voxel_cells(xyz, voxel_m))


def pack_cells(cells: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """One key per row of :func:`voxel_cells`."""
    return _packed(cells[:, 0], cells[:, 1], cells[:, 2])


def pack_axes(cells: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """One key per column of :func:`axes_cells` (cells axis by axis, (3, n))."""
    return _packed(cells[0], cells[1], cells[2])


def _packed(x: npt.NDArray[np.int64], y: npt.NDArray[np.int64], z: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The keys of the cells whose coordinates along x, y and z are ``x``, ``y`` and ``z``."""
    keys: npt.NDArray[np.int64] = x << (2 * KEY_BITS)
    keys |= y << KEY_BITS
    keys |= z
    return keys


def key_axes(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The cells the keys pack, axis by axis (3, n); any int64 (a wrapped neighbour key too) has one.

    Row by row: a (n, 3) broadcast of the shifts and masks runs numpy's
    inner loop three elements at a time, about 15x slower.
    """
    cells = np.empty((3, len(keys)), dtype=np.int64)
    np.right_shift(keys, 2 * KEY_BITS, out=cells[0])  # x keeps the bits above (no mask)
    np.right_shift(keys, KEY_BITS, out=cells[1])
    cells[1] &= _FIELD
    np.bitwise_and(keys, _FIELD, out=cells[2])
    return cells


def neighbour_keys(keys: npt.NDArray[np.int64], offset: tuple[int, int, int]) -> npt.NDArray[np.int64]:
    """Keys of the voxels ``offset`` (cells along x, y, z) away (fields wrap at the key range's edge)."""
    step = (offset[0] << (2 * KEY_BITS)) + (offset[1] << KEY_BITS) + offset[2]
    shifted: npt.NDArray[np.int64] = keys + np.int64(step)
    return shifted


def sorted_unique(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """``np.unique(keys)`` by a sort: several times faster than its hash table on a map's millions of keys."""
    ordered = np.sort(keys)
    if len(ordered) == 0:
        return ordered
    distinct: npt.NDArray[np.int64] = ordered[np.concatenate([[True], ordered[1:] != ordered[:-1]])]
    return distinct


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

    A dense grid over the keys' (x, y) columns gives each column the start of
    a dense run of slots, one per z from the column's lowest key to its
    highest; the slot's key tells whether the look-up found it (a miss lands
    on some other key). Three gathers from arrays that fit in cache, not the
    ~17 probes into the keys a search makes per point. Keys too scattered for
    a compact grid (more than ``_DENSE_PER_KEY`` columns or slots a key) are
    searched.
    """

    sorted_keys: npt.NDArray[np.int64]
    origin: tuple[int, int] = (0, 0)
    shape: tuple[int, int] = (1, 1)
    #: Per (x, y) column, the index into ``slots`` of z = 0 (its run's start less its lowest z).
    bases: npt.NDArray[np.int32] | None = None
    slots: npt.NDArray[np.intp] = field(default_factory=lambda: np.zeros(1, dtype=np.intp))

    @classmethod
    def build(cls, sorted_keys: npt.NDArray[np.int64]) -> CellIndex:
        """Index sorted unique keys (sorted by x, then y, then z: each column is a run)."""
        if len(sorted_keys) == 0:
            return cls(sorted_keys)
        x, y, z = key_axes(sorted_keys)
        low = (int(x.min()), int(y.min()))
        size = (int(x.max()) - low[0] + 1, int(y.max()) - low[1] + 1)
        limit = _DENSE_PER_KEY * len(sorted_keys) + _DENSE_BASE
        if size[0] * size[1] > limit:
            return cls(sorted_keys)
        column = x - low[0]
        column *= size[1]
        column += y
        column -= low[1]
        first = np.flatnonzero(np.diff(column, prepend=-1) != 0)
        last = np.append(first[1:], len(column)) - 1
        heights = z[last] - z[first] + 1
        if heights.sum() > limit:
            return cls(sorted_keys)
        starts = np.cumsum(heights) - heights
        bases = np.zeros(size[0] * size[1], dtype=np.int32)
        bases[column[first]] = starts - z[first]
        slots = np.zeros(int(heights.sum()), dtype=np.intp)  # gaps: any key (not the one looked for)
        run = np.repeat(np.arange(len(first)), last - first + 1)
        slots[bases[column[first]][run] + z] = np.arange(len(sorted_keys), dtype=np.intp)
        return cls(sorted_keys, low, size, bases, slots)

    def find_packed(self, keys: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        """:func:`find_keys` of ``keys`` (any int64, wrapped neighbour keys too)."""
        x, y, z = key_axes(keys)
        return self._found(x, y, z, keys)

    def find(self, cells: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        """:func:`find_keys` of ``pack_axes(cells)``: cells axis by axis (3, n), as :func:`axes_cells` gives them."""
        return self._found(cells[0], cells[1], cells[2], pack_axes(cells))

    def _found(
        self,
        x_cells: npt.NDArray[np.int64],
        y_cells: npt.NDArray[np.int64],
        z_cells: npt.NDArray[np.int64],
        keys: npt.NDArray[np.int64],
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        """:func:`find_keys` of ``keys``, the keys of the cells ``(x_cells, y_cells, z_cells)``."""
        if self.bases is None:
            return find_keys(self.sorted_keys, keys)
        # outside the grid: a column on its edge, outside the slots: the last (neither holds the key looked for);
        # one unsigned minimum clips both ends (a negative offset is a huge unsigned one)
        x = np.subtract(x_cells, self.origin[0], dtype=np.int64)
        _clip_below(x, self.shape[0])
        y = np.subtract(y_cells, self.origin[1], dtype=np.int64)
        _clip_below(y, self.shape[1])
        x *= self.shape[1]
        x += y
        at = np.add(self.bases.take(x), z_cells, dtype=np.int64)
        _clip_below(at, len(self.slots))
        slot: npt.NDArray[np.intp] = self.slots.take(at)
        found: npt.NDArray[np.bool_] = self.sorted_keys.take(slot) == keys
        return slot, found


def _clip_below(values: npt.NDArray[np.int64], size: int) -> None:
    """Clip int64 ``values`` into ``[0, size)`` in place: negative ones to ``size - 1`` (any slot will do)."""
    unsigned = values.view(np.uint64)
    np.minimum(unsigned, np.uint64(size - 1), out=unsigned)
