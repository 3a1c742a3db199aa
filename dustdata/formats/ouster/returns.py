"""A sweep's pixel words as points, in numpy: list the returns with a range, then read only theirs.

Every pixel's range is read from one copy of the sweep's pixel words (a row
per pixel), echo by echo, and the returns with a range (a third of a dusty
dual-return sweep's) are kept in measurement order. Each point column is then
read or computed for those alone, written into its slice of the output: for
an echo where most pixels have a range, a column is computed for every pixel
in one contiguous pass and the kept ones picked with the mask (cheaper than
gathering their rows); for a sparse echo the kept pixels' rows are gathered
first. Fields that are whole bytes are read through a view, without shifts.
numpy is not a compiled loop, but it needs no compiler loaded when a command
starts: the numba kernels this replaced decoded a sweep about 1.4x faster once
loaded, and took 0.5 s of CPU to import and load, more than they saved on a
recording shorter than a few minutes (docs/performance.md). Results are
bit-identical: the same float32 operations in the same order, whichever way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.formats.ouster.profiles import PixelField


#: Columns of a field spec row: 32-bit word within the pixel, bit offset, mask, left shift.
SPEC_WORD, SPEC_BIT, SPEC_MASK, SPEC_SHIFT = range(4)
#: Rows of a return's field specs: range, reflectivity, intensity, near-infrared.
RANGE, REFLECTIVITY, INTENSITY, NEAR_IR = range(4)
#: Point columns read from a return's pixel, by spec row.
_FIELD_COLUMNS = (("reflectivity", REFLECTIVITY), ("intensity", INTENSITY), ("ambient", NEAR_IR))


def field_spec(pixel_field: PixelField) -> tuple[int, int, int, int]:
    """A field as the decoder reads it: 32-bit word within the pixel, bit offset, mask, left shift."""
    return pixel_field.offset // 32, pixel_field.offset % 32, pixel_field.mask, pixel_field.shift


#: An echo is decoded pixel by pixel, then masked, when at least this share of its pixels has a range.
DENSE_SHARE = 0.25


@dataclass(frozen=True)
class SweepWords:
    """One sweep's pixel words, with what the points need per pixel.

    ``pixels`` holds one row of 32-bit words per pixel, in arrival order
    (measurement id * height + beam); ``geometry`` holds per
    pixel the unit direction (per mm) and the offset (metres), xyz = range *
    direction + offset in float32, a row each; ``image_column`` the
    destaggered column and ``beam`` the ring of each pixel.
    """

    pixels: npt.NDArray[np.uint32]  # (W * H, words per pixel)
    valid: npt.NDArray[np.bool_]  # (W,) columns that arrived valid
    timestamp: npt.NDArray[np.int64]  # (W,)
    height: int
    geometry: npt.NDArray[np.float32]  # (6, W * H): direction x, y, z, offset x, y, z
    image_column: npt.NDArray[np.uint16]  # (W * H,)
    beam: npt.NDArray[np.uint16]  # (W * H,)


def _read(words: npt.NDArray[np.uint32], spec_row: npt.NDArray[np.int64]) -> Any:
    """One field of pixels given as rows of words: a view when it is a whole byte or two, else shifted and masked."""
    word, bit, mask, shift = (int(value) for value in spec_row)
    if _whole_bytes(words, bit, mask, shift):
        # Little-endian words: the field's bytes start bit // 8 into its word.
        field_bytes = words.view(np.uint8)[:, 4 * word + bit // 8 :]
        return field_bytes[:, 0] if mask == 0xFF else field_bytes[:, :2].view("<u2")[:, 0]
    column = words[:, word]
    values = column >> np.uint32(bit) if bit else column.copy()
    if bit + mask.bit_length() < 32:
        values &= np.uint32(mask)
    if shift:
        values <<= np.uint32(shift)
    return values


def _whole_bytes(words: npt.NDArray[np.uint32], bit: int, mask: int, shift: int) -> bool:
    """Whether a field is one or two whole bytes of little-endian words laid out row by row."""
    aligned = not shift and bit % 8 == 0 and mask in (0xFF, 0xFFFF) and bit + mask.bit_length() <= 32
    return aligned and words.dtype == np.dtype("<u4") and words.strides[-1] == words.itemsize


def _returns(sweep: SweepWords, spec: npt.NDArray[np.int64]) -> list[tuple[npt.NDArray[np.bool_], Any, int]]:
    """Per echo: which pixels have a return with a range > 0 (in valid columns), every pixel's range, how many."""
    every_column = bool(sweep.valid.all())
    valid_pixel = None if every_column else np.repeat(sweep.valid, sweep.height)
    found = []
    for echo in range(spec.shape[0]):
        ranges = _read(sweep.pixels, spec[echo, RANGE])
        kept = ranges != 0
        if valid_pixel is not None:
            kept &= valid_pixel
        found.append((kept, ranges, int(np.count_nonzero(kept))))
    return found


