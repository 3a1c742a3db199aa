"""A sweep's pixel words as points, in numpy: list the returns with a range, then read only theirs.

Every pixel's range is read from one copy of the sweep's pixel words (a row
per pixel), echo by echo; the returns with a range (a third of a dusty
dual-return sweep's) are listed in measurement order, their rows gathered
once, and each point column is read or computed for those alone, written into
its slice of the output. numpy is not a compiled loop, but it needs no compiler
loaded when a command starts: the numba kernels this replaced decoded a sweep
about 1.4x faster once loaded, and took 0.5 s of CPU to import and load, more
than they saved on a recording shorter than a few minutes (docs/performance.md).
Results are bit-identical: the same float32 operations in the same order.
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


@dataclass(frozen=True)
class SweepWords:
    """One sweep's pixel words, with what the points need per pixel.

    ``pixels`` holds one row of 32-bit words per pixel, in arrival order
    (measurement id * height + beam); ``geometry`` holds per
    pixel the unit direction (per mm) and the offset (metres), xyz = range *
    direction + offset in float32; ``image_column`` the destaggered column.
    """

    pixels: npt.NDArray[np.uint32]  # (W * H, words per pixel)
    valid: npt.NDArray[np.bool_]  # (W,) columns that arrived valid
    timestamp: npt.NDArray[np.int64]  # (W,)
    height: int
    geometry: npt.NDArray[np.float32]  # (W * H, 8)
    image_column: npt.NDArray[np.uint16]  # (W * H,)


def _read(words: npt.NDArray[np.uint32], spec_row: npt.NDArray[np.int64]) -> Any:
    """One field of pixels given as rows of words, as uint32 (shifted and masked)."""
    word, bit, mask, shift = (int(value) for value in spec_row)
    column = words[:, word]
    values = column >> np.uint32(bit) if bit else column.copy()
    if bit + mask.bit_length() < 32:
        values &= np.uint32(mask)
    if shift:
        values <<= np.uint32(shift)
    return values


def _returns(sweep: SweepWords, spec: npt.NDArray[np.int64]) -> list[tuple[npt.NDArray[np.intp], Any]]:
    """Per echo: the pixels whose return has a range > 0 (in valid columns, measurement order), and those ranges."""
    every_column = bool(sweep.valid.all())
    valid_pixel = None if every_column else np.repeat(sweep.valid, sweep.height)
    found = []
    for echo in range(spec.shape[0]):
        ranges = _read(sweep.pixels, spec[echo, RANGE])
        kept = ranges != 0
        if valid_pixel is not None:
            kept &= valid_pixel
        pixels = np.flatnonzero(kept)
        found.append((pixels, ranges.take(pixels)))
    return found


def decode_points(sweep: SweepWords, spec: npt.NDArray[np.int64], dtypes: dict[str, np.dtype[Any]]) -> dict[str, Any]:
    """Every return with a range > 0 as a point, ordered by echo, then as measured (column, then beam).

    ``spec`` is (echo, range/reflectivity/intensity/near-IR, word/bit/mask/shift);
    ``dtypes`` the point columns' dtypes. Returns ring, column, echo, t_ns,
    x, y, z, range_mm, intensity, reflectivity and ambient.
    """
    found = _returns(sweep, spec)
    count = sum(len(pixels) for pixels, _ in found)
    names = ("ring", "column", "echo", "t_ns", "x", "y", "z", "range_mm", "intensity", "reflectivity", "ambient")
    points = {name: np.empty(count, dtype=dtypes[name]) for name in names}
    height = sweep.height
    beam_bits = height.bit_length() - 1 if height & (height - 1) == 0 else -1
    start = 0
    for echo, (pixels, ranges) in enumerate(found):
        part = slice(start, start + len(pixels))
        start += len(pixels)
        points["range_mm"][part] = ranges
        range_f = ranges.astype(np.float32)
        ray = sweep.geometry.take(pixels, axis=0)
        for axis, name in enumerate("xyz"):
            coordinate = points[name][part]
            np.multiply(range_f, ray[:, axis], out=coordinate)
            np.add(coordinate, ray[:, axis + 3], out=coordinate)
        words = sweep.pixels.take(pixels, axis=0)
        for name, row in _FIELD_COLUMNS:
            points[name][part] = _read(words, spec[echo, row])
        if beam_bits >= 0:  # always for Ouster sensors: shifts instead of divisions
            measurement, beam = pixels >> beam_bits, pixels & (height - 1)
        else:
            measurement, beam = np.divmod(pixels, height)
        points["ring"][part] = beam
        points["column"][part] = sweep.image_column.take(pixels)
        points["t_ns"][part] = sweep.timestamp.take(measurement)
        points["echo"][part] = echo
    return points
