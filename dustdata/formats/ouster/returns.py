"""A sweep's pixel words as points, in numpy: list the returns with a range, then read only theirs.

Every pixel's range is read from one copy of the sweep's pixel words (a row
per pixel), echo by echo, and the returns with a range (a third of a dusty
dual-return sweep's) are kept in measurement order. Each point column is then
read or computed for those alone, written into its slice of the output: the
kept pixels' rows are gathered by index, except in an echo where nearly every
pixel has a range, whose columns are picked with the mask (x, y, z computed
for every pixel in contiguous passes first): a mask nearly all true picks
faster than an index gathers, one partly true far slower. Fields that are
whole bytes are read through a view, without shifts.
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
    from collections.abc import Sequence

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


#: An echo is picked by mask when at least this share of its pixels has a range, else by index: a mask
#: nearly all true picks faster than an index gathers, one between (a dusty sweep's third) far slower.
DENSE_SHARE = 0.9


@dataclass(frozen=True)
class SweepWords:
    """One sweep's pixel words, with what the points need per pixel.

    ``pixels`` holds one row of 32-bit words per pixel, in arrival order
    (measurement id * height + beam); ``geometry`` holds per
    pixel the unit direction (per mm) and the offset (metres), xyz = range *
    direction + offset in float32, a row each (``geometry_columns``: a column
    each); ``image_column`` the destaggered column and ``beam`` the ring of
    each pixel.
    """

    pixels: npt.NDArray[np.uint32]  # (W * H, words per pixel)
    valid: npt.NDArray[np.bool_]  # (W,) columns that arrived valid
    timestamp: npt.NDArray[np.int64]  # (W,)
    height: int
    geometry: npt.NDArray[np.float32]  # (W * H, 8): direction x, y, z, offset x, y, z, 0, 0
    geometry_columns: npt.NDArray[np.float32]  # (6, W * H): the same, a column each
    image_column: npt.NDArray[np.uint16]  # (W * H,)
    beam: npt.NDArray[np.uint16]  # (W * H,)


def _read(words: npt.NDArray[np.uint32], spec_row: Sequence[int]) -> Any:
    """One field of pixels given as rows of words: a view when it is a whole byte or two, else shifted and masked."""
    word, bit, mask, shift = spec_row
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


def _returns(
    sweep: SweepWords, spec: Sequence[Sequence[Sequence[int]]]
) -> list[tuple[npt.NDArray[np.bool_], Any, int]]:
    """Per echo: which pixels have a return with a range > 0 (in valid columns), every pixel's range, how many."""
    every_column = bool(sweep.valid.all())
    valid_pixel = None if every_column else np.repeat(sweep.valid, sweep.height)
    found = []
    for echo in range(len(spec)):
        ranges = _read(sweep.pixels, spec[echo][RANGE])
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
    specs: list[list[list[int]]] = spec.tolist()  # Python ints: read per field, per echo
    found = _returns(sweep, specs)
    count = sum(kept_count for _, _, kept_count in found)
    names = ("ring", "column", "echo", "t_ns", "x", "y", "z", "range_mm", "intensity", "reflectivity", "ambient")
    points = {name: np.empty(count, dtype=dtypes[name]) for name in names}
    start = 0
    for echo, (kept, ranges, kept_count) in enumerate(found):
        if not kept_count:  # an echo without returns (a single-return scene in a dual profile)
            continue
        part = {name: column[start : start + kept_count] for name, column in points.items()}
        start += kept_count
        if kept_count >= DENSE_SHARE * len(kept):
            _masked_echo(sweep, specs[echo], kept, ranges, part)
        else:
            _indexed_echo(sweep, specs[echo], np.flatnonzero(kept), ranges, part)
        part["echo"][:] = echo
    return points


def _indexed_echo(
    sweep: SweepWords, spec: Sequence[Sequence[int]], pixels: npt.NDArray[np.intp], ranges: Any, part: dict[str, Any]
) -> None:
    """Fill an echo's points from its kept pixels' indices: their rays and words gathered, then read."""
    kept_ranges = ranges.take(pixels)
    part["range_mm"][:] = kept_ranges
    range_f = kept_ranges.astype(np.float32)
    ray = sweep.geometry.take(pixels, axis=0)
    for axis, name in enumerate("xyz"):
        coordinate = part[name]
        np.multiply(range_f, ray[:, axis], out=coordinate)
        np.add(coordinate, ray[:, axis + 3], out=coordinate)
    words = sweep.pixels.take(pixels, axis=0)
    for name, row in _FIELD_COLUMNS:
        part[name][:] = _read(words, spec[row])
    height = sweep.height
    if height & (height - 1) == 0:  # always for Ouster sensors: shifts instead of divisions
        measurement, beam = pixels >> (height.bit_length() - 1), pixels & (height - 1)
    else:
        measurement, beam = np.divmod(pixels, height)
    part["ring"][:] = beam
    part["column"][:] = sweep.image_column.take(pixels)
    part["t_ns"][:] = sweep.timestamp.take(measurement)


def _masked_echo(
    sweep: SweepWords, spec: Sequence[Sequence[int]], kept: npt.NDArray[np.bool_], ranges: Any, part: dict[str, Any]
) -> None:
    """Fill an echo's points with the mask of its kept pixels, nearly all of them (:data:`DENSE_SHARE`).

    A mask nearly all true picks quickly, and needs no index: the kept
    pixels' words are picked in one pass (a pixel's words as one item), x, y
    and z computed for every pixel in contiguous passes and then picked.
    """
    pixels = np.ascontiguousarray(sweep.pixels)
    words_per_pixel = pixels.shape[1]
    rows = pixels.view(np.dtype((np.void, 4 * words_per_pixel))).reshape(-1)
    words = rows[kept].view(np.uint32).reshape(len(part["x"]), words_per_pixel)
    part["range_mm"][:] = _read(words, spec[RANGE])
    range_f = ranges.astype(np.float32)
    coordinate = np.empty(len(range_f), dtype=np.float32)
    for axis, name in enumerate("xyz"):
        np.multiply(range_f, sweep.geometry_columns[axis], out=coordinate)
        np.add(coordinate, sweep.geometry_columns[axis + 3], out=coordinate)
        part[name][:] = coordinate[kept]
    for name, row in _FIELD_COLUMNS:
        part[name][:] = _read(words, spec[row])
    part["ring"][:] = sweep.beam[kept]
    part["column"][:] = sweep.image_column[kept]
    # Points are in pixel order, so measurement by measurement: each one's time, once per point of it.
    part["t_ns"][:] = np.repeat(sweep.timestamp, _points_per_measurement(kept, sweep.height))


def _points_per_measurement(kept: npt.NDArray[np.bool_], height: int) -> npt.NDArray[np.intp]:
    """How many of each measurement's ``height`` pixels are kept, counted from the few that are not.

    A dense echo drops a pixel in a hundred: counting those (their measurement by a shift)
    reads the mask once, where a sum per measurement converts every pixel.
    """
    measurements = len(kept) // height
    dropped = np.flatnonzero(~kept)
    measurement = dropped >> (height.bit_length() - 1) if height & (height - 1) == 0 else dropped // height
    per_measurement: npt.NDArray[np.intp] = height - np.bincount(measurement, minlength=measurements)
    return per_measurement
