"""Compiled walk over a classic pcap file's records: a pointer chase, which numpy cannot vectorize.

Each record's length field says where the next record starts, so finding the
records is a chain of dependent reads; the headers found are then parsed a
window at a time with numpy (:mod:`dustdata.formats.pcap.windows`). The loop
uses numba; it compiles on first use and is cached on disk beside this module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    import numpy.typing as npt


@njit(cache=True, nogil=True, boundscheck=False)
def walk_records(
    data: npt.NDArray[np.uint8],
    start: int,
    max_bytes: int,
    limit: int,
    little_endian: bool,
    offsets: npt.NDArray[np.int64],
    heads: npt.NDArray[np.uint8],
) -> tuple[int, int]:
    """Follow classic pcap record lengths from ``start``; return (records, end of the last).

    Fills ``offsets`` with where each record starts and ``heads`` with its
    first ``heads.shape[1]`` bytes (zeros past the end of the file), while
    they are in the cache. Stops when ``offsets`` is full, ``max_bytes`` are
    behind or fewer than 16 bytes are left; the last record may run past the
    end (truncated) or
    claim more than ``limit`` bytes (corrupt): the caller checks, with the
    lengths the offsets imply.
    """
    size = data.shape[0]
    head_bytes = heads.shape[1]
    position = start
    count = 0
    while count < offsets.shape[0] and position + 16 <= size and position - start < max_bytes:
        at = position + 8
        if little_endian:
            length = (np.int64(data[at]) | (np.int64(data[at + 1]) << 8) | (np.int64(data[at + 2]) << 16)) | (
                np.int64(data[at + 3]) << 24
            )
        else:
            length = (
                (np.int64(data[at]) << 24) | (np.int64(data[at + 1]) << 16) | (np.int64(data[at + 2]) << 8)
            ) | np.int64(data[at + 3])
        offsets[count] = position
        available = min(head_bytes, size - position)
        heads[count, :available] = data[position : position + available]
        heads[count, available:] = 0
        count += 1
        position += 16 + int(length)
        if length > limit:
            break
    return count, position
