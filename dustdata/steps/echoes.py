"""Multi-echo merging: which returns of a dual-return sweep become points.

A dual-return sensor reports up to two returns per pixel. When the pixel hit
one surface only, the second return often repeats the first; keeping both
would double-count that surface, so ``merge`` drops a second return within
``tolerance_mm`` of the first return at the same (ring, column). Zero ranges
(no return) are never points. Points without a known pixel cannot be paired
and are kept.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np

from dustdata.frame import UNKNOWN_INDEX

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame

EchoMode = Literal["first", "second", "merge"]
#: Pixel images up to this many pixels per point of the frame pair returns by position, not by sorting.
IMAGE_PIXELS_PER_POINT = 4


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
        keep &= ~_repeated_second_returns(frame, keep, tolerance_mm)
    else:
        raise ValueError(f"unknown echo mode {mode!r}")
    return keep


def _repeated_second_returns(frame: Frame, valid: npt.NDArray[np.bool_], tolerance_mm: float) -> npt.NDArray[np.bool_]:
    """Mask of valid second returns whose pixel has a valid first return at nearly the same range.

    A second return is compared with the first of the valid first returns at its pixel.
    """
    points = frame.points
    echo = points["echo"]
    known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    first = np.flatnonzero(valid & known & (echo == 0))
    second = np.flatnonzero(valid & known & (echo != 0))
    repeated = np.zeros(frame.n_points, dtype=bool)
    if len(first) == 0 or len(second) == 0:
        return repeated
    paired_first = _first_return_at_pixel(points["ring"], points["column"], first, second)
    paired = paired_first >= 0
    gap = np.abs(
        points["range_mm"][second[paired]].astype(np.int64) - points["range_mm"][paired_first[paired]].astype(np.int64)
    )
    repeated[second[paired][gap <= tolerance_mm]] = True
    return repeated


def _first_return_at_pixel(
    ring: npt.NDArray[np.uint16],
    column: npt.NDArray[np.uint16],
    first: npt.NDArray[np.intp],
    second: npt.NDArray[np.intp],
) -> npt.NDArray[np.intp]:
    """For each of the ``second`` returns, the earliest of the ``first`` returns at its pixel (-1: none).

    An image of the pixels when it is small (an organized sweep: rings x columns) and
    no pixel has two first returns; otherwise sorted pixel keys.
    """
    width = int(column[first].max()) + 1
    pixels = (int(ring[first].max()) + 1) * width
    if pixels <= IMAGE_PIXELS_PER_POINT * len(ring) + (1 << 16):
        first_pixel = ring[first].astype(np.intp) * width + column[first]
        image = np.full(pixels, -1, dtype=np.intp)
        image[first_pixel] = first
        if np.array_equal(image[first_pixel], first):  # one first return per pixel
            second_ring, second_column = ring[second].astype(np.intp), column[second].astype(np.intp)
            inside = (second_ring * width + second_column < pixels) & (second_column < width)
            found = np.full(len(second), -1, dtype=np.intp)
            found[inside] = image[second_ring[inside] * width + second_column[inside]]
            return found
    keys = (ring.astype(np.int64) << 16) | column.astype(np.int64)
    order = np.argsort(keys[first], kind="stable")
    first_keys = keys[first][order]
    slot = np.minimum(np.searchsorted(first_keys, keys[second]), len(first_keys) - 1)
    matched: npt.NDArray[np.intp] = first[order][slot]
    matched[first_keys[slot] != keys[second]] = -1
    return matched
