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


def pixel_keys(frame: Frame) -> npt.NDArray[np.int64]:
    """One int64 per point identifying its (ring, column) pixel."""
    keys: npt.NDArray[np.int64] = (frame.points["ring"].astype(np.int64) << 16) | frame.points["column"].astype(
        np.int64
    )
    return keys


def merge_echoes(frame: Frame, mode: EchoMode, tolerance_mm: float) -> Frame:
    """Keep the returns ``mode`` asks for; ``merge`` drops repeated second returns."""
    echo = frame.points["echo"]
    keep = frame.points["range_mm"] > 0
    if mode == "first":
        return frame.select(keep & (echo == 0))
    if mode == "second":
        return frame.select(keep & (echo == 1))
    if mode != "merge":
        raise ValueError(f"unknown echo mode {mode!r}")
    return frame.select(keep & ~_repeated_second_returns(frame, keep, tolerance_mm))


def _repeated_second_returns(frame: Frame, valid: npt.NDArray[np.bool_], tolerance_mm: float) -> npt.NDArray[np.bool_]:
    """Mask of valid second returns whose pixel has a valid first return at nearly the same range."""
    points = frame.points
    echo = points["echo"]
    known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    first = np.flatnonzero(valid & known & (echo == 0))
    second = np.flatnonzero(valid & known & (echo != 0))
    repeated = np.zeros(frame.n_points, dtype=bool)
    if len(first) == 0 or len(second) == 0:
        return repeated
    keys = pixel_keys(frame)
    order = np.argsort(keys[first], kind="stable")
    first_keys = keys[first][order]
    first_range = points["range_mm"][first][order].astype(np.int64)
    slot = np.searchsorted(first_keys, keys[second])
    inside = slot < len(first_keys)
    slot_clipped = np.minimum(slot, len(first_keys) - 1)
    paired = inside & (first_keys[slot_clipped] == keys[second])
    gap = np.abs(points["range_mm"][second].astype(np.int64) - first_range[slot_clipped])
    repeated[second[paired & (gap <= tolerance_mm)]] = True
    return repeated
