"""Static-sensor cue: a lone foreground return attached to a solid object is part of it.

Dust comes in plumes: a dust return has other dust returns around it in the
range image, at other depths. A return the other cues left as dust with
(almost) no such neighbours, but next to a return they called solid, in this
sweep or the previous one, at about its depth, belongs to that object: a
cart's handle above its body and 0.4-0.5 m behind it, a walker's arm that
moved a few columns, the one return of a dark head whose body the steady cue
found a sweep ago. Only the other cues' finds anchor it, never its own in the
same sweep, so it cannot spread through a plume.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams


@dataclass(frozen=True, slots=True)
class Anchors:
    """Solid returns of a sweep as (echo, ring, column, range) arrays: what the attached cue joins returns to."""

    echo: npt.NDArray[np.intp]
    ring: npt.NDArray[np.intp]
    column: npt.NDArray[np.intp]
    range_m: npt.NDArray[np.float32]

    @classmethod
    def of(cls, frame: Frame, index: npt.NDArray[np.intp], shape: tuple[int, int]) -> Anchors:
        """The returns ``index`` of ``frame`` (first and second returns in the (rings, columns) image only)."""
        points = frame.points
        index = index[(points["echo"][index] < 2) & (points["ring"][index] < shape[0]) & (points["column"][index] < shape[1])]
        return cls(
            points["echo"][index].astype(np.intp),
            points["ring"][index].astype(np.intp),
            points["column"][index].astype(np.intp),
            (points["range_mm"][index] / np.float32(1000.0)).astype(np.float32),
        )

    def __len__(self) -> int:
        """Number of anchor returns."""
        return len(self.echo)

    def joined(self, other: Anchors) -> Anchors:
        """These anchors and ``other``'s."""
        return Anchors(
            np.concatenate([self.echo, other.echo]),
            np.concatenate([self.ring, other.ring]),
            np.concatenate([self.column, other.column]),
            np.concatenate([self.range_m, other.range_m]),
        )


def attached_returns(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    pixel: npt.NDArray[np.intp],
    dust: tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_] | None],
    anchors: Anchors,
    params: PrelabelParams,
    shape: tuple[int, int],
) -> npt.NDArray[np.intp]:
    """Of the returns still labeled dust, the lone ones attached to an anchor (indices).

    ``pixel`` is each point's flat (ring, column) index in the ``shape``
    image, ``dust`` the returns still labeled dust and those of them that
    never turn solid (seen through: a second return at the surface behind, or
    None), ``anchors`` the returns the other cues called solid in
    this sweep and every solid find of the previous sweep. Lone: at most
    ``attached_max_dust`` of the other dust returns in its
    ``coherence_window`` (both echoes) disagree with it in range (by the
    coherence tolerance); with the occlusion rule, dust in front of a second
    return does not count (it hides the surface behind, it does not
    contradict it). Attached: an anchor in the same window at most
    ``attached_step_m`` in front of it or ``attached_front_m`` behind it (an
    object's parts step back from its nearest face: a handle, a far arm).
    """
    points = frame.points
    half = params.coherence_window
    dust_mask, dust_proof = dust
    chosen = dust_mask & _box_any(anchors.ring, anchors.column, half, shape).ravel().take(pixel)
    if dust_proof is not None:
        chosen &= ~dust_proof
    index = _first_two(points, np.flatnonzero(chosen))  # next to a solid object only
    if len(index) == 0:
        return index
    ring, column = np.divmod(pixel[index], shape[1])
    others = _first_two(points, np.flatnonzero(dust_mask))  # every dust return: the image of their ranges
    other_ring, other_column = np.divmod(pixel[others], shape[1])
    at = (points["echo"][others].astype(np.intp), other_ring, other_column)
    neighbour = _RangeImage(at, range_m[others].astype(np.float32), half, shape).around(ring, column, with_centre=False)
    point_range = range_m[index].astype(np.float32)[:, np.newaxis]
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    with np.errstate(invalid="ignore"):  # NaN: no return, never counted
        contradicting = np.abs(neighbour - point_range) >= tolerance
        if params.occlusion:  # dust in front of a second return hides it
            contradicting &= ~((points["echo"][index] == 1)[:, np.newaxis] & (neighbour < point_range))
        lone = np.count_nonzero(contradicting, axis=1) <= params.attached_max_dust
        anchor_image = _RangeImage((anchors.echo, anchors.ring, anchors.column), anchors.range_m, half, shape)
        step = point_range[lone] - anchor_image.around(ring[lone], column[lone], with_centre=True)
        attached = ((step <= params.attached_step_m) & (step >= -params.attached_front_m)).any(axis=1)
    return index[lone][attached]


def _first_two(points: npt.NDArray[np.void], index: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
    """The first and second returns among ``index``."""
    return index[points["echo"][index] < 2]


def _box_any(
    ring: npt.NDArray[np.intp], column: npt.NDArray[np.intp], half: tuple[int, int], shape: tuple[int, int]
) -> npt.NDArray[np.bool_]:
    """The (ring, column) pixels within ``half`` of a given one (rings end at the image, columns wrap around)."""
    ring_half, column_half = half
    rings, columns = shape
    marked = np.zeros((rings + 2 * ring_half, columns), dtype=bool)
    marked[ring + ring_half, column] = True
    wrapped = marked.take(np.arange(-column_half, columns + column_half) % columns, axis=1)
    across = wrapped[:, :columns].copy()
    for shift in range(1, 2 * column_half + 1):
        across |= wrapped[:, shift : shift + columns]
    result = across[:rings].copy()
    for shift in range(1, 2 * ring_half + 1):
        result |= across[shift : shift + rings]
    return result


class _RangeImage:
    """Returns at (echo, ring, column) as a flat range image (NaN: no return), read by windows around pixels.

    Padded by the window: rings beyond the image return nothing, columns wrap
    around (the padding columns repeat the other side), so a window is one
    gather of fixed offsets.
    """

    def __init__(
        self,
        at: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]],
        range_m: npt.NDArray[np.float32],
        half: tuple[int, int],
        shape: tuple[int, int],
    ) -> None:
        echo, ring, column = at
        ring_half, column_half = half
        rings, columns = shape
        self.half, self.width = half, columns + 2 * column_half
        image = np.full((2, rings + 2 * ring_half, self.width), np.nan, dtype=np.float32)
        image[echo, ring + ring_half, column + column_half] = range_m
        image[:, :, :column_half] = image[:, :, columns : columns + column_half]
        image[:, :, column_half + columns :] = image[:, :, column_half : 2 * column_half]
        self.range_m: npt.NDArray[np.float32] = image.ravel()
        plane = (rings + 2 * ring_half) * self.width
        d_ring = np.repeat(np.arange(-ring_half, ring_half + 1), 2 * column_half + 1)
        d_column = np.tile(np.arange(-column_half, column_half + 1), 2 * ring_half + 1)
        offsets = d_ring * self.width + d_column
        others = offsets != 0
        self.with_centre = np.concatenate([offsets, offsets + plane])
        self.without_centre = np.concatenate([offsets[others], offsets[others] + plane])

    def around(
        self, ring: npt.NDArray[np.intp], column: npt.NDArray[np.intp], *, with_centre: bool
    ) -> npt.NDArray[np.float32]:
        """Per (ring, column): the ranges in its window, both echoes (NaN: none), the pixel itself if asked."""
        pixel = (ring + self.half[0]) * self.width + column + self.half[1]
        offsets = self.with_centre if with_centre else self.without_centre
        return self.range_m.take(pixel[:, np.newaxis] + offsets)
