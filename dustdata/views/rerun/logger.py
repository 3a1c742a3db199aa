"""One recording into the QA stream: poses up front, then frame by frame, series at the end.

Per frame the points (class ids through the annotation context, the echo and two alternative
colourings as extra components, and the deciding cue's class id where the store has
``prelabel_cue``) and ring x column images: the class, the range and the cue of the first
return per pixel. Scalars per frame are kept as numbers (a few per frame, and the points per
cue) and sent as columns once the recording is done, so memory does not grow with the points
of a recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from dustdata.frame import UNKNOWN_INDEX
from dustdata.views.cue_names import cue_key, cue_name
from dustdata.views.rerun.classes import (
    CLASS_DUST,
    CLASS_MANUAL_DUST,
    CLASS_MANUAL_NONDUST,
    N_CLASSES,
    intensity_colours,
    point_classes,
    reflectivity_colours,
)
from dustdata.views.rerun.cues import cue_colour, cue_counts, point_cue_classes
from dustdata.views.rerun.entities import (
    CUE_SERIES,
    FRAME_TIMELINE,
    INTENSITY_COLOURING,
    POINT_EXTRAS,
    PRELABEL_CUE,
    REFLECTIVITY_COLOURING,
    SENSOR_TIMELINE,
    SERIES,
    RecordingEntities,
)

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.views.rerun.selection import RecordingSelection

TRAJECTORY_COLOUR = (255, 255, 255)
SENSOR_AXIS_LENGTH_M = 0.5
#: Range images: rows rounded up to a multiple of this, columns to a power of two (Ouster modes).
_RING_MULTIPLE = 16


def sensor_time(t_ns: int | npt.ArrayLike, epoch_time: bool) -> dict[str, Any]:
    """Keyword for ``set_time`` (one time) or ``TimeColumn`` (an array): a timestamp, or a duration."""
    values = np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]" if epoch_time else "timedelta64[ns]")
    return {"timestamp" if epoch_time else "duration": values[()] if values.ndim == 0 else values}


@dataclass
class _Series:
    """The per-frame scalars of one recording, in frame order."""

    frames: list[int] = field(default_factory=list)
    t_start_ns: list[int] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: {name: [] for name, _, _ in SERIES})
    has_score: bool = False
    #: Points per cue code of every frame, trailing zeros cut (empty without ``prelabel_cue``).
    cues: list[npt.NDArray[np.int64]] = field(default_factory=list)
    has_cue: bool = False

    def add(self, frame: Frame, classes: npt.NDArray[np.uint8]) -> None:
        counts = np.bincount(classes, minlength=N_CLASSES)
        n_points = frame.n_points
        dust = int(counts[CLASS_DUST] + counts[CLASS_MANUAL_DUST])
        score = frame.points.get("prelabel_score")
        self.has_score |= score is not None
        self.frames.append(frame.frame)
        self.t_start_ns.append(frame.t_start_ns)
        self.values["dust_share"].append(dust / n_points if n_points else float("nan"))
        self.values["points"].append(float(n_points))
        mean = float(score.mean(dtype=np.float64)) if score is not None and n_points else float("nan")
        self.values["prelabel_score_mean"].append(mean)
        self.values["disagreement"].append(float(counts[CLASS_MANUAL_NONDUST] + counts[CLASS_MANUAL_DUST]))
        self.has_cue |= "prelabel_cue" in frame.points
        per_cue = cue_counts(frame.points)
        self.cues.append(per_cue[: int(np.flatnonzero(per_cue).max(initial=-1)) + 1])

    def cue_table(self) -> npt.NDArray[np.int64]:
        """Frames x cue codes: the points each cue decided in each frame."""
        width = max((len(counts) for counts in self.cues), default=0)
        table = np.zeros((len(self.cues), width), dtype=np.int64)
        for row, counts in enumerate(self.cues):
            table[row, : len(counts)] = counts
        return table


def _cue_archetype(cue_classes: npt.NDArray[np.uint16]) -> rr.DynamicArchetype:
    """The deciding cue of every point as class ids, beside the points' own (``layout`` maps them)."""
    class_ids = rr.components.ClassIdBatch(cue_classes)
    return rr.DynamicArchetype(PRELABEL_CUE, components={"class_ids": class_ids})


@dataclass(frozen=True, slots=True)
class _Pixels:
    """Where a frame's points go in a ring x column image: second returns first, then first returns.

    Writing the first returns last leaves each pixel its first return (the second where only it
    returned); each step writes a pixel at most once, so the result does not depend on numpy's
    order of repeated indices.
    """

    shape: tuple[int, int]
    steps: tuple[tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]], ...]

    @classmethod
    def of(cls, points: Mapping[str, npt.NDArray[Any]], shape: tuple[int, int]) -> _Pixels:
        known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
        pixel = points["ring"].astype(np.intp) * shape[1] + points["column"]
        echo = points["echo"]
        chosen = (np.flatnonzero(known & (echo > 0)), np.flatnonzero(known & (echo == 0)))
        return cls(shape, tuple((pixel[index], index) for index in chosen))

    def image(self, values: npt.NDArray[Any], dtype: type[Any]) -> npt.NDArray[Any]:
        """The image of one value per point."""
        image = np.zeros(self.shape[0] * self.shape[1], dtype=dtype)
        for pixel, index in self.steps:
            image[pixel] = values[index]
        return image.reshape(self.shape)


