"""Pre-labeling: dust is what a dust-free reference of the same place does not explain.

Static sensor (:class:`StaticReference`): per (ring, column) pixel a robust
surface range from the dust-free frames (a low quantile over both echoes) and
how often the pixel returns. The surface is the minimum over a small
ring/column neighbourhood, so a depth edge that moves by a pixel does not
look like a return in front of the wall. A return more than
``max(margin_abs_m, margin_rel * surface)`` in front of it is dust; so is a
return where the reference (and its neighbourhood) saw nothing.

Moving sensor (:class:`MovingReference`): the dust-free frames in the world
frame (poses from odometry), voxel-downsampled into a k-d tree. As in the
multi-position comparison of Gao et al. 2021, a return with at least
``delta`` map points within ``zeta_m`` is non-dust. A return without support
is dust only where a reference ray passed through (coarse free-space voxels);
in space the reference never observed it gets ``unobserved_score``.

Confident decisions have scores on their side of 0.5; low-confidence points
(unseen pixels, unobserved space) take their configured score and are dust
above 0.5, non-dust below and unlabeled at exactly 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_NONE, SOURCE_PRELABEL, UNKNOWN_INDEX

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.frame import Frame


SubsetKind = Literal["static", "moving"]
PrelabelMethod = Literal["auto", "range_image", "map"]


@dataclass(frozen=True, slots=True)
class PrelabelParams:
    """Pre-labeling parameters (meaning and defaults in ``docs/prelabel.md``)."""

    method: PrelabelMethod = "auto"
    # static sensor: range image reference
    margin_abs_m: float = 0.2
    margin_rel: float = 0.03
    surface_quantile: float = 0.1
    neighbourhood: tuple[int, int] = (1, 1)
    min_return_fraction: float = 0.1
    unseen_score: float = 0.9
    max_reference_frames: int = 32
    # static sensor: foreground that forms a smooth connected surface is a solid object, not dust
    coherence: bool = True
    coherence_window: tuple[int, int] = (1, 2)
    coherence_tol_abs_m: float = 0.05
    coherence_tol_rel: float = 0.01
    coherence_min_neighbours: int = 4
    min_component_points: int = 8
    solid_score: float = 0.2
    # static sensor: a first return close in front of the surface with a second return at the surface is dust
    second_return: bool = True
    second_return_margin_m: float = 0.06
    # moving sensor: reference map in the world frame
    voxel_m: float = 0.05
    zeta_m: float = 0.2
    delta: int = 1
    observed_voxel_m: float = 0.5
    ray_stride: int = 8
    unobserved_score: float = 0.5

    def resolved_method(self, kind: SubsetKind) -> Literal["range_image", "map"]:
        """The method a subset of ``kind`` uses: ``auto`` is range image when static."""
        if self.method == "auto":
            return "range_image" if kind == "static" else "map"
        return self.method


_NO_RETURN_CM = np.uint16(0)
_MAX_CM = 65534
#: Bits per axis of a packed voxel key (keys cover +-2**20 voxels).
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
#: Reduce buffered reference points (voxel sums, observed keys) once this many are held.
_MERGE_POINTS = 1 << 20
#: Unsupported returns score from 0.5 at ``zeta`` to 1 at this multiple of it (bounds the tree search).
_SCORE_SPAN = 1.5


def _low_confidence_label(score: float) -> int:
    if score > 0.5:
        return LABEL_DUST
    if score < 0.5:
        return LABEL_NONDUST
    return LABEL_UNLABELED


def _with_labels(frame: Frame, label: npt.NDArray[np.uint8], score: npt.NDArray[np.float32]) -> Frame:
    source = np.where(label == LABEL_UNLABELED, SOURCE_NONE, SOURCE_PRELABEL).astype(np.uint8)
    return frame.with_points(label=label, label_source=source, prelabel_score=score.astype(np.float32))


# --------------------------------------------------------------------------- static sensor


@dataclass(frozen=True, slots=True)
class StaticReference:
    """Per-pixel reference surface of a static sensor.

    ``surface_m`` is the neighbourhood-minimum surface range in metres
    (``inf`` where neither the pixel nor its neighbours returned);
    ``pixel_surface_m`` the pixel's own robust surface (``nan`` if it never
    returned often enough); ``return_fraction`` the fraction of reference
    frames in which the pixel returned.
    """

    surface_m: npt.NDArray[np.float32]
    pixel_surface_m: npt.NDArray[np.float32]
    return_fraction: npt.NDArray[np.float32]
    n_frames: int

    @property
    def shape(self) -> tuple[int, int]:
        """(rings, columns) of the range image."""
        return (int(self.surface_m.shape[0]), int(self.surface_m.shape[1]))

    @classmethod
    def build(cls, frames: Iterable[Frame], params: PrelabelParams) -> StaticReference:
        """Model the surface from dust-free frames (at most ``2 * max_reference_frames`` are held)."""
        stack = _RangeStack(params.max_reference_frames)
        for frame in frames:
            stack.add(frame)
        return stack.reference(params)


class _RangeStack:
    """Range images (cm, both echoes) of reference frames, decimated by stride doubling."""

    def __init__(self, max_frames: int) -> None:
        self.max_frames = max_frames
        self.images: list[npt.NDArray[np.uint16]] = []
        self.stride = 1
        self.seen = 0

    def add(self, frame: Frame) -> None:
        index = self.seen
        self.seen += 1
        if index % self.stride:
            return
        self.images.append(_range_image(frame))
        if len(self.images) >= 2 * self.max_frames:
            self.images = self.images[::2]
            self.stride *= 2

    def reference(self, params: PrelabelParams) -> StaticReference:
        if not self.images:
            raise ValueError("the static reference has no frames")
        rings = max(image.shape[1] for image in self.images)
        columns = max(image.shape[2] for image in self.images)
        stack = np.zeros((len(self.images), 2, rings, columns), dtype=np.uint16)
        for index, image in enumerate(self.images):
            stack[index, :, : image.shape[1], : image.shape[2]] = image
        returned = (stack != _NO_RETURN_CM).any(axis=1)
        return_fraction = (returned.sum(axis=0) / len(self.images)).astype(np.float32)
        samples = stack.reshape(-1, rings, columns)
        del stack
        n_valid = (samples != _NO_RETURN_CM).sum(axis=0)
        ordered = np.where(samples == _NO_RETURN_CM, np.uint16(0xFFFF), samples)
        ordered.sort(axis=0)
        pick = np.floor(params.surface_quantile * np.maximum(n_valid - 1, 0)).astype(np.intp)
        surface_cm = np.take_along_axis(ordered, pick[np.newaxis], axis=0)[0]
        valid = (n_valid > 0) & (return_fraction >= params.min_return_fraction)
        pixel_surface = np.where(valid, surface_cm.astype(np.float32) / 100.0, np.float32(np.nan)).astype(np.float32)
        rings_half, columns_half = params.neighbourhood
        surface = ndimage.minimum_filter(
            np.where(valid, pixel_surface, np.float32(np.inf)),
            size=(2 * rings_half + 1, 2 * columns_half + 1),
            mode=("nearest", "wrap"),
        ).astype(np.float32)
        return StaticReference(
            surface_m=surface,
            pixel_surface_m=pixel_surface,
            return_fraction=return_fraction,
            n_frames=len(self.images),
        )


def _range_image(frame: Frame) -> npt.NDArray[np.uint16]:
    points = frame.points
    known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX) & (points["echo"] < 2)
    known &= points["range_mm"] > 0
    ring = points["ring"][known].astype(np.intp)
    column = points["column"][known].astype(np.intp)
    echo = points["echo"][known].astype(np.intp)
    rings = int(ring.max()) + 1 if len(ring) else 1
    columns = int(column.max()) + 1 if len(column) else 1
    image = np.zeros((2, rings, columns), dtype=np.uint16)
    range_cm = np.clip(np.rint(points["range_mm"][known] / 10.0), 1, _MAX_CM).astype(np.uint16)
    image[echo, ring, column] = range_cm
    return image


def prelabel_static(frame: Frame, reference: StaticReference, params: PrelabelParams) -> Frame:
    """Label a static sensor's frame against its reference range image."""
    points = frame.points
    rings, columns = reference.shape
    ring = points["ring"].astype(np.intp)
    column = points["column"].astype(np.intp)
    known = (ring < rings) & (column < columns)
    surface = np.full(frame.n_points, np.nan, dtype=np.float64)
    surface[known] = reference.surface_m[ring[known], column[known]]
    range_m = points["range_mm"].astype(np.float64) / 1000.0
    seen = known & np.isfinite(surface)
    unseen = known & ~seen

    score = np.full(frame.n_points, 0.5, dtype=np.float64)
    label = np.full(frame.n_points, LABEL_UNLABELED, dtype=np.uint8)
    margin = np.maximum(params.margin_abs_m, params.margin_rel * surface[seen])
    deficit = surface[seen] - range_m[seen]
    score[seen] = np.clip(deficit / (2.0 * margin), 0.0, 1.0)
    label[seen] = np.where(deficit > margin, LABEL_DUST, LABEL_NONDUST)
    score[unseen] = params.unseen_score
    label[unseen] = _low_confidence_label(params.unseen_score)
    if params.second_return:
        veiled = veiling_returns(frame, range_m, reference, params, seen & (label == LABEL_NONDUST))
        label[veiled] = LABEL_DUST
        score[veiled] = np.maximum(score[veiled], 0.75)
    if params.coherence:
        solid = solid_foreground(frame, range_m, label == LABEL_DUST, params, reference.shape)
        label[solid] = LABEL_NONDUST
        score[solid] = params.solid_score
    return _with_labels(frame, label, score.astype(np.float32))


