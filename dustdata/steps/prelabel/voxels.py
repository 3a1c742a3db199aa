"""Integer voxel coordinates packed into one int64 key per point (the world map's cells)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: Bits per axis of a packed voxel key (keys cover +-2**20 voxels).
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)


def voxel_keys(xyz: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """Pack integer voxel coordinates into one int64 per point."""
    scaled = np.divide(xyz, voxel_m)
    cells = np.floor(scaled, out=scaled).astype(np.int64)  # in place: one temporary, not four
    cells += KEY_OFFSET
    np.clip(cells, 0, (1 << KEY_BITS) - 1, out=cells)
    keys: npt.NDArray[np.int64] = cells[:, 0] << (2 * KEY_BITS)
    keys |= cells[:, 1] << KEY_BITS
    keys |= cells[:, 2]
    return keys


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
