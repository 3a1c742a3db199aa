"""Static-sensor cues that revise the range test: the second return and spatial coherence.

"Differs from the reference" is not "dust": people and carts that come in after
the reference are foreground too. These cues look at the foreground itself.
"""

from __future__ import annotations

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
) -> npt.NDArray[np.bool_]:
    """Foreground points on a connected, smooth surface (a person, a cart): solid objects, not dust.

    Dust is speckle: the ranges of neighbouring dust returns disagree, since
    each return comes from anywhere in the plume along its beam. A point with
    at least ``coherence_min_neighbours`` foreground neighbours (either echo,
    in the ``coherence_window``) within ``max(coherence_tol_abs_m,
    coherence_tol_rel * range)`` is a core point; core points and the
    foreground points agreeing with one are grown into 8-connected components,
    and components of at least ``min_component_points`` pixels are solid.
    ``shape`` is the sensor's (rings, columns): columns wrap around at its width.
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
    pad = params.coherence_window[0]
    point_range = range_m[chosen].astype(np.float32)
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    image = np.full((2, rings + 2 * pad, columns), np.nan, dtype=np.float32)  # rings padded: no wrap there
    image[echo, ring + pad, column] = point_range
    offsets = [
        (d_ring, d_column)
        for d_ring in range(-pad, pad + 1)
        for d_column in range(-params.coherence_window[1], params.coherence_window[1] + 1)
        if d_ring or d_column
    ]
    # only the foreground points are visited: each against its neighbours' two echoes (flat pixel indices)
    row = (ring + pad) * columns
    shifted_columns = {d_column: (column + d_column) % columns for _, d_column in offsets}
    neighbours = [row + d_ring * columns + shifted_columns[d_column] for d_ring, d_column in offsets]
    flat = image.reshape(2, -1)
    agreeing = np.zeros(len(point_range), dtype=np.int16)
    for index in neighbours:
        agreeing += (np.abs(flat[:, index] - point_range) < tolerance).sum(axis=0, dtype=np.int16)
    core = agreeing >= params.coherence_min_neighbours
    member = core.copy()
    core_flat = np.full_like(flat, np.nan)
    core_flat[echo[core], row[core] + column[core]] = point_range[core]
    for index in neighbours:
        member |= (np.abs(core_flat[:, index] - point_range) < tolerance).any(axis=0)
    mask = np.zeros((rings, columns), dtype=bool)
    mask[ring[member], column[member]] = True
    components, count = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    sizes = np.bincount(components.ravel(), minlength=count + 1)
    big = sizes >= params.min_component_points
    big[0] = False
    solid[chosen] = member & big[components[ring, column]]
    return solid


# --------------------------------------------------------------------------- moving sensor
