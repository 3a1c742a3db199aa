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

from dustdata.steps.prelabel.pixel_images import dilated, indices, padded_pixel, scattered

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams


@dataclass(frozen=True, slots=True)
class Anchors:
    """Solid returns of a sweep, what the attached cue joins returns to: their pixels and ranges."""

    at: npt.NDArray[np.intp]  # flat index into the window's padded image, both echoes
    range_m: npt.NDArray[np.float32]

    def __len__(self) -> int:
        """Number of anchor returns."""
        return len(self.at)

    def joined(self, other: Anchors) -> Anchors:
        """These anchors and ``other``'s."""
        return Anchors(np.concatenate([self.at, other.at]), np.concatenate([self.range_m, other.range_m]))


class Window:
    """The ``coherence_window`` over flat (echo, ring, column) images padded by it, for a (rings, columns) sensor.

    Rings beyond the image return nothing, columns wrap around (the padding
    columns repeat the other side), so a window is one gather of fixed
    offsets. Built once per recording.
    """

    def __init__(self, half: tuple[int, int], shape: tuple[int, int]) -> None:
        """The window of ``half`` (rings, columns) over a ``shape`` (rings, columns) image."""
        self.half, self.shape = half, shape
        ring_half, column_half = half
        rings, columns = shape
        self.width = columns + 2 * column_half
        self.plane = (rings + 2 * ring_half) * self.width
        d_ring = np.repeat(np.arange(-ring_half, ring_half + 1), 2 * column_half + 1)
        d_column = np.tile(np.arange(-column_half, column_half + 1), 2 * ring_half + 1)
        self.first = d_ring * self.width + d_column  # the first echo's window, the pixel itself included
        self.whole = np.concatenate([self.first, self.first + self.plane])  # both echoes
        others = (self.whole != 0) & (self.whole != self.plane)  # the pixel itself left out
        inner = np.concatenate([(np.abs(d_ring) <= 1) & (np.abs(d_column) <= 1)] * 2)
        self.staged = (self.whole[others & inner], self.whole[others])  # the 3 x 3 pixels, then the whole window
        column, ring = np.divmod(np.arange(rings * columns), rings)  # per cell: column * rings + ring
        self.padded = padded_pixel(np.zeros_like(ring), ring, column, half, shape)  # of each cell
        self.row_major = ring * columns + column  # of each cell: its flat (ring, column) pixel

    def anchors(
        self, frame: Frame, index: npt.NDArray[np.intp], cell: npt.NDArray[np.intp], range_m: npt.NDArray[np.float64]
    ) -> Anchors:
        """The returns ``index`` of ``frame`` as anchors (first and second returns only).

        ``cell`` is each point's cell (``column * rings + ring``), ``range_m`` its range.
        """
        echo = frame.points["echo"][index].astype(np.intp)
        index, echo = index[echo < 2], echo[echo < 2]
        return Anchors(echo * self.plane + self.padded.take(cell[index]), range_m[index].astype(np.float32))

    def near(self, anchors: Anchors) -> npt.NDArray[np.bool_]:
        """Per flat (ring, column) pixel: whether an anchor (either echo) is in its window."""
        ring, column = np.divmod(anchors.at % self.plane, self.width)
        return dilated(ring - self.half[0], column - self.half[1], self.half, self.shape).ravel()

    def image(self, at: npt.NDArray[np.intp], range_m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Ranges at flat padded indices as an image of both echoes (NaN: none), the padding columns wrapped."""
        image = np.empty((2, self.plane // self.width, self.width), dtype=np.float32)
        image.fill(np.nan)  # faster than np.full
        return scattered(range_m, at, image, self.half)


class AttachedMemory:
    """The attached cue's state across a recording's sweeps (frames in order): the last sweep's solid finds."""

    def __init__(self) -> None:
        """A recording's start: no previous sweep."""
        self.previous: Anchors | None = None
        self.window: Window | None = None

    def window_for(self, half: tuple[int, int], shape: tuple[int, int]) -> Window:
        """The recording's window (built on the first sweep)."""
        if self.window is None or self.window.half != half or self.window.shape != shape:
            self.window = Window(half, shape)
        return self.window


def attached_returns(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    cell: npt.NDArray[np.intp],
    dust: tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_] | None],
    anchors: Anchors,
    params: PrelabelParams,
    window: Window,
) -> npt.NDArray[np.intp]:
    """Of the returns still labeled dust, the lone ones attached to an anchor (indices).

    ``cell`` is each point's cell in the sensor's image (``column * rings +
    ring``), ``dust`` the returns still labeled dust (indices, ascending) and
    the mask of those that never turn solid (seen through: a second return at the surface behind, or
    None), ``anchors`` the returns the other cues called solid in this sweep
    and every solid find of the previous sweep. Lone: at most
    ``attached_max_dust`` of the other dust returns in its
    ``coherence_window`` (both echoes) disagree with it in range (by the
    coherence tolerance), dust in front of a second return included but for
    the exception below (letting it hide, as the occlusion rule does, turned
    a dense plume's second echoes solid). Attached: an anchor in the same
    window at most ``attached_step_m`` in front of it or ``attached_front_m``
    behind it (an object's parts step back from its nearest face: a handle,
    a far arm).

    A second return within ``attached_behind_tol_m`` of an anchor in its
    window continues an object seen through the plume (a walker behind it):
    the dust in front of it does not count against it. A dense plume's
    deeper echoes land at random depths and rarely match so closely.
    """
    dust_index, dust_proof = dust
    echo = frame.points["echo"][dust_index].astype(np.intp)
    if not (echo < 2).all():
        dust_index, echo = dust_index[echo < 2], echo[echo < 2]
    dust_cell = cell[dust_index]
    dust_pixel = window.padded.take(dust_cell)
    near = window.near(anchors).take(window.row_major.take(dust_cell))
    chosen = indices(near if dust_proof is None else near & ~dust_proof[dust_index])
    if len(chosen) == 0:  # nothing next to a solid object
        return chosen
    dust_range = range_m[dust_index].astype(np.float32)
    image = window.image(echo * window.plane + dust_pixel, dust_range)
    centre = dust_pixel[chosen]  # blocks are (offset, candidate): whole rows added and or-ed
    point_range = dust_range[chosen]
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    lone = np.ones(len(chosen), dtype=bool)
    most = np.min_scalar_type(len(window.whole))  # a window's count fits (a byte by default)
    anchor_image = window.image(anchors.at, anchors.range_m)
    behind = _behind_plume(echo[chosen], centre, point_range, anchor_image, params, window)
    with np.errstate(invalid="ignore"):  # NaN: no return, never counted
        for offsets in window.staged:  # the nearest neighbours first: most plume returns fail there
            neighbour = image.take(offsets[:, np.newaxis] + centre[lone])
            contradicting = np.abs(neighbour - point_range[lone]) >= tolerance[lone]
            if behind is not None:  # the plume in front of a walker seen through it
                in_front = (offsets < window.plane // 2)[:, np.newaxis] & (
                    neighbour < point_range[lone] - tolerance[lone]
                )
                contradicting &= ~(in_front & behind[lone])
            lone[lone] = contradicting.view(np.uint8).sum(axis=0, dtype=most) <= params.attached_max_dust
        step = point_range[lone] - anchor_image.take(window.whole[:, np.newaxis] + centre[lone])
        attached = ((step <= params.attached_step_m) & (step >= -params.attached_front_m)).any(axis=0)
    found: npt.NDArray[np.intp] = dust_index[chosen[lone][attached]]
    return found


def _behind_plume(
    echo: npt.NDArray[np.intp],
    centre: npt.NDArray[np.intp],
    point_range: npt.NDArray[np.float32],
    anchor_image: npt.NDArray[np.float32],
    params: PrelabelParams,
    window: Window,
) -> npt.NDArray[np.bool_] | None:
    """Per candidate: a second return close in depth to an anchor (``anchor_image``) in its window (None: none is)."""
    second = indices(echo == 1)
    if params.attached_behind_tol_m <= 0 or len(second) == 0:
        return None
    with np.errstate(invalid="ignore"):  # NaN: no anchor there
        step = np.abs(anchor_image.take(window.whole[:, np.newaxis] + centre[second]) - point_range[second])
        close = (step <= params.attached_behind_tol_m).any(axis=0)
    if not close.any():
        return None
    behind = np.zeros(len(echo), dtype=bool)
    behind[second[close]] = True
    return behind
