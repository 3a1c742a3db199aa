"""Static-sensor cues that revise the range test: the second return, spatial coherence and persistence.

"Differs from the reference" is not "dust": people and carts that come in after
the reference are foreground too. These cues look at the foreground itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from dustdata.frame import UNKNOWN_INDEX

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams


def veiling_returns(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    pixel_surface_m: npt.NDArray[np.float32],
    params: PrelabelParams,
    candidates: npt.NDArray[np.bool_],
) -> npt.NDArray[np.bool_]:
    """Of ``candidates`` (pixels in the reference), first returns in front of their pixel's surface with a second there.

    Dust is semi-transparent: the beam goes on and the surface behind returns
    too. That tells dust a few centimetres off a wall or the floor, inside the
    range margin, from the wall itself (a single return at the surface).
    """
    points = frame.points
    result = np.zeros(frame.n_points, dtype=bool)
    echo = points["echo"]
    is_second = np.flatnonzero(candidates & (echo == 1))
    if len(is_second) == 0:
        return result
    second = np.full(pixel_surface_m.shape, np.nan, dtype=np.float32)
    second[points["ring"][is_second], points["column"][is_second]] = range_m[is_second]
    first = np.flatnonzero(candidates & (echo == 0))
    behind = second[points["ring"][first], points["column"][first]].astype(np.float64)
    paired = ~np.isnan(behind)
    first, behind = first[paired], behind[paired]
    pixel_surface = pixel_surface_m[points["ring"][first], points["column"][first]].astype(np.float64)
    margin = np.maximum(params.margin_abs_m, params.margin_rel * pixel_surface)
    with np.errstate(invalid="ignore"):
        veiling = (pixel_surface - range_m[first] > params.second_return_margin_m) & (
            np.abs(behind - pixel_surface) < margin
        )
    result[first] = veiling
    return result


def solid_foreground(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    foreground: npt.NDArray[np.bool_],
    params: PrelabelParams,
    shape: tuple[int, int] = (0, 0),
    dust_proof: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.bool_]:
    """Foreground points on a connected, smooth surface (a person, a cart): solid objects, not dust.

    Dust is speckle: the ranges of neighbouring dust returns disagree, since
    each return comes from anywhere in the plume along its beam. A point whose
    foreground neighbours (either echo, in the ``coherence_window``) agree
    within ``max(coherence_tol_abs_m, coherence_tol_rel * range)``, at least
    ``coherence_min_neighbours`` of them and at least ``coherence_min_share`` of
    those present, is a core point: a share, not a count, so a dark surface
    with two in three pixels dropped out still qualifies, while a dense plume
    (many neighbours, few agreeing) does not. Core points and the points
    agreeing with one are members; members within half a window of each other
    form a component, and components of at least ``min_component_points``
    points are solid. ``dust_proof`` points (a second return at the surface
    behind: semi-transparent) are never members. ``shape`` is the sensor's
    (rings, columns): columns wrap around at its width.
    """
    points = frame.points
    chosen = foreground & (points["echo"] < 2) & (points["ring"] != UNKNOWN_INDEX)
    solid = np.zeros(frame.n_points, dtype=bool)
    if np.count_nonzero(chosen) < params.min_component_points:
        return solid
    ring = points["ring"][chosen].astype(np.intp)
    column = points["column"][chosen].astype(np.intp)
    rings, columns = max(shape[0], int(ring.max()) + 1), max(shape[1], int(column.max()) + 1)
    window = _Window(frame, chosen, range_m, params, (rings, columns))
    agreeing, present = window.count(window.range_image)
    eligible = np.ones(len(ring), dtype=bool) if dust_proof is None else ~dust_proof[chosen]
    core = eligible & (agreeing >= params.coherence_min_neighbours) & (agreeing >= params.coherence_min_share * present)
    member = core.copy()
    joining = np.flatnonzero(eligible & ~core & (agreeing > 0))  # only these can agree with a core point
    if len(joining):
        core_image = np.full_like(window.range_image, np.nan)
        core_slots = window.slot(np.flatnonzero(core))
        core_image[core_slots] = window.range_image[core_slots]
        member[joining] = window.count(core_image, joining)[0] > 0
    mask = np.zeros((rings, columns), dtype=np.uint8)
    mask[ring[member], column[member]] = 1
    ring_half, column_half = params.coherence_window
    link = (2 * ((ring_half + 1) // 2) + 1, 2 * ((column_half + 1) // 2) + 1)
    linked = ndimage.maximum_filter(mask, size=link, mode=("constant", "wrap"))
    components, count = ndimage.label(linked, structure=np.ones((3, 3), dtype=bool))
    member_component = components[ring[member], column[member]]
    sizes = np.bincount(member_component, minlength=count + 1)
    big = sizes >= params.min_component_points
    big[0] = False
    flags = np.zeros(len(ring), dtype=bool)
    flags[member] = big[member_component]
    solid[chosen] = flags
    return solid


class _Window:
    """Foreground points against the pixels of their ``coherence_window``: agreement in range and reflectivity.

    The range image holds both echoes, flat (echo, padded ring, column), so
    each neighbour offset is one gather of the points' two neighbouring
    returns. A solid surface returns at about one reflectivity (a dark coat, a
    hi-vis vest); dust returns vary with how much of the beam the particles
    fill, so two dust returns that agree in range by chance mostly differ in
    it (sources without reflectivity: all zero, all agree).
    """

    def __init__(
        self,
        frame: Frame,
        chosen: npt.NDArray[np.bool_],
        range_m: npt.NDArray[np.float64],
        params: PrelabelParams,
        shape: tuple[int, int],
    ) -> None:
        points = frame.points
        ring_half, column_half = params.coherence_window
        rings, self.columns = shape
        self.plane = (rings + 2 * ring_half) * self.columns  # rings padded: no wrap there
        self.ring = points["ring"][chosen].astype(np.intp) + ring_half
        self.column = points["column"][chosen].astype(np.intp)
        self.echo = points["echo"][chosen].astype(np.intp)
        self.two_echoes = bool(self.echo.any())
        self.point_range = range_m[chosen].astype(np.float32)
        self.tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * self.point_range)
        self.offsets = [
            (d_ring, d_column)
            for d_ring in range(-ring_half, ring_half + 1)
            for d_column in range(-column_half, column_half + 1)
            if d_ring or d_column
        ]
        self.range_image = np.full(2 * self.plane, np.nan, dtype=np.float32)
        own = self.slot(np.arange(len(self.echo)))
        self.range_image[own] = self.point_range
        self.log_reflectivity: npt.NDArray[np.float32] | None = None
        self.reflectivity_image = np.zeros(0, dtype=np.float32)
        self.reflectivity_tol = params.reflectivity_tol
        if params.reflectivity:
            self.log_reflectivity = np.log(np.maximum(points["reflectivity"][chosen], 1).astype(np.float32))
            self.reflectivity_image = np.zeros(2 * self.plane, dtype=np.float32)
            self.reflectivity_image[own] = self.log_reflectivity

    def slot(self, which: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
        """Flat image index of the points ``which`` (their own echo)."""
        slots: npt.NDArray[np.intp] = (
            self.echo[which] * self.plane + self.ring[which] * self.columns + self.column[which]
        )
        return slots

    def count(
        self, ranges: npt.NDArray[np.float32], which: npt.NDArray[np.intp] | None = None
    ) -> tuple[npt.NDArray[np.int16], npt.NDArray[np.int16]]:
        """Per point (of ``which``, default all): neighbours in ``ranges`` that agree, and neighbours present."""
        chosen = np.arange(len(self.echo)) if which is None else which
        echoes = 2 if self.two_echoes else 1  # no second-echo foreground: one plane to look at
        point_range = np.tile(self.point_range[chosen], echoes)
        tolerance = np.tile(self.tolerance[chosen], echoes)
        reflectivity = None if self.log_reflectivity is None else np.tile(self.log_reflectivity[chosen], echoes)
        base = self.ring[chosen] * self.columns
        agreeing = np.zeros(echoes * len(chosen), dtype=np.int16)
        present = np.zeros(echoes * len(chosen), dtype=np.int16)
        for d_ring, d_column in self.offsets:
            pixel = base + d_ring * self.columns + (self.column[chosen] + d_column) % self.columns
            index = np.concatenate([pixel, pixel + self.plane]) if echoes == 2 else pixel
            values = ranges.take(index)
            present += ~np.isnan(values)
            agrees = np.abs(values - point_range) < tolerance
            if reflectivity is not None:  # only where the ranges agree (few): their reflectivities too
                where = np.flatnonzero(agrees)
                differ = (
                    np.abs(self.reflectivity_image.take(index[where]) - reflectivity[where]) >= self.reflectivity_tol
                )
                agrees[where[differ]] = False
            agreeing += agrees
        half = len(chosen)
        if echoes == 1:
            return agreeing, present
        return agreeing[:half] + agreeing[half:], present[:half] + present[half:]


@dataclass(frozen=True, slots=True)
class SolidImage:
    """The solid-object returns of the previous sweep as range and log-reflectivity images (both echoes)."""

    range_m: npt.NDArray[np.float32]  # (2, rings + 2 * pad, columns), NaN where no solid return
    log_reflectivity: npt.NDArray[np.float32]
    pad: int
    near: npt.NDArray[np.bool_]  # (rings, columns): a solid return within the persistence window

    @classmethod
    def of(
        cls, frame: Frame, solid: npt.NDArray[np.bool_], shape: tuple[int, int], params: PrelabelParams
    ) -> SolidImage:
        """The ``solid`` points of a labeled ``frame`` (``shape``: the reference's rings and columns)."""
        points = frame.points
        pad = params.persistence_window[0]
        chosen = solid & (points["echo"] < 2) & (points["ring"] < shape[0]) & (points["column"] < shape[1])
        ring = points["ring"][chosen].astype(np.intp) + pad
        column = points["column"][chosen].astype(np.intp)
        echo = points["echo"][chosen].astype(np.intp)
        range_image = np.full((2, shape[0] + 2 * pad, shape[1]), np.nan, dtype=np.float32)
        range_image[echo, ring, column] = points["range_mm"][chosen] / np.float32(1000.0)
        reflectivity = np.zeros_like(range_image)
        reflectivity[echo, ring, column] = np.log(np.maximum(points["reflectivity"][chosen], 1).astype(np.float32))
        mask = np.zeros(shape, dtype=np.uint8)
        mask[ring - pad, column] = 1
        window = (2 * pad + 1, 2 * params.persistence_window[1] + 1)
        near = ndimage.maximum_filter(mask, size=window, mode=("constant", "wrap")).astype(bool)
        return cls(range_image, reflectivity, pad, near)


def persisting_solid(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    candidates: npt.NDArray[np.bool_],
    previous: SolidImage,
    params: PrelabelParams,
) -> npt.NDArray[np.bool_]:
    """Of ``candidates``, the points next to a solid return of the previous sweep at about their range.

    A person or a cart moves as one piece, at walking speed: a fragment too
    small for a component this sweep (its pixels dropped out) continues what
    the coherence cue called solid a sweep ago, within ``persistence_window``
    pixels and ``persistence_tol_m`` in range (and the reflectivity tolerance
    when the reflectivity cue is on). Only the previous sweep's coherent
    components seed it, never its own finds, so it cannot creep into a plume.
    """
    points = frame.points
    result = np.zeros(frame.n_points, dtype=bool)
    rings, columns = previous.range_m.shape[1] - 2 * previous.pad, previous.range_m.shape[2]
    index = np.flatnonzero(candidates & (points["ring"] < rings) & (points["column"] < columns))
    index = index[previous.near[points["ring"][index], points["column"][index]]]  # only next to last sweep's solids
    if len(index) == 0:
        return result
    ring = points["ring"][index].astype(np.intp) + previous.pad
    column = points["column"][index].astype(np.intp)
    point_range = range_m[index].astype(np.float32)
    log_reflectivity = np.log(np.maximum(points["reflectivity"][index], 1).astype(np.float32))
    found = np.zeros(len(index), dtype=bool)
    ring_half, column_half = params.persistence_window
    for d_ring in range(-ring_half, ring_half + 1):
        for d_column in range(-column_half, column_half + 1):
            at = (slice(None), ring + d_ring, (column + d_column) % columns)
            agrees = np.abs(previous.range_m[at] - point_range) < params.persistence_tol_m
            if params.reflectivity:
                agrees &= np.abs(previous.log_reflectivity[at] - log_reflectivity) < params.reflectivity_tol
            found |= agrees.any(axis=0)
    result[index] = found
    return result