def veiling_returns(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    reference: StaticReference,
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
    second = np.full(reference.shape, np.nan, dtype=np.float32)
    second[points["ring"][is_second], points["column"][is_second]] = range_m[is_second]
    first = np.flatnonzero(candidates & (echo == 0))
    behind = second[points["ring"][first], points["column"][first]].astype(np.float64)
    paired = ~np.isnan(behind)
    first, behind = first[paired], behind[paired]
    pixel_surface = reference.pixel_surface_m[points["ring"][first], points["column"][first]].astype(np.float64)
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


def to_world(frame: Frame) -> npt.NDArray[np.float64]:
    """The frame's points in the world frame (``pose`` is sensor to world)."""
    pose = np.asarray(frame.pose, dtype=np.float64)
    x, y, z = (frame.points[axis].astype(np.float64) for axis in "xyz")
    world = np.empty((frame.n_points, 3), dtype=np.float64)
    for row in range(3):
        # elementwise beats a (n, 3) x (3, 3) matmul by a wide margin here
        world[:, row] = pose[row, 0] * x + pose[row, 1] * y + pose[row, 2] * z + pose[row, 3]
    return world


def voxel_keys(xyz: npt.NDArray[np.float64], voxel_m: float) -> npt.NDArray[np.int64]:
    """Pack integer voxel coordinates into one int64 per point."""
    cells = np.floor(xyz / voxel_m).astype(np.int64) + _KEY_OFFSET
    cells = np.clip(cells, 0, (1 << _KEY_BITS) - 1)
    keys: npt.NDArray[np.int64] = (cells[:, 0] << (2 * _KEY_BITS)) | (cells[:, 1] << _KEY_BITS) | cells[:, 2]
    return keys


@dataclass(frozen=True, slots=True)
class MovingReference:
    """Voxel-downsampled dust-free map in the world frame plus the space its rays observed."""

    map_points: npt.NDArray[np.float64]
    observed_keys: npt.NDArray[np.int64]
    observed_voxel_m: float
    tree: Any
    cells: _SupportCells

    @classmethod
    def build(cls, frames: Iterable[Frame], params: PrelabelParams) -> MovingReference:
        """Accumulate the map and free-space voxels frame by frame."""
        occupied = _VoxelSums()
        observed = _KeySet()
        for frame in frames:
            world = to_world(frame)
            occupied.add(voxel_keys(world, params.voxel_m), world)
            observed.add(_ray_voxels(world[:: params.ray_stride], frame.pose[:3, 3], params.observed_voxel_m))
            observed.add(voxel_keys(world, params.observed_voxel_m))
        map_points = occupied.centroids()
        tree = cKDTree(map_points) if len(map_points) else None
        return MovingReference(
            map_points=map_points,
            observed_keys=observed.keys(),
            observed_voxel_m=params.observed_voxel_m,
            tree=tree,
            cells=_SupportCells.build(map_points, params.zeta_m),
        )

    def observed(self, world: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
        """True where a reference ray passed through or ended in the point's coarse voxel."""
        keys = voxel_keys(world, self.observed_voxel_m)
        if len(self.observed_keys) == 0:
            return np.zeros(len(keys), dtype=bool)
        slot = np.minimum(np.searchsorted(self.observed_keys, keys), len(self.observed_keys) - 1)
        hit: npt.NDArray[np.bool_] = self.observed_keys[slot] == keys
        return hit

    def support_distance(self, world: npt.NDArray[np.float64], delta: int, bound: float) -> npt.NDArray[np.float64]:
        """Distance to the ``delta``-th nearest map point, or an upper bound of it below ``bound / 2``.

        ``inf`` beyond ``bound``. Points whose support cell already holds
        ``delta`` map points skip the k-d tree (their distance is to the
        cell's centroid, never above ``zeta``).
        """
        distance = np.full(len(world), np.inf)
        if self.tree is None or len(world) == 0:
            return distance
        in_cell = self.cells.lookup(world, delta)
        resolved = ~np.isnan(in_cell)
        distance[resolved] = in_cell[resolved]
        rest = np.flatnonzero(~resolved)
        if len(rest):
            found, _ = self.tree.query(world[rest], k=delta, distance_upper_bound=bound)
            found = np.asarray(found, dtype=np.float64)
            distance[rest] = found if delta == 1 else found[:, -1]
        return distance


@dataclass(frozen=True, slots=True)
class _SupportCells:
    """Map points binned in cubes of side ``zeta / sqrt(3)``: any two points in a cube are within ``zeta``."""

    keys: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int64]
    centroids: npt.NDArray[np.float64]
    side_m: float

    @classmethod
    def build(cls, map_points: npt.NDArray[np.float64], zeta_m: float) -> _SupportCells:
        side = zeta_m / np.sqrt(3.0) * (1.0 - 1e-9)
        keys, sums, counts = _reduce(voxel_keys(map_points, side), map_points, np.ones(len(map_points), np.int64))
        return cls(keys, counts, sums / np.maximum(counts, 1)[:, np.newaxis], side)

    def lookup(self, world: npt.NDArray[np.float64], delta: int) -> npt.NDArray[np.float64]:
        """Distance to the cell centroid where the cell holds ``delta`` map points, else ``nan``."""
        result = np.full(len(world), np.nan)
        if len(self.keys) == 0:
            return result
        keys = voxel_keys(world, self.side_m)
        slot = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        hit = (self.keys[slot] == keys) & (self.counts[slot] >= delta)
        result[hit] = np.linalg.norm(world[hit] - self.centroids[slot[hit]], axis=1)
        return result


class _VoxelSums:
    """Per-voxel point sums; raw points are buffered and reduced in batches of ``_MERGE_POINTS``."""

    def __init__(self) -> None:
        self.parts: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]] = []
        self.buffered = 0

    def add(self, keys: npt.NDArray[np.int64], xyz: npt.NDArray[np.float64]) -> None:
        self.parts.append((keys, xyz, np.ones(len(keys), dtype=np.int64)))
        self.buffered += len(keys)
        if self.buffered >= _MERGE_POINTS:
            self.parts = [self._merged()]
            self.buffered = 0

    def _merged(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        if not self.parts:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
        keys = np.concatenate([part[0] for part in self.parts])
        sums = np.concatenate([part[1] for part in self.parts])
        counts = np.concatenate([part[2] for part in self.parts])
        return _reduce(keys, sums, counts)

    def centroids(self) -> npt.NDArray[np.float64]:
        _, sums, counts = self._merged()
        centroids: npt.NDArray[np.float64] = sums / np.maximum(counts, 1)[:, np.newaxis]
        return centroids


def _reduce(
    keys: npt.NDArray[np.int64], sums: npt.NDArray[np.float64], counts: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    unique, inverse = np.unique(keys, return_inverse=True)
    reduced: npt.NDArray[np.float64] = np.stack(
        [np.bincount(inverse, weights=sums[:, axis], minlength=len(unique)) for axis in range(3)], axis=1
    )
    summed: npt.NDArray[np.int64] = np.bincount(inverse, weights=counts, minlength=len(unique)).astype(np.int64)
    return unique, reduced, summed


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
        return np.unique(np.concatenate(self.parts))


def _ray_voxels(
    ends: npt.NDArray[np.float64], origin: npt.NDArray[np.float64], voxel_m: float
) -> npt.NDArray[np.int64]:
    """Coarse voxels crossed by the rays from ``origin`` to ``ends`` (sampled once per voxel length)."""
    if len(ends) == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = ends - origin
    lengths = np.linalg.norm(offsets, axis=1)
    step = voxel_m
    samples = np.floor(lengths / step).astype(np.int64) + 1
    ray = np.repeat(np.arange(len(ends)), samples)
    first = np.repeat(np.cumsum(samples) - samples, samples)
    fraction = (np.arange(len(ray)) - first) * step / np.maximum(lengths[ray], 1e-9)
    along = origin + offsets[ray] * np.minimum(fraction, 1.0)[:, np.newaxis]
    return voxel_keys(along, voxel_m)


def prelabel_moving(frame: Frame, reference: MovingReference, params: PrelabelParams) -> Frame:
    """Label a frame against the reference map (world coordinates via the frame's pose)."""
    world = to_world(frame)
    distance = reference.support_distance(world, params.delta, _SCORE_SPAN * params.zeta_m)
    supported = distance <= params.zeta_m
    observed = reference.observed(world)
    score = np.where(
        supported,
        0.5 * distance / params.zeta_m,
        np.where(
            observed,
            0.5
            + 0.5
            * np.clip(np.nan_to_num((distance / params.zeta_m - 1.0) / (_SCORE_SPAN - 1.0), posinf=1.0), 0.0, 1.0),
            params.unobserved_score,
        ),
    )
    label = np.where(
        supported,
        LABEL_NONDUST,
        np.where(observed, LABEL_DUST, _low_confidence_label(params.unobserved_score)),
    ).astype(np.uint8)
    return _with_labels(frame, label, score.astype(np.float32))