def decode_points(sweep: SweepWords, spec: npt.NDArray[np.int64], dtypes: dict[str, np.dtype[Any]]) -> dict[str, Any]:
    """Every return with a range > 0 as a point, ordered by echo, then as measured (column, then beam).

    ``spec`` is (echo, range/reflectivity/intensity/near-IR, word/bit/mask/shift);
    ``dtypes`` the point columns' dtypes. Returns ring, column, echo, t_ns,
    x, y, z, range_mm, intensity, reflectivity and ambient.
    """
    found = _returns(sweep, spec)
    count = sum(kept_count for _, _, kept_count in found)
    names = ("ring", "column", "echo", "t_ns", "x", "y", "z", "range_mm", "intensity", "reflectivity", "ambient")
    points = {name: np.empty(count, dtype=dtypes[name]) for name in names}
    pixels = np.ascontiguousarray(sweep.pixels)
    words_per_pixel = pixels.shape[1]
    # A pixel's words as one item, so that the kept pixels' rows are picked in one pass.
    pixel_rows = pixels.view(np.dtype((np.void, 4 * words_per_pixel))).reshape(-1)
    column_starts = np.arange(0, len(pixel_rows), sweep.height)
    start = 0
    for echo, (kept, ranges, kept_count) in enumerate(found):
        part = {name: column[start : start + kept_count] for name, column in points.items()}
        start += kept_count
        # Most pixels kept: picked with the mask (one pass each, no index); few: by their indices.
        dense = kept_count >= DENSE_SHARE * len(kept)
        pick = kept if dense else np.flatnonzero(kept)
        words = pixel_rows[pick].view(np.uint32).reshape(kept_count, words_per_pixel)
        kept_ranges = _read(words, spec[echo, RANGE])
        part["range_mm"][:] = kept_ranges
        _coordinates(sweep.geometry, pick, ranges if dense else None, kept_ranges, part)
        for name, row in _FIELD_COLUMNS:
            part[name][:] = _read(words, spec[echo, row])
        part["ring"][:] = sweep.beam[pick]
        part["column"][:] = sweep.image_column[pick]
        if dense:  # points are in pixel order: each measurement's time, once per point of it
            part["t_ns"][:] = np.repeat(sweep.timestamp, np.add.reduceat(kept, column_starts, dtype=np.intp))
        else:
            part["t_ns"][:] = sweep.timestamp[pick // sweep.height]
        part["echo"][:] = echo
    return points


def _coordinates(
    geometry: npt.NDArray[np.float32],
    pick: npt.NDArray[np.bool_] | npt.NDArray[np.intp],
    ranges: Any,
    kept_ranges: Any,
    part: dict[str, Any],
) -> None:
    """x, y, z of an echo's kept returns: range * direction + offset, in float32.

    With every pixel's ``ranges`` (most kept), computed for every pixel in
    contiguous passes and the kept ones then picked; without, for the kept
    pixels' rays alone. The same float32 operations either way.
    """
    if ranges is not None:
        range_f = ranges.astype(np.float32)
        coordinate = np.empty(len(range_f), dtype=np.float32)
        for axis, name in enumerate("xyz"):
            np.multiply(range_f, geometry[axis], out=coordinate)
            np.add(coordinate, geometry[axis + 3], out=coordinate)
            part[name][:] = coordinate[pick]
        return
    range_f = kept_ranges.astype(np.float32)
    for axis, name in enumerate("xyz"):
        coordinate = part[name]
        np.multiply(range_f, geometry[axis][pick], out=coordinate)
        np.add(coordinate, geometry[axis + 3][pick], out=coordinate)
