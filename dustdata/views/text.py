"""Text lines ``x y z r g b`` (S3DIS), formatted by a compiled loop.

Text exports write tens of bytes per point; ``numpy.savetxt`` formats each row
with Python's ``%`` operator and manages a few hundred thousand rows a second.
Here one compiled pass reads the point columns where they lie, rounds each
coordinate to a fixed number of decimals and writes its digits into a byte
buffer, which is then written as is (``benchmarks/exports_text.py`` measures
both). The loop uses numba; it compiles on first use and is cached on disk
beside this module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    import numpy.typing as npt

#: The most decimals a coordinate can have (10**18 still fits in an int64).
MAX_DECIMALS = 9


def xyz_gray_lines(
    x: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    z: npt.NDArray[np.float32],
    gray: npt.NDArray[np.uint8],
    decimals: int,
) -> bytes:
    r"""One line ``x y z g g g`` per point: coordinates with ``decimals`` decimals, the gray level thrice.

    Coordinates are rounded half to even from their exact value (``numpy.rint`` of
    ``value * 10**decimals``, exact in float64 for float32 input); fields are separated
    by one space and every line ends in ``\n``; no value is written as ``-0``. The
    bytes depend only on the values, so equal points give equal files.
    """
    if not 0 <= decimals <= MAX_DECIMALS:
        raise ValueError(f"xyz_gray_lines: decimals must be 0-{MAX_DECIMALS}, got {decimals}")
    arrays = [np.ascontiguousarray(values, dtype=np.float32) for values in (x, y, z)]
    shades = np.ascontiguousarray(gray, dtype=np.uint8)
    if any(len(values) != len(shades) for values in arrays):
        raise ValueError("xyz_gray_lines: x, y, z and gray differ in length")
    buffer = np.empty(len(shades) * _line_bytes(arrays, decimals), dtype=np.uint8)
    size = _write_lines(arrays[0], arrays[1], arrays[2], shades, decimals, buffer)
    return buffer[:size].tobytes()


def _line_bytes(coordinates: list[npt.NDArray[np.float32]], decimals: int) -> int:
    """The most bytes a line can take: sign, digits, point, separator per coordinate, then the gray levels."""
    total = 12
    for values in coordinates:
        largest = float(np.abs(values).max(initial=0.0))
        if not np.isfinite(largest) or largest >= 1e9:
            raise ValueError(f"xyz_gray_lines: coordinate {largest} is not a finite value below 1e9")
        total += len(str(int(largest) + 1)) + decimals + 3
    return total


@njit(cache=True, nogil=True, boundscheck=False)
def _write_lines(
    x: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    z: npt.NDArray[np.float32],
    gray: npt.NDArray[np.uint8],
    decimals: int,
    out: npt.NDArray[np.uint8],
) -> int:
    """Write every point's line into ``out``; return the bytes written."""
    scale = np.float64(10.0**decimals)
    digits = np.empty(20, dtype=np.uint8)
    at = 0
    for row in range(gray.shape[0]):
        for field in range(3):
            coordinate = x[row] if field == 0 else (y[row] if field == 1 else z[row])
            value = np.int64(np.rint(np.float64(coordinate) * scale))
            if value < 0:
                out[at] = 45  # '-'
                at += 1
            at = _write_digits(np.uint64(-value if value < 0 else value), decimals, digits, out, at)
            out[at] = 32  # ' '
            at += 1
        shade = np.uint64(gray[row])
        start = at
        at = _write_digits(shade, 0, digits, out, at)
        width = at - start
        for _ in range(2):
            out[at] = 32
            at += 1
            for offset in range(width):
                out[at + offset] = out[start + offset]
            at += width
        out[at] = 10  # '\n'
        at += 1
    return at


@njit(inline="always")
def _write_digits(
    magnitude: np.uint64, decimals: int, digits: npt.NDArray[np.uint8], out: npt.NDArray[np.uint8], at: int
) -> int:
    """Write ``magnitude`` as a number with ``decimals`` decimals at ``out[at:]``; return the end."""
    count = 0
    ten = np.uint64(10)
    while magnitude > 0 or count <= decimals:
        quotient = magnitude // ten  # unsigned: plain division, no floor fix-up
        digits[count] = np.uint8(48 + (magnitude - quotient * ten))
        magnitude = quotient
        count += 1
    for position in range(count - 1, -1, -1):
        out[at] = digits[position]
        at += 1
        if position == decimals and decimals > 0:
            out[at] = 46  # '.'
            at += 1
    return at
