"""Static-sensor cues across sweeps: the previous sweep's solid objects persist, the last sweeps' foreground is steady.

A person or a cart moves as one piece, at walking speed, and a far or dark
object stays at about the same pixels: both cues look at a sweep's returns
next to those of the last sweeps, kept as images padded so that each window
offset is one gather.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.steps.prelabel.pixel_images import dilated, indices, padded_image, padded_pixel, take_where

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams
    from dustdata.steps.prelabel.static_cues import Returns


@dataclass(frozen=True, slots=True)
class SolidImage:
    """The solid-object returns of the previous sweep as range and log-reflectivity images (both echoes).

    The images are flat (echo, ring, column), padded by the persistence window:
    rings by empty pixels, columns by the columns they wrap around to, so each
    window offset is one gather.
    """

    range_m: npt.NDArray[np.float32]  # NaN where no solid return
    log_reflectivity: npt.NDArray[np.float32]
    pad: tuple[int, int]  # (rings, columns) added on each side
    shape: tuple[int, int]  # (rings, columns) of the sensor
    near: npt.NDArray[np.bool_]  # (rings, columns): a solid return within the persistence window (or empty)

    @classmethod
    def at(
        cls,
        frame: Frame,
        chosen: npt.NDArray[np.intp],
        shape: tuple[int, int],
        params: PrelabelParams,
        with_near: bool = True,
    ) -> SolidImage:
        """The solid points at indices ``chosen`` (ascending) of a labeled ``frame`` (``shape``: rings, columns).

        ``with_near=False`` leaves ``near`` empty: the steady cue's images never
        seed :func:`persisting_at`, so their dilation would be wasted.
        """
        points = frame.points
        ring, column, echo = (points[name].take(chosen) for name in ("ring", "column", "echo"))
        inside = (echo < 2) & (ring < shape[0]) & (column < shape[1])
        if not inside.all():  # usually all are: nothing to filter
            chosen, ring, column, echo = chosen[inside], ring[inside], column[inside], echo[inside]
        at = (echo.astype(np.intp), ring.astype(np.intp), column.astype(np.intp))
        range_m = (points["range_mm"].take(chosen) / np.float32(1000.0)).astype(np.float32)  # as Returns.range_m
        log_reflectivity = np.zeros(0, dtype=np.float32)
        if params.reflectivity:
            log_reflectivity = np.log(np.maximum(points["reflectivity"].take(chosen), 1).astype(np.float32))
        return cls._of_columns(at, (range_m, log_reflectivity), shape, params, with_near)

    @classmethod
    def of_returns(
        cls,
        returns: Returns,
        chosen: npt.NDArray[np.intp] | None,
        shape: tuple[int, int],
        params: PrelabelParams,
        with_near: bool = True,
    ) -> SolidImage:
        """The returns at positions ``chosen`` of the coherence cue's ``returns`` (None: all), as :meth:`at` would.

        Their columns are gathered already (the same values: the returns of
        the first two echoes with a ring, ``range_m`` in float32, the
        log-reflectivity with the reflectivity cue), so no mask over the frame.
        """
        echo, ring, column, range_m = returns.echo, returns.ring, returns.column, returns.range_m
        log_reflectivity = returns.log_reflectivity  # empty without the reflectivity cue
        if chosen is not None:
            echo, ring, column = echo.take(chosen), ring.take(chosen), column.take(chosen)
            range_m = range_m.take(chosen)
            log_reflectivity = log_reflectivity.take(chosen) if len(log_reflectivity) else log_reflectivity
        inside = (ring < shape[0]) & (column < shape[1])
        if not inside.all():  # usually all are: nothing to filter
            echo, ring, column, range_m = echo[inside], ring[inside], column[inside], range_m[inside]
            log_reflectivity = log_reflectivity[inside] if len(log_reflectivity) else log_reflectivity
        return cls._of_columns((echo, ring, column), (range_m, log_reflectivity), shape, params, with_near)

    @classmethod
    def _of_columns(
        cls,
        at: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]],
        values: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]],
        shape: tuple[int, int],
        params: PrelabelParams,
        with_near: bool,
    ) -> SolidImage:
        """The images of returns at (echo, ring, column) ``at`` inside ``shape`` with (range, log-reflectivity)."""
        echo, ring, column = at
        pad = params.persistence_window
        near = np.zeros((0, 0), dtype=bool)
        if with_near:
            near = dilated(ring, column, pad, shape) if len(ring) else np.zeros(shape, dtype=bool)
        if len(ring) == 0:  # nothing persists: no image needed
            return cls(np.zeros(0, dtype=np.float32), np.zeros(0, dtype=np.float32), pad, shape, near)
        where = (echo, ring, column, pad, shape)
        pixel = padded_pixel(*where)  # scattered to by both images
        range_m, log_reflectivity = values
        range_image = padded_image(range_m, *where, np.nan, pixel=pixel)
        reflectivity = np.zeros(0, dtype=np.float32)
        if params.reflectivity:
            reflectivity = padded_image(log_reflectivity, *where, 0.0, pixel=pixel)
        return cls(range_image, reflectivity, pad, shape, near)

    def offsets(self) -> npt.NDArray[np.intp]:
        """Flat offsets of the window's pixels, both echoes, from a pixel of the first echo."""
        ring_pad, column_pad = self.pad
        width = self.shape[1] + 2 * column_pad
        plane = (self.shape[0] + 2 * ring_pad) * width
        echo = np.arange(2, dtype=np.intp)[:, np.newaxis, np.newaxis] * plane  # (echo, ring, column) order
        d_ring = np.arange(-ring_pad, ring_pad + 1, dtype=np.intp)[:, np.newaxis] * width
        offsets: npt.NDArray[np.intp] = (echo + d_ring + np.arange(-column_pad, column_pad + 1, dtype=np.intp)).ravel()
        return offsets

    def plane_size(self) -> int:
        """Pixels of one echo's padded image."""
        ring_pad, column_pad = self.pad
        return (self.shape[0] + 2 * ring_pad) * (self.shape[1] + 2 * column_pad)

    def pixel(self, ring: npt.NDArray[np.intp], column: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
        """Flat index of (ring, column) pixels in the first echo's padded image."""
        ring_pad, column_pad = self.pad
        index: npt.NDArray[np.intp] = (ring + ring_pad) * (self.shape[1] + 2 * column_pad) + column + column_pad
        return index


def persisting_at(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    index: npt.NDArray[np.intp],
    previous: SolidImage,
    params: PrelabelParams,
) -> npt.NDArray[np.intp]:
    """Of the candidates at ``index`` (ascending), those next to a previous sweep's solid return at about their range.

    A person or a cart moves as one piece, at walking speed: a fragment too
    small for a component this sweep (its pixels dropped out) continues what
    the coherence cue called solid a sweep ago, within ``persistence_window``
    pixels and ``persistence_tol_m`` in range (and the reflectivity tolerance
    when the reflectivity cue is on). Only the previous sweep's coherent
    components seed it, never its own finds, so it cannot creep into a plume.
    """
    points = frame.points
    rings, columns = previous.shape
    ring, column = points["ring"].take(index).astype(np.intp), points["column"].take(index).astype(np.intp)
    inside = (ring < rings) & (column < columns)
    if not inside.all():  # usually all are: nothing to filter
        index, ring, column = index[inside], ring[inside], column[inside]
    near = indices(previous.near.ravel().take(ring * columns + column))  # only next to last sweep's solids
    if len(near) == 0:
        return near
    index = index.take(near)
    window = previous.offsets()[:, np.newaxis] + previous.pixel(ring.take(near), column.take(near))  # (offset, point)
    point_range = range_m.take(index).astype(np.float32)
    agrees = np.abs(previous.range_m.take(window) - point_range) < params.persistence_tol_m
    if params.reflectivity:
        log_reflectivity = np.log(np.maximum(points["reflectivity"].take(index), 1).astype(np.float32))
        agrees &= np.abs(previous.log_reflectivity.take(window) - log_reflectivity) < params.reflectivity_tol
    persisting: npt.NDArray[np.intp] = index.take(indices(agrees.any(axis=0)))  # whole rows or-ed
    return persisting


def steady_foreground(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    candidates: npt.NDArray[np.intp],
    history: list[SolidImage],
    params: PrelabelParams,
) -> npt.NDArray[np.intp]:
    """Of ``candidates`` (indices, ascending), the sparse ones whose neighbours over the last sweeps mostly agree.

    A far or dark object (a standing person at 10 m, a dark cart) returns one
    to three pixels a sweep, too few for a component and too few neighbours
    for a core point; but it stays at about the same pixels and range from
    sweep to sweep, so over a few sweeps its neighbours add up and agree. Dust
    fills the same window with returns at any depth of the plume: its share
    of agreeing ones stays low. ``history`` holds the foreground of this sweep
    (first; the point itself is left out) and of the ``steady_sweeps``
    previous ones. Only points with at most ``steady_max_neighbours``
    foreground returns in their ``persistence_window`` this sweep are looked
    at (a handful of pixels: what the coherence cue cannot see). Such a point
    is steady when, of the foreground returns in that window over the sweeps
    (both echoes), at least ``steady_min_agreeing`` and at least
    ``steady_share`` agree within the coherence tolerance (and the
    reflectivity tolerance), one of them at least in a previous sweep. With
    the occlusion rule, returns in front of a second return do not count for
    it (the plume it is seen through).
    """
    points = frame.points
    if len(history) < 2 or len(history[0].range_m) == 0:  # a single sweep is the coherence cue's
        return np.zeros(0, dtype=np.intp)
    rings, columns = history[0].shape
    index = candidates
    ring, column = points["ring"].take(index), points["column"].take(index)
    inside = (ring < rings) & (column < columns)
    if not inside.all():  # usually all are: nothing to filter
        index, ring, column = index[inside], ring[inside], column[inside]
    ring, column = ring.astype(np.intp), column.astype(np.intp)
    sparse = _window_counts(history[0]).ravel().take(ring * columns + column) <= params.steady_max_neighbours
    index = take_where(index, sparse | (points["echo"].take(index) == 1))  # second returns: the front may not count
    if len(index) == 0:
        return index
    agreeing_now, present_now, agreeing_before, present_before = _steady_counts(frame, range_m, index, history, params)
    agreeing, present = agreeing_now + agreeing_before, present_now + present_before
    steady = (agreeing >= params.steady_min_agreeing) & (agreeing >= params.steady_share * present)
    return take_where(index, steady & (agreeing_before > 0) & (present_now <= params.steady_max_neighbours))


def _window_counts(image: SolidImage) -> npt.NDArray[np.unsignedinteger[Any]]:
    """Per (ring, column): the returns of ``image`` in the pixel's window, both echoes, the pixel's own left out."""
    ring_pad, column_pad = image.pad
    rings, columns = image.shape
    most = np.min_scalar_type(2 * (2 * ring_pad + 1) * (2 * column_pad + 1))  # the window's count fits (uint8)
    occupied = (~np.isnan(image.range_m)).reshape(2, rings + 2 * ring_pad, -1).sum(axis=0, dtype=most)
    across = occupied[:, :columns].copy()  # the window's sum, separably: columns, then rings (integers: exact)
    for d_column in range(1, 2 * column_pad + 1):
        across += occupied[:, d_column : d_column + columns]
    counts: npt.NDArray[np.unsignedinteger[Any]] = across[:rings].copy()
    for d_ring in range(1, 2 * ring_pad + 1):
        counts += across[d_ring : d_ring + rings]
    counts -= occupied[ring_pad : ring_pad + rings, column_pad : column_pad + columns]  # within the count: no wrap
    return counts


def _steady_counts(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    index: npt.NDArray[np.intp],
    history: list[SolidImage],
    params: PrelabelParams,
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Per point of ``index``: agreeing and present returns in its window this sweep and in the earlier sweeps.

    The sweeps' windows are gathered in place into one block (sweep, offset,
    point), so each test runs once for all of them and the counts add whole
    rows (a reduction along a short last axis is several times slower); the
    occlusion rule looks only at the second returns' columns.
    """
    points = frame.points
    ring, column = points["ring"].take(index).astype(np.intp), points["column"].take(index).astype(np.intp)
    offsets = history[0].offsets()
    window = offsets[:, np.newaxis] + history[0].pixel(ring, column)
    point_range = range_m.take(index).astype(np.float32)
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    sweeps = [sweep for sweep, image in enumerate(history) if len(image.range_m)]
    if not sweeps:
        nothing = np.zeros(len(index), dtype=np.intp)
        return nothing, nothing, nothing, nothing
    neighbour_range = np.empty((len(sweeps), *window.shape), dtype=np.float32)
    for block, sweep in zip(neighbour_range, sweeps, strict=True):
        history[sweep].range_m.take(window, out=block)
    found = ~np.isnan(neighbour_range)  # NaN: no return there
    agrees = np.abs(neighbour_range - point_range) < tolerance  # NaN never agrees
    if params.occlusion:  # dust in front of a second return hides it, it does not contradict it
        hidden = indices(points["echo"].take(index) == 1)
        if len(hidden):
            in_front = neighbour_range[:, :, hidden] < (point_range - tolerance)[hidden]
            found[:, :, hidden] &= ~in_front
    if params.reflectivity:
        log_reflectivity = np.log(np.maximum(points["reflectivity"].take(index), 1).astype(np.float32))
        neighbour_reflectivity = np.empty_like(neighbour_range)
        for block, sweep in zip(neighbour_reflectivity, sweeps, strict=True):
            history[sweep].log_reflectivity.take(window, out=block)
        agrees &= np.abs(neighbour_reflectivity - log_reflectivity) < params.reflectivity_tol
    now = int(sweeps[0] == 0)  # blocks of this sweep (the first, when there) and of the earlier ones
    if now:  # this sweep: the point's own pixel (both echoes) is left out
        own = [len(offsets) // 4, len(offsets) // 2 + len(offsets) // 4]
        found[0, own] = False
        agrees[0, own] = False
    counts, most = [], np.min_scalar_type(len(offsets))  # a window's count fits (a byte by default)
    for flags in (agrees, found):  # whole rows added, then as indices
        per_sweep = flags.view(np.uint8).sum(axis=1, dtype=most)
        counts += [per_sweep[:now].sum(axis=0, dtype=np.intp), per_sweep[now:].sum(axis=0, dtype=np.intp)]
    (agreeing_now, agreeing_before), (present_now, present_before) = counts[:2], counts[2:]
    return agreeing_now, present_now, agreeing_before, present_before
