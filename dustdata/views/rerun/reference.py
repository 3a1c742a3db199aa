"""The reference model a curator checks, rebuilt from what the store holds.

A build does not keep the model it pre-labeled against, and its reference frames are often not
in the store (``reference = { frames = "0:20" }`` with ``frames = "20:"``). The QA view
therefore models the background the labels imply: the points labeled non-dust of the frames
shown. Static sensor: :class:`~dustdata.steps.prelabel.StaticReference` (the pre-labeler's own
per-pixel surface, default parameters, at most 32 frames held) shown as a range image and as
3D points along each pixel's ray. Moving sensor: those points in the world frame, one per
:data:`REFERENCE_VOXEL_M` voxel. Frames are pulled through the model as they are logged, so a
recording is read once and memory stays bounded by the model, not the recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from dustdata.frame import LABEL_NONDUST, UNKNOWN_INDEX
from dustdata.steps.prelabel import PrelabelParams, StaticReference, to_world, voxel_keys
from dustdata.steps.prelabel.voxels import reduce_voxels

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.views.rerun.entities import RecordingEntities

#: The static model's parameters: the pre-labeler's defaults, fewer frames held.
STATIC_PARAMS = PrelabelParams(max_reference_frames=16)
#: Voxel of the moving sensor's reference map: coarse enough to show a site, fine enough to read.
REFERENCE_VOXEL_M = 0.2
#: Reduce buffered map points once this many are held.
_MERGE_POINTS = 1 << 18
#: The model is drawn dark and small, under the frame's points.
REFERENCE_COLOUR = (90, 90, 90)
REFERENCE_RADIUS_UI = -0.75  # negative: UI points (pixels), whatever the zoom


#: The columns each model reads (the others are not copied).
_STATIC_COLUMNS = ("ring", "column", "echo", "range_mm")
_MOVING_COLUMNS = ("x", "y", "z")
#: The model is made from every this many frames (all are logged): a background changes slowly.
MODEL_FRAME_STRIDE = 4


def _background(frame: Frame, columns: tuple[str, ...]) -> Frame:
    """The frame's non-dust points, only ``columns``."""
    keep = frame.points["label"] == LABEL_NONDUST
    return replace(frame, points={name: frame.points[name][keep] for name in columns})


@dataclass
class _PixelRays:
    """Per (ring, column) the point per metre of range (xyz / range) last seen there."""

    rays: npt.NDArray[np.float32] = field(default_factory=lambda: np.full((0, 0, 3), np.nan, dtype=np.float32))

    def add(self, frame: Frame) -> None:
        points = frame.points
        known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX) & (points["range_mm"] > 0)
        if not known.any():
            return
        ring, column = points["ring"][known].astype(np.intp), points["column"][known].astype(np.intp)
        shape = (max(self.rays.shape[0], int(ring.max()) + 1), max(self.rays.shape[1], int(column.max()) + 1))
        if shape != self.rays.shape[:2]:
            grown = np.full((*shape, 3), np.nan, dtype=np.float32)
            grown[: self.rays.shape[0], : self.rays.shape[1]] = self.rays
            self.rays = grown
        range_m = points["range_mm"][known].astype(np.float32) / np.float32(1000.0)
        for axis, name in enumerate("xyz"):
            self.rays[ring, column, axis] = points[name][known] / range_m


@dataclass(frozen=True, slots=True)
class StaticModel:
    """A static sensor's reference surface and the ray of every pixel."""

    reference: StaticReference | None
    rays: npt.NDArray[np.float32]

    @classmethod
    def build(cls, frames: Iterable[Frame]) -> StaticModel:
        """Consume ``frames``; model the surface of their non-dust points."""
        rays = _PixelRays()

        def background() -> Iterable[Frame]:
            for frame in frames:
                rays.add(frame)
                yield _background(frame, _STATIC_COLUMNS)

        try:
            reference = StaticReference.build(background(), STATIC_PARAMS)
        except ValueError:  # no frame reached the model
            reference = None
        return cls(reference, rays.rays)

    def surface_points(self) -> npt.NDArray[np.float32]:
        """The surface as 3D points, sensor coordinates (pixels that never returned left out)."""
        if self.reference is None:
            return np.zeros((0, 3), dtype=np.float32)
        rings, columns = self.reference.shape
        rays = self.rays[:rings, :columns]
        surface = self.reference.pixel_surface_m[: rays.shape[0], : rays.shape[1]]
        valid = np.isfinite(surface) & np.isfinite(rays).all(axis=2)
        points: npt.NDArray[np.float32] = (rays[valid] * surface[valid][:, np.newaxis]).astype(np.float32)
        return points

    def log(self, stream: rr.RecordingStream, entities: RecordingEntities) -> None:
        """Log the surface as static 3D points and as a range image (cm)."""
        points = self.surface_points()
        if len(points):
            stream.log(
                entities.static_reference,
                rr.Points3D(points, colors=REFERENCE_COLOUR, radii=REFERENCE_RADIUS_UI),
                static=True,
                strict=True,
            )
        if self.reference is not None and self.reference.return_fraction.any():
            surface_cm = np.nan_to_num(self.reference.pixel_surface_m * 100.0, nan=0.0)
            image = np.clip(np.rint(surface_cm), 0, 65535).astype(np.uint16)
            stream.log(entities.reference_image, rr.DepthImage(image, meter=100.0), static=True, strict=True)


@dataclass(frozen=True, slots=True)
class MovingModel:
    """A moving sensor's reference map: voxel centroids of the non-dust points, world frame."""

    map_points: npt.NDArray[np.float64]

    @classmethod
    def build(cls, frames: Iterable[Frame]) -> MovingModel:
        """Consume ``frames``; voxelize their non-dust points in the world frame."""
        parts: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.int64]]] = []
        buffered = 0
        for frame in frames:
            world = to_world(_background(frame, _MOVING_COLUMNS))
            parts.append((voxel_keys(world, REFERENCE_VOXEL_M), world, np.ones(len(world), dtype=np.int64)))
            buffered += len(world)
            if buffered >= _MERGE_POINTS:
                parts = [reduce_voxels(*(np.concatenate(columns) for columns in zip(*parts, strict=True)))]
                buffered = 0
        if not parts:
            return cls(np.zeros((0, 3)))
        _, sums, counts = reduce_voxels(*(np.concatenate(columns) for columns in zip(*parts, strict=True)))
        return cls(sums / np.maximum(counts, 1)[:, np.newaxis])

    def log(self, stream: rr.RecordingStream, entities: RecordingEntities) -> None:
        """Log the map as static 3D points."""
        if len(self.map_points):
            points = self.map_points.astype(np.float32)
            stream.log(
                entities.reference_map,
                rr.Points3D(points, colors=REFERENCE_COLOUR, radii=REFERENCE_RADIUS_UI),
                static=True,
                strict=True,
            )


def build_model(kind: str, frames: Iterable[Frame]) -> StaticModel | MovingModel:
    """The model of a recording of ``kind``, built by consuming ``frames``."""
    sampled = (frame for index, frame in enumerate(frames) if index % MODEL_FRAME_STRIDE == 0)
    return StaticModel.build(sampled) if kind == "static" else MovingModel.build(sampled)
