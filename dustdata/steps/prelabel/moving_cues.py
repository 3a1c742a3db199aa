"""Moving-sensor cues that revise the map's support test.

- the **local surface model**: dust hugging a surface is within ``zeta_m`` of
  map points but off the surface they sample (distance along the map's
  normal);
- the **second return**: dust is semi-transparent, so a second return on the
  map behind a first return marks that first return as dust;
- **solid objects**: people and vehicles the reference never saw are
  foreground too. A surface that persists across sweeps in the world frame
  (parked objects stay put; dust moves and flickers) or that is smooth in the
  range image seeds its 3-D component, and seeded components are not dust;
- **continued objects** (:mod:`dustdata.steps.prelabel.moving_continuity`): a
  solid object does not vanish between two sweeps.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from dustdata.frame import UNKNOWN_INDEX
from dustdata.steps.prelabel.moving_components import components, neighbourhood_share, pairs_within
from dustdata.steps.prelabel.moving_continuity import ContinuedObjects, seen_through
from dustdata.steps.prelabel.params import Cue
from dustdata.steps.prelabel.static_cues import solid_foreground
from dustdata.steps.prelabel.voxels import (
    CellIndex,
    axes_cells,
    neighbour_keys,
    pack_axes,
    voxel_keys,
)

if TYPE_CHECKING:
    from collections.abc import Mapping
    from typing import Any

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams

#: Neighbours (current and previous sweeps) whose spread tells a persistent surface.
_PERSISTENCE_NEIGHBOURS = 24
#: Nearest neighbours that tell most thick neighbourhoods before the search for all 24 (:func:`_thick_nearest`);
#: the candidates they tell thick leave the pool (12 tell more thick, and more solid returns stay dust).
_SCREEN_NEIGHBOURS = 8
#: Fewest neighbours a local plane is fitted to.
_MIN_PLANE_POINTS = 3
#: The 26 cells around a cell, nearest first.
_NEAREST_FIRST = sorted(
    (offset for offset in itertools.product((-1, 0, 1), (-1, 0, 1), (-1, 0, 1)) if any(offset)),
    key=lambda offset: sum(abs(step) for step in offset),
)
#: The key steps to those cells (:func:`neighbour_keys`): the 6 faces, 12 edges and 8 corners.
_NEAREST_FIRST_STEPS = np.concatenate(
    [neighbour_keys(np.zeros(1, dtype=np.int64), offset) for offset in _NEAREST_FIRST]
)


def local_thickness(
    points: npt.NDArray[np.float64], neighbours: npt.NDArray[np.intp], valid: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """Thickness (smallest standard deviation, PCA) of each row's neighbours; ``valid`` marks the slots in use.

    One masked pass for every row: the rows it is called for are few (those
    the persistence screen leaves open), and multiplying by one changes no bit.
    """
    count = np.maximum(valid.sum(axis=1), 1)[:, np.newaxis]
    weight = valid[..., np.newaxis]
    gathered = points.take(np.where(valid, neighbours, 0), axis=0) * weight
    mean = gathered.sum(axis=1) / count
    gathered -= mean[:, np.newaxis, :]
    gathered *= weight
    return _thickness(gathered, count)


def _thickness(centred: npt.NDArray[np.float64], count: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """Smallest standard deviation of each row's ``centred`` points (unused slots zero), ``count`` of them."""
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    moments = np.stack([(centred[..., i] * centred[..., j]).sum(axis=1) for i, j in pairs], axis=1) / count
    return np.sqrt(np.maximum(smallest_eigenvalue(moments), 0.0))