def _image_shape(ring: npt.NDArray[np.intp], column: npt.NDArray[np.intp]) -> tuple[int, int]:
    rings = -(-(int(ring.max()) + 1) // _RING_MULTIPLE) * _RING_MULTIPLE
    columns = 1 << int(column.max()).bit_length()
    return rings, columns


@dataclass
class RecordingLogger:
    """Logs one recording's frames into ``stream`` (which carries other recordings too)."""

    stream: rr.RecordingStream
    selection: RecordingSelection
    epoch_time: bool
    image_shape: tuple[int, int] = (0, 0)
    series: _Series = field(default_factory=_Series)

    @property
    def entities(self) -> RecordingEntities:
        """Where this recording's data goes."""
        return RecordingEntities(self.selection.name)

    def _time_columns(self, frames: npt.ArrayLike, t_start_ns: npt.ArrayLike) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn(FRAME_TIMELINE, sequence=np.asarray(frames, dtype=np.int64)),
            rr.TimeColumn(SENSOR_TIMELINE, **sensor_time(t_start_ns, self.epoch_time)),
        ]

    def log_poses(self) -> None:
        """The sensor pose of every frame as a transform; a moving sensor's path as a line."""
        entities, selection = self.entities, self.selection
        stream = self.stream
        stream.log(entities.world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, strict=True)
        stream.log(entities.sensor, rr.TransformAxes3D(SENSOR_AXIS_LENGTH_M), static=True, strict=True)
        poses = selection.poses
        stream.send_columns(
            entities.sensor,
            indexes=self._time_columns(selection.frames, selection.t_start_ns),
            columns=rr.Transform3D.columns(translation=poses[:, :3, 3], mat3x3=list(poses[:, :3, :3])),
            strict=True,
        )
        if selection.kind == "moving":
            path = rr.LineStrips3D([poses[:, :3, 3].astype(np.float32)], colors=TRAJECTORY_COLOUR)
            stream.log(entities.trajectory, path, static=True, strict=True)

    def log_frame(self, frame: Frame) -> Frame:
        """Log one frame at its index and sensor time; return it (frames are pulled through)."""
        stream, entities, points = self.stream, self.entities, frame.points
        stream.set_time(FRAME_TIMELINE, sequence=frame.frame)
        stream.set_time(SENSOR_TIMELINE, **sensor_time(frame.t_start_ns, self.epoch_time))
        classes = point_classes(points)
        positions = np.column_stack((points["x"], points["y"], points["z"]))
        cue = points.get("prelabel_cue")
        cue_classes = None if cue is None else point_cue_classes(cue)
        by_cue = [] if cue_classes is None else [_cue_archetype(cue_classes)]
        stream.log(
            entities.points,
            rr.Points3D(positions, class_ids=classes.astype(np.uint16)),
            *by_cue,
            rr.DynamicArchetype(POINT_EXTRAS, components={"echo": points["echo"]}),
            rr.DynamicArchetype(
                INTENSITY_COLOURING,
                components={"colors": rr.components.ColorBatch(intensity_colours(points["intensity"]))},
            ),
            rr.DynamicArchetype(
                REFLECTIVITY_COLOURING,
                components={"colors": rr.components.ColorBatch(reflectivity_colours(points["reflectivity"]))},
            ),
            strict=True,
        )
        self._log_images(points, classes, cue_classes)
        self.series.add(frame, classes)
        return frame

    def _log_images(
        self,
        points: Mapping[str, npt.NDArray[Any]],
        classes: npt.NDArray[np.uint8],
        cue_classes: npt.NDArray[np.uint16] | None,
    ) -> None:
        """Class, range (cm) and cue of the first return per pixel; the second where only it returned."""
        known = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
        if known.any():
            shape = _image_shape(points["ring"][known], points["column"][known])
            self.image_shape = (max(self.image_shape[0], shape[0]), max(self.image_shape[1], shape[1]))
        if self.image_shape == (0, 0):
            return  # an unorganized cloud: no image
        range_cm = np.clip((points["range_mm"] + 5) // 10, 1, 65535).astype(np.uint16)
        pixels = _Pixels.of(points, self.image_shape)
        self.stream.log(self.entities.label_image, rr.SegmentationImage(pixels.image(classes, np.uint8)), strict=True)
        self.stream.log(
            self.entities.range_image, rr.DepthImage(pixels.image(range_cm, np.uint16), meter=100.0), strict=True
        )
        if cue_classes is not None:
            kind = np.uint8 if int(cue_classes.max(initial=0)) <= np.iinfo(np.uint8).max else np.uint16
            self.stream.log(self.entities.cue_image, rr.SegmentationImage(pixels.image(cue_classes, kind)), strict=True)

    def log_series(self) -> None:
        """Send each per-frame scalar as one column (the pre-label score only where it exists)."""
        series = self.series
        if not series.frames:
            return
        for name, _, legend in SERIES:
            if name == "prelabel_score_mean" and not series.has_score:
                continue
            path = self.entities.series(name)
            self.stream.log(path, rr.SeriesLines(names=legend), static=True, strict=True)
            self.stream.send_columns(
                path,
                indexes=self._time_columns(series.frames, series.t_start_ns),
                columns=rr.Scalars.columns(scalars=np.asarray(series.values[name], dtype=np.float64)),
                strict=True,
            )
        if series.has_cue:
            self._log_cue_series()

    def _log_cue_series(self) -> None:
        """Points per frame decided by each cue, one series per cue that decided any point."""
        series = self.series
        table = series.cue_table()
        for code in np.flatnonzero(table.any(axis=0)).tolist():
            path = f"{self.entities.series(CUE_SERIES)}/{cue_key(code)}"
            lines = rr.SeriesLines(names=cue_name(code), colors=cue_colour(code))
            self.stream.log(path, lines, static=True, strict=True)
            self.stream.send_columns(
                path,
                indexes=self._time_columns(series.frames, series.t_start_ns),
                columns=rr.Scalars.columns(scalars=table[:, code].astype(np.float64)),
                strict=True,
            )
