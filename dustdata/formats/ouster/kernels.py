"""Compiled loops that turn a sweep's pixel words into points: select the returns, then write them.

Everywhere else dustdata vectorizes with numpy. Here numpy costs one pass over
memory per output column: a sweep of a 32-beam dual-return sensor is 65,536
returns in and 13 columns out, and those passes, not the arithmetic, kept the
decode slower than the vendor SDK on a two-core machine. These loops read
each pixel once and write each point once (about 1.5x faster than the numpy
version, timed by hand), with bit-identical results: the same float32
operations in the same order, no fast-math.

A field is read as a spec row (:func:`field_spec`). The loops use numba;
they compile on first use (about 3 s) and are cached on disk beside this
module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.formats.ouster.profiles import PixelField


#: Columns of a field spec row: 32-bit word within the pixel, bit offset, mask, left shift.
SPEC_WORD, SPEC_BIT, SPEC_MASK, SPEC_SHIFT = range(4)
#: Rows of a return's field specs: range, reflectivity, intensity, near-infrared.
RANGE, REFLECTIVITY, INTENSITY, NEAR_IR = range(4)


def field_spec(pixel_field: PixelField) -> tuple[int, int, int, int]:
    """A field as the loops read it: 32-bit word within the pixel, bit offset, mask, left shift."""
    return pixel_field.offset // 32, pixel_field.offset % 32, pixel_field.mask, pixel_field.shift


@njit(cache=True, nogil=True, boundscheck=False)
def select_returns(
    words: npt.NDArray[np.uint32],
    pixel_word: npt.NDArray[np.intp],
    valid: npt.NDArray[np.bool_],
    spec: npt.NDArray[np.int64],
    height: int,
    selected: npt.NDArray[np.intp],
    counts: npt.NDArray[np.intp],
) -> int:
    """List the pixels whose return has a range > 0, echo by echo, in measurement order.

    ``pixel_word`` gives each pixel's first word in ``words``; columns that
    are not ``valid`` are skipped. ``selected`` needs one slot more than
    there are returns (every pixel is written, the count only advances on a
    kept one: no branch to mispredict). Returns how many were kept;
    ``counts`` receives them per echo.
    """
    echoes = spec.shape[0]
    pixels = pixel_word.shape[0]
    width = pixels // height
    kept = 0
    for echo in range(echoes):
        word, bit, mask, shift = _spec(spec, echo, RANGE)
        first = kept
        for measurement in range(width):
            if not valid[measurement]:
                continue
            for beam in range(height):
                pixel = measurement * height + beam
                selected[kept] = pixel
                kept += (((words[pixel_word[pixel] + word] >> bit) & mask) << shift) != 0
        counts[echo] = kept - first
    return kept


@njit(cache=True, nogil=True, boundscheck=False)
def fill_points(
    words: npt.NDArray[np.uint32],
    pixel_word: npt.NDArray[np.intp],
    selected: npt.NDArray[np.intp],
    counts: npt.NDArray[np.intp],
    spec: npt.NDArray[np.int64],
    height: int,
    beam_bits: int,
    geometry: npt.NDArray[np.float32],
    image_column: npt.NDArray[np.uint16],
    timestamp: npt.NDArray[np.int64],
    out_ring: npt.NDArray[np.uint16],
    out_column: npt.NDArray[np.uint16],
    out_echo: npt.NDArray[np.uint8],
    out_t_ns: npt.NDArray[np.int64],
    out_xyz: npt.NDArray[np.float32],
    out_range: npt.NDArray[np.uint32],
    out_intensity: npt.NDArray[np.float32],
    out_reflectivity: npt.NDArray[np.uint16],
    out_ambient: npt.NDArray[np.uint16],
) -> None:
    """Write one point per selected return (see :func:`select_returns`), in that order.

    ``beam_bits`` is log2(height) when the height is a power of two, else -1.

    ``geometry`` holds per pixel (one row, one cache line) the unit direction
    (per mm) and the offset (metres): xyz = range * direction + offset, in float32.
    """
    out_x, out_y, out_z = out_xyz[0], out_xyz[1], out_xyz[2]
    power_of_two = beam_bits >= 0  # always for Ouster sensors: shifts instead of divisions
    point = 0
    for echo in range(spec.shape[0]):
        # Field specs as scalars: views made inside the loop would cost more than the work.
        range_word, range_bit, range_mask, range_shift = _spec(spec, echo, RANGE)
        reflectivity_word, reflectivity_bit, reflectivity_mask, reflectivity_shift = _spec(spec, echo, REFLECTIVITY)
        intensity_word, intensity_bit, intensity_mask, intensity_shift = _spec(spec, echo, INTENSITY)
        ambient_word, ambient_bit, ambient_mask, ambient_shift = _spec(spec, echo, NEAR_IR)
        for _ in range(counts[echo]):
            pixel = selected[point]
            if power_of_two:
                measurement, beam = pixel >> beam_bits, pixel & (height - 1)
            else:
                measurement, beam = divmod(pixel, height)
            base = pixel_word[pixel]
            value = ((words[base + range_word] >> range_bit) & range_mask) << range_shift
            range_f = np.float32(value)
            ray = geometry[pixel]
            out_x[point] = range_f * ray[0] + ray[3]
            out_y[point] = range_f * ray[1] + ray[4]
            out_z[point] = range_f * ray[2] + ray[5]
            out_range[point] = value
            out_reflectivity[point] = (
                (words[base + reflectivity_word] >> reflectivity_bit) & reflectivity_mask
            ) << reflectivity_shift
            out_intensity[point] = np.float32(
                ((words[base + intensity_word] >> intensity_bit) & intensity_mask) << intensity_shift
            )
            out_ambient[point] = ((words[base + ambient_word] >> ambient_bit) & ambient_mask) << ambient_shift
            out_ring[point] = beam
            out_column[point] = image_column[pixel]
            out_t_ns[point] = timestamp[measurement]
            out_echo[point] = echo
            point += 1


@njit(inline="always")
def _spec(spec: npt.NDArray[np.int64], echo: int, row: int) -> tuple[int, np.uint32, np.uint32, np.uint32]:
    """One field's spec: word (an index), then bit offset, mask and shift as the uint32 the words are."""
    return (
        spec[echo, row, SPEC_WORD],
        np.uint32(spec[echo, row, SPEC_BIT]),
        np.uint32(spec[echo, row, SPEC_MASK]),
        np.uint32(spec[echo, row, SPEC_SHIFT]),
    )
