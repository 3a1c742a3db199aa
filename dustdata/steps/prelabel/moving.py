"""Moving sensor: a dust-free reference map in the world frame.

The dust-free frames in the world frame (poses from odometry),
voxel-downsampled into a k-d tree. As in the multi-position comparison of Gao
et al. 2021, a return with at least ``delta`` map points within ``zeta_m`` is
non-dust. A return without support is dust only where a reference ray passed
through (coarse free-space voxels); in space the reference never observed it
gets ``unobserved_score``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from dustdata.frame import LABEL_DUST, LABEL_NONDUST
from dustdata.steps.prelabel.moving_cues import LocalSurfaces, SolidObjects, off_surface, second_return_gap
from dustdata.steps.prelabel.params import Cue, low_confidence_label, with_labels
from dustdata.steps.prelabel.voxels import (
    KEY_BITS,
    CellIndex,
    axes_cells,
    axis_cells,
    neighbour_keys,
    pack_axes,
    reduce_voxels,
    sorted_unique,
    voxel_keys,
)

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams

#: Reduce buffered reference points (voxel sums, observed keys) once this many are held.
_MERGE_POINTS = 1 << 20
#: Unsupported returns score from 0.5 at ``zeta`` to 1 at this multiple of it (bounds the tree search).
_SCORE_SPAN = 1.5


def to_world(frame: Frame) -> npt.NDArray[np.float64]:
    """The frame's points in the world frame (``pose`` is sensor to world), (n, 3)."""
    return np.ascontiguousarray(world_axes(frame).T)


def world_axes(frame: Frame) -> npt.NDArray[np.float64]:
    """:func:`to_world` axis by axis (3, n): the look-ups read each axis as one contiguous row."""
    pose = np.asarray(frame.pose, dtype=np.float64)
    x, y, z = (frame.points[axis].astype(np.float64) for axis in "xyz")
    axes = np.empty((3, frame.n_points), dtype=np.float64)
    for row in range(3):
        # elementwise beats a (n, 3) x (3, 3) matmul by a wide margin here
        axes[row] = pose[row, 0] * x + pose[row, 1] * y + pose[row, 2] * z + pose[row, 3]
    return axes