def smallest_eigenvalue(moments: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Smallest eigenvalue of symmetric 3 x 3 matrices given as (xx, yy, zz, xy, xz, yz) rows, in closed form.

    The trigonometric solution of the characteristic cubic: much faster than a
    batched ``eigh`` for the few thousand small matrices of a sweep. Each
    intermediate is computed once, in place where it can be: the few
    thousand rows make the calls, not the arithmetic, the cost.
    """
    xx, yy, zz, xy, xz, yz = np.ascontiguousarray(moments.T)
    mean = xx + yy
    mean += zz
    mean /= 3.0
    a, b, c = xx - mean, yy - mean, zz - mean
    spread = a * a
    spread += b * b
    spread += c * c
    off = xy * xy
    off += xz * xz
    off += yz * yz
    off *= 2.0
    spread += off
    spread /= 6.0
    np.sqrt(spread, out=spread)
    positive = spread > 0
    scale = np.where(positive, spread, 1.0)
    a /= scale
    b /= scale
    c /= scale
    d, e, f = xy / scale, xz / scale, yz / scale
    half_det = a * (b * c - f * f)
    half_det -= d * (d * c - f * e)
    half_det += e * (d * f - b * e)
    half_det /= 2.0
    np.clip(half_det, -1.0, 1.0, out=half_det)
    angle = np.arccos(half_det, out=half_det)
    angle /= 3.0
    angle += 2.0 * np.pi / 3.0
    np.cos(angle, out=angle)
    angle *= 2.0 * spread
    angle += mean
    smallest: npt.NDArray[np.float64] = np.where(positive, angle, mean)
    return smallest


@dataclass(frozen=True, slots=True)
class LocalSurfaces:
    """Per map cell of ``cell_m``, the plane the map points of the 3 x 3 x 3 cells around it fit.

    Computed once when the reference is built, from per-cell point moments
    (count, sums, sums of products: one pass, no neighbour search); a
    return's distance to the surface is ``|normal . p - offset|`` of its cell.
    """

    keys: npt.NDArray[np.int64]
    normals: npt.NDArray[np.float32]
    offsets: npt.NDArray[np.float64]
    thickness_m: npt.NDArray[np.float32]
    cell_m: float
    #: ``normals`` axis by axis (3, cells): a point's normal is three gathers from contiguous rows.
    normal_axes: npt.NDArray[np.float32] = field(init=False, repr=False, compare=False)
    #: ``keys`` indexed for look-ups.
    index: CellIndex = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "normal_axes", np.ascontiguousarray(self.normals.T))
        object.__setattr__(self, "index", CellIndex.build(self.keys))

    @classmethod
    def build(cls, map_points: npt.NDArray[np.float64], cell_m: float) -> LocalSurfaces:
        """Sum the moments of each cell's neighbourhood and take its covariance's eigenvectors."""
        origin = map_points.mean(axis=0) if len(map_points) else np.zeros(3)
        local = map_points - origin  # moments about the map's centre keep float64 precise
        keys, inverse = np.unique(voxel_keys(map_points, cell_m), return_inverse=True)
        pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
        weights = [None, *(local[:, axis] for axis in range(3)), *(local[:, i] * local[:, j] for i, j in pairs)]
        moments: npt.NDArray[np.float64] = np.stack(
            [np.bincount(inverse, weights=w, minlength=len(keys)) for w in weights], axis=1
        )
        summed = _neighbourhood_sums(keys, moments)
        count = np.maximum(summed[:, 0], 1.0)
        mean = summed[:, 1:4] / count[:, np.newaxis]
        covariance = np.empty((len(keys), 3, 3))
        for column, (i, j) in enumerate(pairs):
            covariance[:, i, j] = covariance[:, j, i] = summed[:, 4 + column] / count - mean[:, i] * mean[:, j]
        eigenvalues, eigenvectors = np.linalg.eigh(covariance)
        normals = eigenvectors[:, :, 0]
        normals[summed[:, 0] < _MIN_PLANE_POINTS] = np.nan
        offsets = np.einsum("ij,ij->i", normals, mean + origin)
        thickness = np.sqrt(np.maximum(eigenvalues[:, 0], 0.0))
        return cls(keys, normals.astype(np.float32), offsets, thickness.astype(np.float32), cell_m)

    def distance(self, axes: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Each point's distance along its cell's normal and the cell's thickness (NaN: no plane in that cell).

        Points (3, n), axis by axis.
        """
        if len(self.keys) == 0:
            return np.full(axes.shape[1], np.nan), np.full(axes.shape[1], np.nan)
        cells = axes_cells(axes, self.cell_m)
        slot, hit = self.index.find(cells)
        missing = np.flatnonzero(~hit)
        if len(missing):  # a point in an empty cell takes the plane of the nearest cell around (the first hit)
            around_keys = pack_axes(cells.take(missing, axis=1))[:, np.newaxis] + _NEAREST_FIRST_STEPS  # they wrap
            found, now = self.index.find_packed(around_keys.ravel())  # all 26 at once: few points are missing
            found, now = found.reshape(len(missing), -1), now.reshape(len(missing), -1)
            around = now.any(axis=1)
            slot[missing[around]] = found[around, now[around].argmax(axis=1)]
            missing = missing[~around]
        x, y, z = axes
        normal_x, normal_y, normal_z = self.normal_axes  # every point (most have a plane): no masks
        along = x * normal_x.take(slot)  # the dot product in the order einsum sums it (x, z, y): bit-identical
        along += z * normal_z.take(slot)
        along += y * normal_y.take(slot)
        along -= self.offsets.take(slot)
        np.abs(along, out=along)
        thickness = self.thickness_m.take(slot).astype(np.float64)
        along[missing] = np.nan
        thickness[missing] = np.nan
        return along, thickness


def _neighbourhood_sums(keys: npt.NDArray[np.int64], moments: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Per cell (sorted unique ``keys``), the sum of the ``moments`` rows of the 3 x 3 x 3 cells around it.

    Each row is summed offset by offset in ``itertools.product`` order. An
    absent neighbour adds a row of zeros (a spare last row): ``x + 0.0`` is
    ``x`` (no sum of moments is ``-0.0``), and one gather and one add a
    neighbour beat a scatter into the rows found. The cells around are found
    in the keys' :class:`CellIndex` (wrapped keys as :func:`find_keys` finds them).
    """
    index = CellIndex.build(keys)
    padded = np.concatenate([moments, np.zeros((1, moments.shape[1]))])
    absent = len(moments)
    summed = np.zeros_like(moments)
    for offset in itertools.product((-1, 0, 1), (-1, 0, 1), (-1, 0, 1)):
        if offset == (0, 0, 0):
            summed += moments  # every cell is its own neighbour: no search
            continue
        slot, hit = index.find_packed(neighbour_keys(keys, offset))
        summed += padded.take(np.where(hit, slot, absent), axis=0)
    return summed


def off_surface(
    axes: npt.NDArray[np.float64],
    range_m: npt.NDArray[np.float64],
    surfaces: LocalSurfaces,
    params: PrelabelParams,
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    """Which points lie off the map's local surface, and their distance along its normal.

    The margin is ``max(surface_margin_abs_m, surface_margin_rel * range,
    surface_thickness_factor * thickness)``: range noise and the map's point
    spacing grow with range, and a rough or curved patch of the map (an edge,
    a corner) is thicker than its fitted plane says. Points in cells without
    map points are not off the surface (no plane to tell). Points (3, n), axis by axis.
    """
    along, thickness = surfaces.distance(axes)
    margin = np.maximum(
        np.maximum(params.surface_margin_abs_m, params.surface_margin_rel * range_m),
        params.surface_thickness_factor * thickness,
    )
    with np.errstate(invalid="ignore"):
        off: npt.NDArray[np.bool_] = along > margin
    return off, along


def second_return_gap(
    frame: Frame, range_m: npt.NDArray[np.float64], seconds: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """Per point, how much farther along its beam the pixel's second return (one of ``seconds``) is.

    NaN for second returns, points without a (ring, column) and first returns
    whose pixel has no second return among ``seconds``.
    """
    points = frame.points
    gap = np.full(frame.n_points, np.nan)
    echo = points["echo"]
    known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    second = np.flatnonzero(known & seconds & (echo == 1))
    if len(second) == 0:
        return gap
    first = np.flatnonzero(known & (echo == 0))
    shape = (int(points["ring"][known].max()) + 1, int(points["column"][known].max()) + 1)
    behind = np.full(shape, np.nan)
    behind[points["ring"][second], points["column"][second]] = range_m[second]
    gap[first] = behind[points["ring"][first], points["column"][first]] - range_m[first]
    return gap


def behind_veil(
    frame: Frame, range_m: npt.NDArray[np.float64], candidates: npt.NDArray[np.bool_], params: PrelabelParams
) -> npt.NDArray[np.bool_]:
    """Second returns among ``candidates`` well behind their pixel's first return, a candidate too, on a surface.

    Dust is semi-transparent: the beam goes on through it and returns from the
    surface behind. When that surface is not on the map either, it is something
    the reference never saw, seen through the dust (a dark-clad walker in the
    plume, whose own first returns are few), not more dust. A dense plume
    echoes twice, though, its second echo deeper in the dust: so, unless
    ``behind_veil_min_agreeing`` is 0, the return behind counts only where the
    candidates around it in the range image (either echo) look like a surface.
    """
    points = frame.points
    result = np.zeros(frame.n_points, dtype=bool)
    known = candidates & (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    second = np.flatnonzero(known & (points["echo"] == 1))
    if len(second) == 0:
        return result
    first = np.flatnonzero(known & (points["echo"] == 0))
    shape = (int(points["ring"][known].max()) + 1, int(points["column"][known].max()) + 1)
    front = np.full(shape, np.nan)
    front[points["ring"][first], points["column"][first]] = range_m[first]
    with np.errstate(invalid="ignore"):
        behind = range_m[second] - front[points["ring"][second], points["column"][second]] >= params.behind_veil_gap_m
    second = second[behind]
    if params.behind_veil_min_agreeing > 0 and len(second):
        second = second[_on_surface(points, range_m, np.flatnonzero(known), second, params)]
    result[second] = True
    return result


def _on_surface(
    points: Mapping[str, npt.NDArray[Any]],
    range_m: npt.NDArray[np.float64],
    chosen: npt.NDArray[np.intp],
    tested: npt.NDArray[np.intp],
    params: PrelabelParams,
) -> npt.NDArray[np.bool_]:
    """Which ``tested`` returns look like an opaque surface among the ``chosen`` returns around them.

    Around a surface, ``behind_veil_min_agreeing`` returns lie at its range and
    none lies more than ``behind_veil_gap_m`` behind it (nothing is seen through
    it); a second echo from inside a plume has the plume's other echoes around
    it, in front and behind.
    """
    rings, columns = params.map_coherence_window
    ring = points["ring"].astype(np.intp) + rings
    column = points["column"].astype(np.intp)
    width = int(column[chosen].max()) + 1
    image = np.full((2, int(ring[chosen].max()) + rings + 1, width), np.nan, dtype=np.float32)
    image[points["echo"][chosen].astype(np.intp).clip(0, 1), ring[chosen], column[chosen]] = range_m[chosen]
    own = range_m[tested].astype(np.float32)
    tol = (params.map_coherence_tol_abs_m + params.map_coherence_tol_rel * own).astype(np.float32)
    offsets = np.array(
        [(d_ring, d_column) for d_ring in range(-rings, rings + 1) for d_column in range(-columns, columns + 1)],
        dtype=np.intp,
    )
    offsets = offsets[np.any(offsets != 0, axis=1)]  # every neighbour at once: (2, offsets, tested)
    neighbour = image[:, ring[tested] + offsets[:, :1], (column[tested] + offsets[:, 1:]) % width] - own
    agreeing = (np.abs(neighbour) <= tol).sum(axis=(0, 1))
    deeper = (neighbour > tol + params.behind_veil_gap_m).sum(axis=(0, 1))
    result: npt.NDArray[np.bool_] = (agreeing >= params.behind_veil_min_agreeing) & (deeper == 0)
    return result


def vertical_surfaces(frame: Frame, candidates: npt.NDArray[np.bool_], params: PrelabelParams) -> npt.NDArray[np.bool_]:
    """Candidates on an upright surface: others above or below in the range image at the same horizontal distance.

    People, carts and vehicles stand upright, so the beams of one column that
    hit them return at the same distance from the sensor's vertical axis
    (the sensor frame's z is up). Counted over the candidates up to
    ``vertical_rings`` rings away in the same and the adjacent columns
    (either way round: dark objects leave pixels empty); a point with
    ``vertical_min_agreeing`` within ``vertical_tol_m`` is on one. Dust's
    returns scatter in depth.
    """
    points = frame.points
    chosen = np.flatnonzero(candidates & (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX))
    result = np.zeros(frame.n_points, dtype=bool)
    if len(chosen) == 0:
        return result
    reach = params.vertical_rings
    ring = points["ring"][chosen].astype(np.intp)
    ring += reach - ring.min()  # the image holds the candidates' rings only, ``reach`` rings of margin
    column = points["column"][chosen].astype(np.intp)
    columns = int(column.max()) + 2  # a column more, always empty: the wrap of column 0 finds nothing
    plane = (int(ring.max()) + reach + 1) * columns
    horizontal = np.hypot(points["x"][chosen], points["y"][chosen]).astype(np.float32)
    pixel = ring * columns
    pixel += column
    image = np.full(2 * plane, np.nan, dtype=np.float32)  # flat (echo, ring, column): one gather below
    image[points["echo"][chosen].astype(np.intp).clip(0, 1) * plane + pixel] = horizontal
    d_ring = np.array([*range(-reach, 0), *range(1, reach + 1)], dtype=np.intp)[:, np.newaxis, np.newaxis]
    d_column = np.stack([(column - 1) % columns - column, np.zeros_like(column), np.ones_like(column)])
    at = pixel + d_column + d_ring * columns  # (rings, 3 columns, n)
    neighbour = image.take(np.concatenate([at, at + plane]).reshape(-1, len(chosen)))  # (offsets, n)
    neighbour -= horizontal
    np.abs(neighbour, out=neighbour)
    close = neighbour < params.vertical_tol_m
    counter = np.uint8 if len(close) < np.iinfo(np.uint8).max else np.intp  # bytes count fastest where they can
    agreeing = close.view(np.uint8).sum(axis=0, dtype=counter)
    result[chosen] = agreeing >= params.vertical_min_agreeing
    return result


def map_coherence_params(params: PrelabelParams) -> PrelabelParams:
    """The coherence parameters a moving sensor's range image is tested with (``map_coherence_*``).

    The count rule, without the static cue's share rule and reflectivity: the moving seeds are
    checked against their 3-D neighbourhood afterwards, and the static defaults (tuned for
    dropouts of dark surfaces seen from a fixed pixel) marked a moving sensor's dust cloud solid.
    """
    return replace(
        params,
        coherence_window=params.map_coherence_window,
        coherence_tol_abs_m=params.map_coherence_tol_abs_m,
        coherence_tol_rel=params.map_coherence_tol_rel,
        coherence_min_neighbours=params.map_coherence_min_neighbours,
        coherence_min_share=0.0,
        min_component_points=params.map_coherence_min_points,
        reflectivity=False,
    )


class SolidObjects:
    """Tells solid objects among one recording's dust candidates, frame by frame (frames in order).

    It keeps the dust candidates of the last ``persistence_frames`` sweeps in
    the world frame, less those its screen told thick there (they are not on a
    surface, and they are most of a plume). A candidate whose neighbourhood
    over those sweeps and this one (up to 24 neighbours within
    ``persistence_radius_m``, at least ``persistence_min_neighbours``) is a
    thin surface (at most ``persistence_thickness_m`` thick) **persists**: a
    parked vehicle is sampled at the same place sweep after sweep, dust
    returns scatter through the plume. Candidates smooth in the range image (``solid_foreground``) or
    on an upright surface (:func:`vertical_surfaces`) are seeds too, and so
    are **opaque** components (links up to ``component_link_m``): at least
    ``opaque_min_points`` first returns and not one with a second return
    (dust is semi-transparent; only in sweeps that have second returns).
    Seeds count by their share of each candidate's ``seed_radius_m``
    neighbourhood (a seed in a dense plume is one of many): a candidate with
    ``point_seed_share`` seeds around it, a seed with ``component_seed_share``
    around it, and the components of which ``component_seed_share`` of the
    points have that many around them are solid.
    """

    def __init__(self, params: PrelabelParams) -> None:
        """Start a recording: no previous sweeps."""
        self.params = params
        self.coherence_params = map_coherence_params(params)  # once, not a dataclass copy per sweep
        self.history: deque[npt.NDArray[np.float64]] = deque(maxlen=max(params.persistence_frames, 0))
        self.continued = ContinuedObjects(params)

    def __call__(
        self,
        frame: Frame,
        axes: npt.NDArray[np.float64],
        range_m: npt.NDArray[np.float64],
        candidates: npt.NDArray[np.bool_],
    ) -> npt.NDArray[np.uint8]:
        """Per point the cue that found it solid among ``candidates`` (``Cue.NONE`` where none did).

        ``axes``: the frame's world points (3, n), axis by axis.
        """
        params = self.params
        index = np.flatnonzero(candidates)
        decided = np.full(frame.n_points, Cue.NONE, dtype=np.uint8)
        candidate_axes = axes.take(index, axis=1)
        points = np.ascontiguousarray(candidate_axes.T)  # rows for the k-d trees
        persistent, thick = self._persistent(points)
        self.history.append(points[~thick])
        if len(index) == 0:
            self.continued(frame, index, points, decided, np.zeros(0, dtype=np.int32), np.zeros(0, dtype=bool))
            return decided
        coherent = np.zeros(len(index), dtype=bool)
        if params.map_coherence:
            smooth = solid_foreground(frame, range_m, candidates, self.coherence_params)
            coherent = (smooth | vertical_surfaces(frame, candidates, params))[index]
        tree = cKDTree(points)  # one tree and one pair search for the components and the seed shares
        linked, around = pairs_within(tree, candidate_axes, params.component_link_m, params.seed_radius_m)
        component = components(len(index), linked)
        sizes = np.bincount(component)
        opaque = np.zeros(len(sizes), dtype=bool)
        see_through = seen_through(frame, index)  # the opaque test's and the continuity's: computed once
        if params.opaque_min_points > 0 and np.any(frame.points["echo"] == 1):
            opaque = (sizes >= params.opaque_min_points) & (np.bincount(component, weights=see_through) == 0)
        veiled = np.zeros(len(index), dtype=bool)
        if params.map_behind_veil:
            veiled = behind_veil(frame, range_m, candidates, params)[index]
        direct = persistent | coherent | opaque[component] | veiled
        share = neighbourhood_share(len(index), around, direct)
        seeded = share >= params.component_seed_share
        solid = (np.bincount(component, weights=seeded) / sizes >= params.component_seed_share) | opaque
        cue = np.where(
            np.bincount(component, weights=persistent) > 0,
            Cue.PERSISTENT_SURFACE,
            np.where(opaque, Cue.OPAQUE, Cue.MAP_COHERENCE),
        )
        alone = (share >= params.point_seed_share) | (direct & seeded)
        decided[index] = np.where(solid[component] | alone, cue[component], Cue.NONE)
        decided[index[veiled]] = Cue.BEHIND_VEIL
        self.continued(frame, index, points, decided, component, see_through)
        return decided

    def _persistent(self, points: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """Candidates on a thin surface made of this sweep's and the previous sweeps' candidates, and the screened.

        Most candidates are told thick by their nearest ``_SCREEN_NEIGHBOURS``
        alone (:func:`_thick_nearest`, exact: the second array); only the
        rest are searched for all 24 neighbours.
        """
        params = self.params
        thin = np.zeros(len(points), dtype=bool)
        thick = np.zeros(len(points), dtype=bool)
        if not self.history or len(points) == 0:
            return thin, thick
        pool = np.concatenate([*self.history, points])
        tree = cKDTree(pool, balanced_tree=False, compact_nodes=False)
        count = min(_PERSISTENCE_NEIGHBOURS, len(pool))
        open_rows = np.arange(len(points))
        if params.persistence_min_neighbours <= _SCREEN_NEIGHBOURS + 1 < count:
            distance, neighbours = tree.query(
                points, k=_SCREEN_NEIGHBOURS + 1, distance_upper_bound=params.persistence_radius_m
            )
            crowded = np.isfinite(distance).sum(axis=1) >= params.persistence_min_neighbours
            thick = crowded & _thick_nearest(pool, distance, neighbours, count, params)
            open_rows = np.flatnonzero(crowded & ~thick)
        if len(open_rows) == 0:
            return thin, thick
        reach = params.persistence_radius_m
        distance, neighbours = tree.query(points.take(open_rows, axis=0), k=count, distance_upper_bound=reach)
        valid = np.isfinite(np.asarray(distance).reshape(len(open_rows), -1))
        crowded = np.flatnonzero(valid.sum(axis=1) >= params.persistence_min_neighbours)
        neighbours = np.asarray(neighbours).reshape(len(open_rows), -1)[crowded]  # the others cannot persist
        thin[open_rows[crowded]] = local_thickness(pool, neighbours, valid[crowded]) <= params.persistence_thickness_m
        return thin, thick


def _thick_nearest(
    pool: npt.NDArray[np.float64],
    distance: npt.NDArray[np.float64],
    neighbours: npt.NDArray[np.intp],
    count: int,
    params: PrelabelParams,
) -> npt.NDArray[np.bool_]:
    """Rows whose ``count`` nearest neighbours in reach are surely thicker than ``persistence_thickness_m``.

    ``distance`` and ``neighbours`` hold fewer neighbours than ``count``.
    Where all are in reach, those strictly nearer than the last are among the
    ``count`` nearest whatever the ties; where some are not, the ones in reach
    are all there is. Such a subset S of the neighbourhood N scatters about
    its own mean no more than N does about N's: ``|N| var_N >= |S| var_S`` in
    every direction, so ``|N| lambda_min(N) >= |S| lambda_min(S)``. A row is
    thick where ``|S| lambda_min(S)`` exceeds ``|N|`` (``count``, or ``|S|``
    where S is all there is) times the squared limit, with a margin far above
    rounding; rows with ties are left open. Both kinds of row in one pass.
    """
    reached = np.isfinite(distance)
    everyone = reached[:, -1]
    rows = np.flatnonzero(~everyone | (distance[:, -2] < distance[:, -1]))
    thick = np.zeros(len(distance), dtype=bool)
    if len(rows) == 0:
        return thick
    # slot by slot (k, rows): the sums over a row's slots add contiguous rows, not 8 items a row
    in_reach = np.ascontiguousarray(reached[:, :-1].T).take(rows, axis=1)  # the last slot: never needed
    slots = np.ascontiguousarray(neighbours[:, :-1].T).take(rows, axis=1)
    size = np.where(everyone.take(rows), count, in_reach.sum(axis=0))
    limit = params.persistence_thickness_m**2 * (1.0 + 1e-6)
    floor = _scatter_floor(pool, np.where(in_reach, slots, 0), in_reach)
    thick[rows] = floor > size * limit + 1e-12
    return thick


def _scatter_floor(
    pool: npt.NDArray[np.float64], neighbours: npt.NDArray[np.intp], in_use: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """Per column, the smallest eigenvalue of the scatter matrix (sum, not mean, of the products) of its slots in use.

    ``neighbours`` and ``in_use`` are (slots, rows). A bound for
    :func:`_thick_nearest`, not a thickness that is stored: each axis is
    gathered on its own and summed slot by slot, faster than the (n, k, 3)
    gather of :func:`local_thickness`, whose bits it need not match (its
    margin is far above the rounding of any order of the sums).
    """
    weight = in_use.astype(np.float64)
    size = np.maximum(weight.sum(axis=0), 1.0)
    axes = []
    for axis in range(3):
        gathered = np.ascontiguousarray(pool[:, axis]).take(neighbours)
        gathered *= weight
        gathered -= gathered.sum(axis=0) / size
        gathered *= weight
        axes.append(gathered)
    x, y, z = axes
    moments = np.stack([(a * b).sum(axis=0) for a, b in ((x, x), (y, y), (z, z), (x, y), (x, z), (y, z))])
    return smallest_eigenvalue(moments.T)
