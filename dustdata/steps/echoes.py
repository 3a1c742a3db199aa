"""Multi-echo merging: which returns of a dual-return sweep become points.

A dual-return sensor reports up to two returns per pixel. When the pixel hit
one surface only, the second return often repeats the first; keeping both
would double-count that surface, so ``merge`` drops a second return within
``tolerance_mm`` of the first return at the same (ring, column). Zero ranges
(no return) are never points. Points without a known pixel cannot be paired
and are kept.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dustdata.frame import UNKNOWN_INDEX

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame

EchoMode = Literal["first", "second", "merge"]
#: Pixel images up to this many pixels per point of the frame pair returns by position, not by sorting.
IMAGE_PIXELS_PER_POINT = 4
_INT32_MAX = int(np.iinfo(np.int32).max)


def pixel_keys(frame: Frame) -> npt.NDArray[np.int64]:
    """One int64 per point identifying its (ring, column) pixel."""
    keys: npt.NDArray[np.int64] = (frame.points["ring"].astype(np.int64) << 16) | frame.points["column"].astype(
        np.int64
    )
    return keys


def merge_echoes(frame: Frame, mode: EchoMode, tolerance_mm: float) -> Frame:
    """Keep the returns ``mode`` asks for; ``merge`` drops repeated second returns."""
    return frame.select(echo_mask(frame, mode, tolerance_mm))


def echo_mask(frame: Frame, mode: EchoMode, tolerance_mm: float) -> npt.NDArray[np.bool_]:
    """True for the returns :func:`merge_echoes` keeps (to combine with other masks into one copy)."""
    echo: npt.NDArray[np.uint8] = frame.points["echo"]
    keep: npt.NDArray[np.bool_] = frame.points["range_mm"] > 0
    if mode == "first":
        keep &= echo == 0
    elif mode == "second":
        keep &= echo == 1
    elif mode == "merge":
        keep[_repeated_second_returns(frame, keep, tolerance_mm)] = False
    else:
        raise ValueError(f"unknown echo mode {mode!r}")
    return keep


def _repeated_second_returns(frame: Frame, valid: npt.NDArray[np.bool_], tolerance_mm: float) -> npt.NDArray[np.intp]:
    """Indices of valid second returns whose pixel has a valid first return at nearly the same range.

    A second return is compared with the first of the valid first returns at its pixel.
    Second returns (a few per cent of a sweep's points) are found first, so a frame
    without any costs two passes; the first returns, decoded as one block, are
    read through a slice instead of gathered. First returns without a pixel need
    not be left out: they share no pixel with a second return that has one.
    """
    points = frame.points
    ring, column, echo = points["ring"], points["column"], points["echo"]
    second, first_block = _second_returns(echo, valid)
    second = second[(ring[second] != UNKNOWN_INDEX) & (column[second] != UNKNOWN_INDEX)]
    if len(second) == 0:
        return np.empty(0, dtype=np.intp)
    first = _taken(valid & (echo == 0)) if first_block is None else first_block
    if isinstance(first, slice) and first.start == first.stop:
        return np.empty(0, dtype=np.intp)
    paired_first = _first_return_at_pixel(ring, column, first, second)
    paired = paired_first >= 0
    range_mm = points["range_mm"]
    gap = np.abs(range_mm[second[paired]].astype(np.int64) - range_mm[paired_first[paired]].astype(np.int64))
    repeated: npt.NDArray[np.intp] = second[paired][gap <= tolerance_mm]
    return repeated


def _second_returns(
    echo: npt.NDArray[np.uint8], valid: npt.NDArray[np.bool_]
) -> tuple[npt.NDArray[np.intp], slice | None]:
    """The valid second returns' indices, and the valid first returns as a slice when that is known at once.

    Every point of a decoded sweep has a range (``valid`` all true) and its second returns
    follow its first ones: the first returns are then the block before the second
    returns, known from where those start, without combining masks over every point.
    """
    if not valid.all():
        return np.flatnonzero(valid & (echo != 0)), None
    second = np.flatnonzero(echo != 0)  # nonzero of a bool mask: several times faster than of uint8
    first_count = len(echo) - len(second)
    # sorted and distinct, the second returns are the last len(second) points exactly when the first is there
    after_first = not len(second) or int(second[0]) == first_count
    return second, slice(0, first_count) if after_first else None


def _taken(mask: npt.NDArray[np.bool_]) -> slice | npt.NDArray[np.intp]:
    """How to take the items where ``mask`` is true: a slice when they are one block, else their indices."""
    count = int(np.count_nonzero(mask))
    start = int(np.argmax(mask)) if count else 0
    if mask[start : start + count].all():
        return slice(start, start + count)
    return np.flatnonzero(mask)


def _index_of(taken: slice | npt.NDArray[np.intp], positions: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
    """The indices of the items at ``positions`` among those ``taken``."""
    if isinstance(taken, slice):
        shifted: npt.NDArray[np.intp] = positions + taken.start
        return shifted
    return taken[positions]


def _first_return_at_pixel(
    ring: npt.NDArray[np.uint16],
    column: npt.NDArray[np.uint16],
    first: slice | npt.NDArray[np.intp],
    second: npt.NDArray[np.intp],
) -> npt.NDArray[np.intp]:
    """For each of the ``second`` returns, the earliest of the ``first`` returns at its pixel (-1: none).

    ``first``: how to take the first returns (:func:`_taken`), none missing.
    When the image of the pixels is small (an organized sweep: rings x columns),
    the second returns' pixels are marked in it and only the first returns on a
    marked pixel are paired (a gather per first return, where writing every
    first return into the image cost several times that); otherwise sorted pixel keys.
    """
    ring_first, column_first = ring[first], column[first]
    width = int(column_first.max()) + 1
    pixels = (int(ring_first.max()) + 1) * width
    if pixels > min(IMAGE_PIXELS_PER_POINT * len(ring) + (1 << 16), _INT32_MAX):
        return _first_return_by_key(ring, column, first, second)
    second_ring, second_column = ring[second].astype(np.intp), column[second].astype(np.intp)
    second_pixel = second_ring * width + second_column
    inside = (second_pixel < pixels) & (second_column < width)
    wanted = np.zeros(pixels, dtype=bool)
    wanted[second_pixel[inside]] = True
    first_pixel = _pixels(ring_first, column_first, width, pixels)
    candidate = np.flatnonzero(wanted.take(first_pixel))
    candidate_pixel: npt.NDArray[Any] = first_pixel[candidate]
    candidate_index = _index_of(first, candidate)
    image = np.full(pixels, -1, dtype=np.intp)
    image[candidate_pixel] = candidate_index
    if not np.array_equal(image[candidate_pixel], candidate_index):  # a pixel with two first returns
        # The earliest of each pixel: np.unique gives each value's first occurrence.
        candidate_pixel, earliest = np.unique(candidate_pixel, return_index=True)
        image[candidate_pixel] = candidate_index[earliest]
    found = np.full(len(second), -1, dtype=np.intp)
    found[inside] = image[second_pixel[inside]]
    return found


def _pixels(
    ring: npt.NDArray[np.uint16], column: npt.NDArray[np.uint16], width: int, pixels: int
) -> npt.NDArray[np.uint16] | npt.NDArray[np.intp]:
    """``ring * width + column``, in uint16 when every pixel below ``pixels`` fits (a quarter of intp's bytes)."""
    if pixels <= 1 << 16 and width < 1 << 16:
        small: npt.NDArray[np.uint16] = np.multiply(ring, np.uint16(width), dtype=np.uint16)
        small += column
        return small
    wide: npt.NDArray[np.intp] = ring.astype(np.intp)
    wide *= width
    wide += column
    return wide


def _first_return_by_key(
    ring: npt.NDArray[np.uint16],
    column: npt.NDArray[np.uint16],
    first: slice | npt.NDArray[np.intp],
    second: npt.NDArray[np.intp],
) -> npt.NDArray[np.intp]:
    """:func:`_first_return_at_pixel` by sorted pixel keys (for pixel spaces too large for an image)."""
    keys = (ring.astype(np.int64) << 16) | column.astype(np.int64)
    first_keys = keys[first]
    order = np.argsort(first_keys, kind="stable")
    first_keys = first_keys[order]
    slot = np.minimum(np.searchsorted(first_keys, keys[second]), len(first_keys) - 1)
    matched = _index_of(first, order[slot])
    matched[first_keys[slot] != keys[second]] = -1
    return matched