@dataclass(frozen=True, slots=True)
class MovingReference:
    """Voxel-downsampled dust-free map in the world frame plus the space its rays observed."""

    map_points: npt.NDArray[np.float64]
    observed_keys: npt.NDArray[np.int64]
    observed_voxel_m: float
    tree: Any
    cells: _SupportCells
    surfaces: LocalSurfaces | None = None
    near: _NearCells | None = None
    #: ``observed_keys`` indexed for look-ups.
    observed_index: CellIndex = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "observed_index", CellIndex.build(self.observed_keys))

    @classmethod
    def build(cls, frames: Iterable[Frame], params: PrelabelParams) -> MovingReference:
        """Accumulate the map and free-space voxels frame by frame."""
        occupied = _VoxelSums()
        observed = _KeySet()
        for frame in frames:
            axes = world_axes(frame)
            occupied.add(pack_axes(axes_cells(axes, params.voxel_m)), axes)
            observed.add(_ray_voxels(axes[:, :: params.ray_stride], frame.pose[:3, 3], params.observed_voxel_m))
            observed.add(pack_axes(axes_cells(axes, params.observed_voxel_m)))
        map_points = occupied.centroids()
        # neither balanced nor compacted: builds in half the time and answers the support search in 60 %
        # (the same distances: the k-th nearest distance does not depend on the tree's shape)
        tree = cKDTree(map_points, balanced_tree=False, compact_nodes=False) if len(map_points) else None
        return MovingReference(
            map_points=map_points,
            observed_keys=observed.keys(),
            observed_voxel_m=params.observed_voxel_m,
            tree=tree,
            cells=_SupportCells.build(map_points, params.zeta_m),
            near=_NearCells.build(map_points, _SCORE_SPAN * params.zeta_m),
            surfaces=LocalSurfaces.build(map_points, params.surface_cell_m)
            if tree is not None and (params.surface_model or params.map_second_return)
            else None,
        )

    def observed(self, axes: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        """True where a reference ray passed through or ended in the point's coarse voxel (points (3, n))."""
        _, hit = self.observed_index.find(axes_cells(axes, self.observed_voxel_m))
        return hit

    def support_distance(self, axes: npt.NDArray[np.float64], delta: int, bound: float) -> npt.NDArray[np.float64]:
        """Distance to the ``delta``-th nearest map point, or an upper bound of it below ``bound / 2``.

        Points given axis by axis (3, n), as :func:`world_axes` gives them.
        ``inf`` beyond ``bound``. Points whose support cell already holds
        ``delta`` map points skip the k-d tree (their distance is to the
        cell's centroid, never above ``zeta``).
        """
        count = axes.shape[1]
        if self.tree is None or count == 0:
            return np.full(count, np.inf)
        distance, resolved = self.cells.lookup(axes, delta)
        rest = np.flatnonzero(~resolved)
        distance[rest] = np.inf
        if self.near is not None and bound <= self.near.side_m:
            rest = rest[self.near.contains(axes.take(rest, axis=1))]  # the others have no map point within ``bound``
        if len(rest):
            rows = np.ascontiguousarray(axes.take(rest, axis=1).T)
            found, _ = self.tree.query(rows, k=delta, distance_upper_bound=bound)
            found = np.asarray(found, dtype=np.float64)
            distance[rest] = found if delta == 1 else found[:, -1]
        return distance


@dataclass(frozen=True, slots=True)
class _SupportCells:
    """Map points binned in cubes of side ``zeta / sqrt(3)``: any two points in a cube are within ``zeta``."""

    keys: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int64]
    #: Axis by axis (3, cells): a point's centroid is three gathers from contiguous rows.
    centroids: npt.NDArray[np.float64]
    side_m: float
    index: CellIndex = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "index", CellIndex.build(self.keys))

    @classmethod
    def build(cls, map_points: npt.NDArray[np.float64], zeta_m: float) -> _SupportCells:
        side = zeta_m / np.sqrt(3.0) * (1.0 - 1e-9)
        keys, sums, counts = reduce_voxels(voxel_keys(map_points, side), map_points, np.ones(len(map_points), np.int64))
        return cls(keys, counts, np.ascontiguousarray((sums / np.maximum(counts, 1)[:, np.newaxis]).T), side)

    def lookup(
        self, axes: npt.NDArray[np.float64], delta: int
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Distance to the cell centroid, and whether the cell holds ``delta`` map points (the distance is valid).

        Points (3, n), axis by axis.
        """
        if len(self.keys) == 0:
            return np.full(axes.shape[1], np.nan), np.zeros(axes.shape[1], dtype=bool)
        slot, found = self.index.find(axes_cells(axes, self.side_m))
        if delta > 1:  # every cell holds one
            found &= self.counts.take(slot) >= delta
        x, y, z = (axes[axis] - self.centroids[axis].take(slot) for axis in range(3))  # every point
        x *= x
        y *= y
        z *= z
        x += y
        x += z  # ``np.linalg.norm``'s order: (x * x + y * y) + z * z
        result: npt.NDArray[np.float64] = np.sqrt(x, out=x)
        return result, found


@dataclass(frozen=True, slots=True)
class _NearCells:
    """Cubes of side ``side_m`` with a map point in them or in one of the 26 around them.

    A point whose cube is not one of them has no map point within ``side_m``:
    its k-d tree search, bounded there, would find none.
    """

    keys: npt.NDArray[np.int64]
    side_m: float
    index: CellIndex = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "index", CellIndex.build(self.keys))

    @classmethod
    def build(cls, map_points: npt.NDArray[np.float64], side_m: float) -> _NearCells:
        occupied = sorted_unique(voxel_keys(map_points, side_m))
        steps = (-1, 0, 1)
        around = [neighbour_keys(occupied, offset) for offset in itertools.product(steps, steps, steps)]
        return cls(sorted_unique(np.concatenate(around)), side_m)

    def contains(self, axes: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        """True where the point's cube is near the map (points (3, n))."""
        _, hit = self.index.find(axes_cells(axes, self.side_m))
        return hit


class _VoxelSums:
    """Per-voxel point sums; raw points (axis by axis) are buffered and reduced in batches of ``_MERGE_POINTS``."""

    def __init__(self) -> None:
        self.parts: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]] = []
        self.buffered = 0

    def add(self, keys: npt.NDArray[np.int64], axes: npt.NDArray[np.float64]) -> None:
        """Buffer points given axis by axis (3, n) with their voxel keys."""
        self.parts.append((keys, axes, np.ones(len(keys), dtype=np.int64)))
        self.buffered += len(keys)
        if self.buffered >= _MERGE_POINTS:
            keys, sums, counts = self._merged()
            self.parts = [(keys, np.ascontiguousarray(sums.T), counts)]
            self.buffered = 0

    def _merged(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        """The voxels' keys, sums (rows) and counts."""
        if not self.parts:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
        keys = np.concatenate([part[0] for part in self.parts])
        sums = np.concatenate([part[1] for part in self.parts], axis=1)  # rows of contiguous axes: bincount's weights
        counts = np.concatenate([part[2] for part in self.parts])
        return reduce_voxels(keys, sums.T, counts)

    def centroids(self) -> npt.NDArray[np.float64]:
        _, sums, counts = self._merged()
        centroids: npt.NDArray[np.float64] = sums / np.maximum(counts, 1)[:, np.newaxis]
        return centroids


class _KeySet:
    """Sorted unique int64 keys; raw keys are buffered and merged in batches of ``_MERGE_POINTS``."""

    def __init__(self) -> None:
        self.parts: list[npt.NDArray[np.int64]] = []
        self.buffered = 0

    def add(self, keys: npt.NDArray[np.int64]) -> None:
        self.parts.append(keys)
        self.buffered += len(keys)
        if self.buffered >= _MERGE_POINTS:
            self.parts = [self.keys()]
            self.buffered = 0

    def keys(self) -> npt.NDArray[np.int64]:
        if not self.parts:
            return np.zeros(0, dtype=np.int64)
        return sorted_unique(np.concatenate(self.parts))


def _ray_voxels(
    ends: npt.NDArray[np.float64], origin: npt.NDArray[np.float64], voxel_m: float
) -> npt.NDArray[np.int64]:
    """Coarse voxels crossed by the rays from ``origin`` to ``ends`` (sampled once per voxel length).

    ``ends`` come axis by axis (3, n) and the samples are computed so (gathers from contiguous
    rows): the arithmetic of ``voxel_keys(origin + offsets[ray] * fraction)``, element for element.
    """
    if ends.shape[1] == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.subtract(ends, np.asarray(origin, dtype=np.float64)[:, np.newaxis], out=np.empty(ends.shape))
    x, y, z = offsets
    lengths = x * x
    lengths += y * y
    lengths += z * z  # ``np.linalg.norm(rows, axis=1)``'s order: (x * x + y * y) + z * z
    np.sqrt(lengths, out=lengths)
    step = voxel_m
    samples = np.floor(lengths / step).astype(np.int64) + 1
    ray = np.repeat(np.arange(ends.shape[1]), samples)
    first = np.repeat(np.cumsum(samples) - samples, samples)
    fraction = (np.arange(len(ray)) - first) * step / np.maximum(lengths[ray], 1e-9)
    np.minimum(fraction, 1.0, out=fraction)
    keys = np.zeros(len(ray), dtype=np.int64)
    for axis in range(3):
        along = offsets[axis].take(ray)
        along *= fraction
        along += origin[axis]
        cells = axis_cells(along, voxel_m)
        cells <<= (2 - axis) * KEY_BITS  # as pack_cells packs them
        keys |= cells
    return keys


def prelabel_moving(
    frame: Frame, reference: MovingReference, params: PrelabelParams, solid: SolidObjects | None = None
) -> Frame:
    """Label a frame against the reference map (world coordinates via the frame's pose).

    ``solid`` carries the previous sweeps of the recording (frames in order);
    without it the solid-object cue is off for this frame.
    """
    axes = world_axes(frame)
    distance = reference.support_distance(axes, params.delta, _SCORE_SPAN * params.zeta_m)
    supported = distance <= params.zeta_m
    unsupported = np.flatnonzero(~supported)  # only these are told observed or not (most returns are supported)
    observed = reference.observed(axes.take(unsupported, axis=1))
    score = 0.5 * distance
    score /= params.zeta_m
    beyond = np.clip(
        np.nan_to_num((distance[unsupported] / params.zeta_m - 1.0) / (_SCORE_SPAN - 1.0), posinf=1.0), 0.0, 1.0
    )
    score[unsupported] = np.where(observed, 0.5 + 0.5 * beyond, params.unobserved_score)
    label = np.full(frame.n_points, LABEL_NONDUST, dtype=np.uint8)
    label[unsupported] = np.where(observed, LABEL_DUST, low_confidence_label(params.unobserved_score))
    cue = np.full(frame.n_points, Cue.MAP_SUPPORT, dtype=np.uint8)
    cue[unsupported[~observed]] = Cue.UNOBSERVED
    range_m = frame.points["range_mm"].astype(np.float64) / 1000.0
    _near_surface_dust(frame, axes, range_m, supported, reference, params, (label, score, cue))
    if solid is not None and params.map_solid:
        decided = solid(frame, axes, range_m, label == LABEL_DUST)
        found = decided != Cue.NONE
        label[found] = LABEL_NONDUST
        score[found] = params.solid_score
        cue[found] = decided[found]
    return with_labels(frame, label, score.astype(np.float32), cue)


def _near_surface_dust(
    frame: Frame,
    axes: npt.NDArray[np.float64],
    range_m: npt.NDArray[np.float64],
    supported: npt.NDArray[np.bool_],
    reference: MovingReference,
    params: PrelabelParams,
    decided: tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64], npt.NDArray[np.uint8]],
) -> None:
    """Supported first returns off the map's local surface, or with a second return on the map behind: dust.

    ``axes``: the frame's world points (3, n). ``decided`` (label, score, cue) is updated in place.
    """
    label, score, cue = decided
    surfaces = reference.surfaces
    if surfaces is None or reference.tree is None or not (params.surface_model or params.map_second_return):
        return
    first = np.flatnonzero(supported & (frame.points["echo"] == 0))
    off, along = off_surface(axes.take(first, axis=1), range_m.take(first), surfaces, params)
    if params.map_second_return:
        with np.errstate(invalid="ignore"):
            behind = second_return_gap(frame, range_m, supported)[first] > params.map_second_return_margin_m
            veiled = first[behind & ~(along <= params.map_second_return_offset_m) & ~(off & params.surface_model)]
        label[veiled] = LABEL_DUST
        score[veiled] = 0.75
        cue[veiled] = Cue.MAP_SECOND_RETURN
    if params.surface_model:
        hugging = first[off]
        label[hugging] = LABEL_DUST
        score[hugging] = 0.75
        cue[hugging] = Cue.SURFACE_MODEL
