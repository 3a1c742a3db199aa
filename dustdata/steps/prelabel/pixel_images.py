"""Per-pixel images of a frame's returns for the static cues: padded value and index images, dilation.

The range image's rings end at the image, its columns wrap around: images are
padded by empty rings and by the columns they wrap around to, so a window
offset is one flat gather.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt


def padded_image(
    values: npt.NDArray[np.generic],
    echo: npt.NDArray[np.intp],
    ring: npt.NDArray[np.intp],
    column: npt.NDArray[np.intp],
    pad: tuple[int, int],
    shape: tuple[int, int],
    fill: float,
    planes: int = 2,
    pixel: npt.NDArray[np.intp] | None = None,
) -> npt.NDArray[Any]:
    """``values`` at their (echo, ring, column) pixels, flat, padded by ``pad``: empty rings, wrapped-around columns.

    ``pixel``: the returns' :func:`padded_pixel` if known (one flat scatter, faster than three indices).
    """
    ring_pad, column_pad = pad
    rings, columns = shape
    width = columns + 2 * column_pad
    image = np.empty((planes, rings + 2 * ring_pad, width), dtype=values.dtype)
    image.fill(fill)  # faster than np.full
    if column_pad > columns:  # a column appears once more on each side it wraps to
        for turn in range(-(column_pad // columns + 1), column_pad // columns + 2):
            at = column + column_pad + turn * columns
            inside = (at >= 0) & (at < width)
            image[echo[inside], ring[inside] + ring_pad, at[inside]] = values[inside]
        return image.ravel()
    return scattered(values, padded_pixel(echo, ring, column, pad, shape) if pixel is None else pixel, image, pad)


def scattered(
    values: npt.NDArray[np.generic], pixel: npt.NDArray[np.intp], image: npt.NDArray[Any], pad: tuple[int, int]
) -> npt.NDArray[Any]:
    """``values`` written into the filled (planes, rings, columns) padded ``image`` at flat :func:`padded_pixel`, flat.

    Once, then the padding columns copied from the other side (a pad no wider than the image).
    """
    column_pad = pad[1]
    columns = image.shape[2] - 2 * column_pad
    image.ravel()[pixel] = values
    image[:, :, :column_pad] = image[:, :, columns : columns + column_pad]
    image[:, :, column_pad + columns :] = image[:, :, column_pad : 2 * column_pad]
    flat: npt.NDArray[Any] = image.ravel()
    return flat


def padded_pixel(
    echo: npt.NDArray[np.intp],
    ring: npt.NDArray[np.intp],
    column: npt.NDArray[np.intp],
    pad: tuple[int, int],
    shape: tuple[int, int],
) -> npt.NDArray[np.intp]:
    """Flat index of (echo, ring, column) pixels in an image padded by ``pad`` (as :func:`padded_image` pads)."""
    ring_pad, column_pad = pad
    rings, columns = shape
    pixel: npt.NDArray[np.intp] = (
        (echo * (rings + 2 * ring_pad) + ring + ring_pad) * (columns + 2 * column_pad) + column + column_pad
    )
    return pixel


@dataclass(frozen=True, slots=True)
class IndexImage:
    """Returns' indices at their (echo, ring, column) pixels (-1: none), flat and padded, and each one's own pixel."""

    image: npt.NDArray[np.int32]
    pixel: npt.NDArray[np.intp]
    pad: tuple[int, int]  # (rings, columns)

    @classmethod
    def of(
        cls,
        ring: npt.NDArray[np.intp],
        column: npt.NDArray[np.intp],
        echo: npt.NDArray[np.intp],
        pad: tuple[int, int],
        shape: tuple[int, int],
        planes: int = 2,
    ) -> IndexImage:
        """The image of these returns (``shape``: rings, columns), padded as :func:`padded_image` pads."""
        pixel = padded_pixel(echo, ring, column, pad, shape)
        image = padded_image(np.arange(len(echo), dtype=np.int32), echo, ring, column, pad, shape, -1, planes, pixel)
        return cls(image, pixel, pad)


def dilated(
    ring: npt.NDArray[np.intp], column: npt.NDArray[np.intp], half: tuple[int, int], shape: tuple[int, int]
) -> npt.NDArray[np.bool_]:
    """The pixels within ``half`` (rings, columns) of a marked one (rings end at the image, columns wrap around)."""
    ring_half, column_half = half
    rings, columns = shape
    if column_half > columns:  # a column appears more than once on a side: wrapped by index
        marked = np.zeros((rings + 2 * ring_half, columns), dtype=bool)
        marked[ring + ring_half, column] = True
        wrapped = marked.take(np.arange(-column_half, columns + column_half) % columns, axis=1)
    else:  # marked in place, then the columns the pads wrap around to copied
        wrapped = np.zeros((rings + 2 * ring_half, columns + 2 * column_half), dtype=bool)
        wrapped[ring + ring_half, column + column_half] = True
        wrapped[:, :column_half] = wrapped[:, columns : columns + column_half]
        wrapped[:, column_half + columns :] = wrapped[:, column_half : 2 * column_half]
    width = wrapped.shape[1]
    flat = wrapped.ravel()  # shifted along the flat image: contiguous passes (a row's first columns stay in it)
    reach = len(flat) - 2 * column_half
    across = flat.copy()  # its last 2 * column_half entries are never read
    for shift in range(1, 2 * column_half + 1):
        across[:reach] |= flat[shift : shift + reach]
    block = rings * width
    result = across[:block].copy()
    for shift in range(1, 2 * ring_half + 1):
        result |= across[shift * width : shift * width + block]
    dilation: npt.NDArray[np.bool_] = result.reshape(rings, width)[:, :columns]
    return dilation


def indices(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """Where the 1-D ``mask`` is set: ``np.flatnonzero`` without its ravel (half its time on short masks)."""
    found: npt.NDArray[np.intp] = mask.nonzero()[0]
    return found


def take_where(values: npt.NDArray[np.intp], mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """``values[mask]``, through the mask's indices: several times faster on long, mixed masks."""
    selected: npt.NDArray[np.intp] = values.take(indices(mask))
    return selected
