"""The canonical in-memory unit: one LiDAR sweep as columnar numpy arrays.

Every source yields :class:`Frame` objects, every processing step maps Frames to
Frames and every view is written from Frames read back from the store. Points
are one row per return; the column names and dtypes are those of the on-disk
point schema (``schemas/points.schema.json``), minus ``recording`` which lives
on the Frame itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

#: Canonical point columns and their dtypes, in store order (``recording`` excluded).
POINT_COLUMNS: dict[str, np.dtype[Any]] = {
    "frame": np.dtype(np.uint32),
    "ring": np.dtype(np.uint16),
    "column": np.dtype(np.uint16),
    "echo": np.dtype(np.uint8),
    "t_ns": np.dtype(np.int64),
    "x": np.dtype(np.float32),
    "y": np.dtype(np.float32),
    "z": np.dtype(np.float32),
    "range_mm": np.dtype(np.uint32),
    "intensity": np.dtype(np.float32),
    "reflectivity": np.dtype(np.uint16),
    "ambient": np.dtype(np.uint16),
    "label": np.dtype(np.uint8),
    "label_source": np.dtype(np.uint8),
}

#: Most nearest neighbours in the previous frame a store carries per point (``steps/temporal.py``).
TEMPORAL_K_MAX = 8
#: Per-neighbour temporal columns: ``prev_knn_<what>_<j>``, neighbour ``j`` (0 = nearest) in frame t-1.
TEMPORAL_KNN_FIELDS = ("distance", "intensity", "weight")

#: Optional point columns that steps may add; written when present.
OPTIONAL_POINT_COLUMNS: dict[str, np.dtype[Any]] = {
    "prelabel_score": np.dtype(np.float32),
    "prelabel_cue": np.dtype(np.uint8),
    **{name: np.dtype(np.float32) for name in ("prev_dx", "prev_dy", "prev_dz", "prev_distance")},
    **{
        f"prev_knn_{what}_{neighbour}": np.dtype(np.float32)
        for neighbour in range(TEMPORAL_K_MAX)
        for what in TEMPORAL_KNN_FIELDS
    },
}

#: Value of ``ring``/``column`` when a source cannot know it (unorganized clouds).
UNKNOWN_INDEX = 0xFFFF

LABEL_NONDUST = 0
LABEL_DUST = 1
LABEL_UNLABELED = 255

SOURCE_NONE = 0
SOURCE_PRELABEL = 1
SOURCE_MANUAL = 2
SOURCE_SIMULATION = 3

IDENTITY_POSE: npt.NDArray[np.float64] = np.eye(4, dtype=np.float64)
IDENTITY_POSE.setflags(write=False)


#: Every column a Frame may carry, canonical and optional, and its dtype.
KNOWN_COLUMNS: dict[str, np.dtype[Any]] = {**POINT_COLUMNS, **OPTIONAL_POINT_COLUMNS}


@dataclass(frozen=True, slots=True)
class Frame:
    """One sweep: per-point columns plus the frame's identity, time span and pose.

    ``points`` maps column name to a 1-D array; all arrays have the same length
    and the canonical dtype. ``frame`` is the 0-based index within the
    recording; the per-point ``frame`` column is derived from it when written.
    ``frame_id`` is the sensor's own sweep counter (Ouster ``frame_id``, the
    message sequence for bags); ``coord_frame`` names the coordinate frame the
    points are in. ``pose`` is the 4x4 sensor-to-world transform at ``t_start_ns`` (identity for
    a static sensor). ``attrs`` carries per-frame facts such as ``deskewed``.
    """

    recording: str
    frame: int
    frame_id: int
    t_start_ns: int
    t_end_ns: int
    points: Mapping[str, npt.NDArray[Any]]
    pose: npt.NDArray[np.float64] = field(default_factory=IDENTITY_POSE.copy)
    complete: bool = True
    coord_frame: str = "os_sensor"
    attrs: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_columns(self, self.points)
        _check_pose(self, self.pose)

    @property
    def n_points(self) -> int:
        """Number of points (returns) in the frame."""
        for values in self.points.values():
            return len(values)
        return 0

    def select(self, mask: npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> Frame:
        """Keep the points chosen by a boolean mask or index array.

        A mask that keeps every point returns this frame (no copy); one that
        keeps a long first block of points copies that block whole (a mask
        drops few points, most often from the end: second returns, far ranges).
        The columns are not checked again: picked alike, they keep their dtypes and one length.
        """
        chosen: npt.NDArray[Any] = np.asarray(mask)
        if chosen.dtype != np.bool_:
            return self._derived(points={name: values[chosen] for name, values in self.points.items()})
        kept = int(np.count_nonzero(chosen))
        if kept == len(chosen) == self.n_points:
            return self
        block = int(np.argmin(chosen))  # points before the first dropped one
        if block < len(chosen) // 2:
            return self._derived(points={name: values[chosen] for name, values in self.points.items()})
        rest = chosen[block:]
        return self._derived(
            points={name: _block_then(values, block, rest, kept) for name, values in self.points.items()}
        )

    def with_points(self, **columns: npt.NDArray[Any]) -> Frame:
        """Return a copy with columns added or replaced (only those are checked: the others were)."""
        kept = next((values for name, values in self.points.items() if name not in columns), None)
        _check_columns(self, columns, -1 if kept is None else len(kept))
        return self._derived(points={**self.points, **columns})

    def with_meta(
        self,
        *,
        recording: str | None = None,
        frame: int | None = None,
        pose: npt.NDArray[np.float64] | None = None,
        attrs: Mapping[str, str] | None = None,
    ) -> Frame:
        """Return a copy with identity, pose or attributes changed (a new pose is checked, the points are not)."""
        if pose is not None:
            _check_pose(self, pose)
        return self._derived(
            recording=self.recording if recording is None else recording,
            frame=self.frame if frame is None else frame,
            pose=self.pose if pose is None else pose,
            attrs=self.attrs if attrs is None else attrs,
        )

    def _derived(self, **changes: Any) -> Frame:
        """A copy with ``changes``, without :meth:`__post_init__`: the caller checked what changes.

        A frame is derived several times per sweep (selected, renumbered, labeled):
        checking every column again each time cost more than the copy of the fields.
        """
        derived: Frame = object.__new__(Frame)
        for name in _FIELD_NAMES:
            object.__setattr__(derived, name, changes[name] if name in changes else getattr(self, name))
        return derived


#: The Frame's fields, in order (what :meth:`Frame._derived` copies).
_FIELD_NAMES = tuple(item.name for item in fields(Frame))


def _check_columns(frame: Frame, columns: Mapping[str, npt.NDArray[Any]], count: int = -1) -> None:
    """Every column of ``columns`` has ``count`` values (-1: as many as the first) and its known dtype."""
    for name, values in columns.items():
        if len(values) != count and count >= 0:
            lengths = {name: len(values) for name, values in {**frame.points, **columns}.items()}
            msg = f"frame {frame.recording}#{frame.frame}: point columns differ in length: {lengths}"
            raise ValueError(msg)
        count = len(values)
        expected = KNOWN_COLUMNS.get(name)
        # `is` first: a column of a canonical dtype holds numpy's one instance of it
        if expected is not None and values.dtype is not expected and values.dtype != expected:
            msg = f"frame {frame.recording}#{frame.frame}: column {name} is {values.dtype}, expected {expected}"
            raise ValueError(msg)


def _check_pose(frame: Frame, pose: npt.NDArray[np.float64]) -> None:
    if pose.shape != (4, 4):
        msg = f"frame {frame.recording}#{frame.frame}: pose must be 4x4, got {pose.shape}"
        raise ValueError(msg)


def _block_then(values: npt.NDArray[Any], block: int, rest: npt.NDArray[np.bool_], kept: int) -> npt.NDArray[Any]:
    """``values[:block]`` followed by the items of ``values[block:]`` that ``rest`` keeps: ``kept`` in all."""
    selected = np.empty(kept, dtype=values.dtype)
    selected[:block] = values[:block]
    selected[block:] = values[block:][rest]
    return selected


def empty_points(n_points: int = 0) -> dict[str, npt.NDArray[Any]]:
    """Canonical point columns of length ``n_points`` (labels set to unlabeled)."""
    columns = {name: np.zeros(n_points, dtype=dtype) for name, dtype in POINT_COLUMNS.items()}
    del columns["frame"]
    columns["label"][:] = LABEL_UNLABELED
    return columns


def make_points(n_points: int, **values: npt.ArrayLike) -> dict[str, npt.NDArray[Any]]:
    """Canonical point columns filled from ``values`` (cast to the canonical dtypes).

    Columns not given are zero, except ``label`` which defaults to unlabeled.
    """
    columns = empty_points(n_points)
    for name, given in values.items():
        dtype = KNOWN_COLUMNS.get(name)
        if dtype is None:
            msg = f"unknown point column {name!r}"
            raise ValueError(msg)
        columns[name] = np.asarray(given).astype(dtype, copy=False).reshape(n_points)
    return columns
