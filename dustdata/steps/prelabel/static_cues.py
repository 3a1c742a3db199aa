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
    echo = points["echo"][chosen].astype(np.intp)
    rings, columns = max(shape[0], int(ring.max()) + 1), max(shape[1], int(column.max()) + 1)
    ring_half, column_half = params.coherence_window
    point_range = range_m[chosen].astype(np.float32)
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    image = np.full((2, rings + 2 * ring_half, columns), np.nan, dtype=np.float32)  # rings padded: no wrap there
    image[echo, ring + ring_half, column] = point_range
    offsets = [
        (d_ring, d_column)
        for d_ring in range(-ring_half, ring_half + 1)
        for d_column in range(-column_half, column_half + 1)
        if d_ring or d_column
    ]
    # only the foreground points are visited: each against its neighbours' two echoes (flat pixel indices)
    row = (ring + ring_half) * columns
    shifted_columns = {d_column: (column + d_column) % columns for _, d_column in offsets}
    neighbours = [row + d_ring * columns + shifted_columns[d_column] for d_ring, d_column in offsets]
    flat = image.reshape(2, -1)
    agree = _Agreement(point_range, tolerance, echo, row + column, flat.shape)
    if params.reflectivity:
        agree.add_reflectivity(points["reflectivity"][chosen], params.reflectivity_tol)
    agreeing = np.zeros(len(point_range), dtype=np.int16)
    present = np.zeros(len(point_range), dtype=np.int16)
    for index in neighbours:
        present += (~np.isnan(flat[:, index])).sum(axis=0, dtype=np.int16)
        agreeing += agree.with_neighbours(flat, index).sum(axis=0, dtype=np.int16)
    eligible = np.ones(len(point_range), dtype=bool) if dust_proof is None else ~dust_proof[chosen]
    core = eligible & (agreeing >= params.coherence_min_neighbours) & (agreeing >= params.coherence_min_share * present)
    member = core.copy()
    core_flat = np.full_like(flat, np.nan)
    core_flat[echo[core], row[core] + column[core]] = point_range[core]
    for index in neighbours:
        member |= agree.with_neighbours(core_flat, index).any(axis=0)
    member &= eligible
    mask = np.zeros((rings, columns), dtype=np.uint8)
    mask[ring[member], column[member]] = 1
    link = (2 * ((ring_half + 1) // 2) + 1, 2 * ((column_half + 1) // 2) + 1)
    linked = ndimage.maximum_filter(mask, size=link, mode=("constant", "wrap"))
    components, count = ndimage.label(linked, structure=np.ones((3, 3), dtype=bool))
    member_component = components[ring[member], column[member]]
    sizes = np.bincount(member_component, minlength=count + 1)
    big = sizes >= params.min_component_points
    big[0] = False
    flags = np.zeros(len(point_range), dtype=bool)
    flags[member] = big[member_component]
    solid[chosen] = flags
    return solid


class _Agreement:
    """Whether foreground points agree with the neighbours at given pixels: in range and, optionally, reflectivity.

    A solid surface returns at about one reflectivity (a dark coat, a hi-vis
    vest); dust returns vary with how much of the beam the particles fill, so
    two dust returns that agree in range by chance mostly differ in it.
    """

    def __init__(
        self,
        point_range: npt.NDArray[np.float32],
        tolerance: npt.NDArray[np.float32],
        echo: npt.NDArray[np.intp],
        pixel: npt.NDArray[np.intp],
        shape: tuple[int, ...],
    ) -> None:
        self.point_range = point_range
        self.tolerance = tolerance
        self.echo = echo
        self.pixel = pixel
        self.shape = shape
        self.log_reflectivity: npt.NDArray[np.float32] | None = None
        self.image: npt.NDArray[np.float32] | None = None
        self.reflectivity_tol = 0.0

    def add_reflectivity(self, reflectivity: npt.NDArray[np.uint16], tolerance: float) -> None:
        """Also require log reflectivities within ``tolerance`` (sources without reflectivity: all zero, all agree)."""
        self.log_reflectivity = np.log(np.maximum(reflectivity, 1).astype(np.float32))
        self.image = np.zeros(self.shape, dtype=np.float32)
        self.image[self.echo, self.pixel] = self.log_reflectivity
        self.reflectivity_tol = tolerance

    def with_neighbours(self, ranges: npt.NDArray[np.float32], index: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
        """(2, N): whether each point agrees with the two echoes of the pixel ``index`` in ``ranges``."""
        agrees: npt.NDArray[np.bool_] = np.abs(ranges[:, index] - self.point_range) < self.tolerance
        if self.image is not None and self.log_reflectivity is not None:
            agrees &= np.abs(self.image[:, index] - self.log_reflectivity) < self.reflectivity_tol
        return agrees


@dataclass(frozen=True, slots=True)
class SolidImage:
    """The solid-object returns of the previous sweep as range and log-reflectivity images (both echoes)."""

    range_m: npt.NDArray[np.float32]  # (2, rings + 2 * pad, columns), NaN where no solid return
    log_reflectivity: npt.NDArray[np.float32]
    pad: int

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
        return cls(range_image, reflectivity, pad)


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
