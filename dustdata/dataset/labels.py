"""The manual labels layer: human labels that survive rebuilds and override pre-labels.

Layout inside a build directory::

    labels/recording=<name>/<anything>.parquet   columns source_frame, ring, column, echo, label

Rows are keyed by (recording, source_frame, ring, column, echo) with ``source_frame`` the
frame's index in its recording *before* the config's ``frames`` slice (what
``frames.parquet`` keeps in ``attrs.source_frame``), so editing the slice leaves every label
on its point. Files written before that key have a ``frame`` column (the dataset frame
index); :mod:`dustdata.dataset.label_keys` converts them once. Files are applied in name
order, so a later file overrides an earlier one for the same key. ``dustdata build`` never
writes or deletes label files (bar that one conversion); it reads them and sets
``label_source = 2`` where a manual label applies. A label other than 0 (not dust), 1 (dust)
or 255 (unlabeled) is an error naming the file; rows that match no point of the built
recording are reported in one warning per file. A file may carry provenance (who wrote it,
when, from what) as JSON in its Parquet metadata under :data:`PROVENANCE_KEY`.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.errors import StoreError
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL
from dustdata.steps.extract import source_frame

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

    #: Maps dataset frame indices of one recording to source frame indices (old files only).
    SourceFrameMap = Callable[[npt.NDArray[np.int64]], npt.NDArray[np.int64]]

LABELS_DIR = "labels"
#: The key column of files written before labels were keyed by source frame.
OLD_FRAME_COLUMN = "frame"
LABEL_KEY_COLUMNS = ("source_frame", "ring", "column", "echo")
#: The label values a manual label file may hold.
LABEL_VALUES = (LABEL_NONDUST, LABEL_DUST, LABEL_UNLABELED)
#: The largest value each key column may hold (what :func:`point_keys` packs without overlap).
_KEY_LIMITS = {
    "source_frame": (1 << 23) - 1,
    "ring": (1 << 16) - 1,
    "column": (1 << 16) - 1,
    "echo": (1 << 8) - 1,
}
#: Parquet metadata key of a file's provenance (a JSON object).
PROVENANCE_KEY = b"dustdata.provenance"

LABELS_SCHEMA = pa.schema(
    [
        pa.field("source_frame", pa.uint32(), nullable=False),
        pa.field("ring", pa.uint16(), nullable=False),
        pa.field("column", pa.uint16(), nullable=False),
        pa.field("echo", pa.uint8(), nullable=False),
        pa.field("label", pa.uint8(), nullable=False),
    ]
)
#: The layout of files keyed by the dataset frame index (before source frames).
OLD_LABELS_SCHEMA = pa.schema([pa.field(OLD_FRAME_COLUMN, pa.uint32(), nullable=False), *list(LABELS_SCHEMA)[1:]])


def labels_dir(store: Path, recording: str) -> Path:
    """Directory of one recording's manual label files."""
    return store / LABELS_DIR / f"recording={recording}"


def label_files(store: Path, recording: str) -> list[Path]:
    """The recording's label files in application order."""
    directory = labels_dir(store, recording)
    if not directory.is_dir():
        return []
    return sorted(path for path in directory.glob("*.parquet") if not path.name.startswith("."))


def labeled_recordings(store: Path) -> list[str]:
    """Names of the recordings that have a label directory, sorted."""
    root = store / LABELS_DIR
    if not root.is_dir():
        return []
    return sorted(path.name.removeprefix("recording=") for path in root.glob("recording=*") if path.is_dir())


#: Bit position of the frame index in a point key (ring, column and echo fill the bits below it).
FRAME_SHIFT = 40


def point_keys(
    frame: npt.NDArray[np.integer],
    ring: npt.NDArray[np.integer],
    column: npt.NDArray[np.integer],
    echo: npt.NDArray[np.integer],
) -> npt.NDArray[np.int64]:
    """Pack (frame, ring, column, echo) into one sortable int64."""
    keys: npt.NDArray[np.int64] = (
        (frame.astype(np.int64) << FRAME_SHIFT)
        | (ring.astype(np.int64) << 24)
        | (column.astype(np.int64) << 8)
        | echo.astype(np.int64)
    )
    return keys


def key_pixels(
    keys: npt.NDArray[np.int64],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """(ring, column, echo) of point keys below the frame bits: :func:`point_keys` undone."""
    return keys >> 24, (keys >> 8) & 0xFFFF, keys & 0xFF


def frame_point_keys(frame: Frame) -> npt.NDArray[np.int64]:
    """The label keys of a frame's points (its source frame index, ring, column, echo)."""
    points = frame.points
    index = np.full(frame.n_points, source_frame(frame), dtype=np.int64)
    return point_keys(index, points["ring"], points["column"], points["echo"])


def write_manual_labels(
    store: Path,
    recording: str,
    table: pa.Table,
    name: str = "manual",
    provenance: Mapping[str, Any] | None = None,
) -> Path:
    """Write a label file atomically (what a labeling tool calls).

    ``table`` is keyed by ``source_frame``; a table with a ``frame`` column instead (the
    dataset frame index, the old key) is written as it is and converted by the next build.
    """
    schema = LABELS_SCHEMA if "source_frame" in table.column_names else OLD_LABELS_SCHEMA
    if provenance is not None:
        schema = schema.with_metadata({PROVENANCE_KEY: json.dumps(dict(provenance), sort_keys=True).encode()})
    path = labels_dir(store, recording) / f"{name}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        pq.write_table(table.select(schema.names).cast(schema), tmp)
    return path


def read_provenance(path: Path) -> dict[str, Any] | None:
    """The provenance a label file carries, or None (a file of another tool, or unreadable)."""
    try:
        metadata = pq.read_schema(path).metadata or {}
        document = json.loads(metadata[PROVENANCE_KEY])
    except (OSError, KeyError, ValueError, pa.ArrowInvalid):
        return None
    return document if isinstance(document, dict) else None


def is_frame_keyed(path: Path) -> bool:
    """True for a label file keyed by the dataset frame index (written before source frames)."""
    try:
        names = pq.read_schema(path).names
    except (OSError, pa.ArrowInvalid):
        return False
    return OLD_FRAME_COLUMN in names and "source_frame" not in names


@dataclass(frozen=True, slots=True)
class _LabelFile:
    """One file's keys, kept to say how many of its rows matched no point."""

    path: Path
    keys: npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class ManualLabels:
    """Sorted keys and labels of one recording's manual labels.

    :meth:`apply` marks the keys it found in ``matched``; :meth:`warn_unmatched`
    then names the files with rows that matched nothing.
    """

    keys: npt.NDArray[np.int64]
    labels: npt.NDArray[np.uint8]
    matched: npt.NDArray[np.bool_]
    files: tuple[_LabelFile, ...] = ()
    recording: str = ""

    @classmethod
    def load(cls, store: Path, recording: str, source_frames: SourceFrameMap | None = None) -> ManualLabels:
        """Read all label files of ``recording`` (later files win).

        ``source_frames`` converts the keys of old, frame-keyed files; without it such a
        file is an error (the build converts them before it reads them).

        Raises:
            StoreError: a file is not a label file, holds a label or key out of range, or
                is frame-keyed and cannot be converted.
        """
        files: list[_LabelFile] = []
        label_parts: list[npt.NDArray[np.uint8]] = []
        for path in label_files(store, recording):
            keys, labels = read_label_file(path, source_frames, recording=recording)
            files.append(_LabelFile(path, keys))
            label_parts.append(labels)
        if not files:
            empty = np.zeros(0, dtype=np.int64)
            return cls(empty, np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=bool), recording=recording)
        keys = np.concatenate([item.keys for item in files])
        labels = np.concatenate(label_parts)
        # keep the last occurrence of each key: unique over the reversed arrays keeps the first seen.
        unique, first_from_end = np.unique(keys[::-1], return_index=True)
        matched = np.zeros(len(unique), dtype=bool)
        return cls(unique, labels[::-1][first_from_end], matched, tuple(files), recording)

    def __len__(self) -> int:
        """Number of labeled points."""
        return len(self.keys)

    def lookup(self, keys: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.uint8]]:
        """Which of ``keys`` have a manual label, and the label (0 where they have none)."""
        if len(self.keys) == 0:
            return np.zeros(len(keys), dtype=bool), np.zeros(len(keys), dtype=np.uint8)
        slot = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        hit = self.keys[slot] == keys
        self.matched[slot[hit]] = True
        return hit, np.where(hit, self.labels[slot], 0).astype(np.uint8)

    def apply(self, frame: Frame) -> Frame:
        """Override labels of points that have a manual label (``label_source = 2``)."""
        if len(self.keys) == 0 or frame.n_points == 0:
            return frame
        hit, manual = self.lookup(frame_point_keys(frame))
        if not hit.any():
            return frame
        points = frame.points
        label = np.where(hit, manual, points["label"]).astype(np.uint8)
        source = np.where(hit, SOURCE_MANUAL, points["label_source"]).astype(np.uint8)
        return frame.with_points(label=label, label_source=source)

    def warn_unmatched(self) -> None:
        """Warn, once per file, about label rows that matched no point of the frames applied."""
        unmatched = self.keys[~self.matched]
        if not len(unmatched):
            return
        for item in self.files:
            count = int(np.count_nonzero(np.isin(item.keys, unmatched)))
            if count:
                warnings.warn(
                    f"{item.path}: {count} of {len(item.keys)} label rows match no point of recording "
                    f"{self.recording!r} and were ignored (source_frame is the frame's index in the recording "
                    "before the frames slice; points dropped by the range and crop filters have no label)",
                    stacklevel=2,
                )


def read_label_file(
    path: Path, source_frames: SourceFrameMap | None = None, *, recording: str = ""
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
    """The packed keys and labels of one file, in its row order, checked.

    Raises:
        StoreError: not a label file, a value out of range, or frame-keyed without ``source_frames``.
    """
    try:
        names = pq.read_schema(path).names
    except (pa.ArrowInvalid, OSError) as error:
        raise StoreError(f"{path}: not a manual label file: {error}") from error
    old = OLD_FRAME_COLUMN in names and "source_frame" not in names
    key_names = (OLD_FRAME_COLUMN, *LABEL_KEY_COLUMNS[1:]) if old else LABEL_KEY_COLUMNS
    columns = _checked_columns(path, (*key_names, "label"))
    if old:
        if source_frames is None:
            raise StoreError(
                f"{path}: keyed by the dataset frame index (column frame, the format before source frames) and "
                f"it could not be converted: the build has no built frames of recording {recording!r} to map "
                "them with; key its rows by source_frame (the frame's index before the frames slice)"
            )
        columns["source_frame"] = np.minimum(source_frames(columns.pop(OLD_FRAME_COLUMN)), _KEY_LIMITS["source_frame"])
    keys = point_keys(columns["source_frame"], columns["ring"], columns["column"], columns["echo"])
    return keys, columns["label"].astype(np.uint8)


def _checked_columns(path: Path, names: tuple[str, ...]) -> dict[str, npt.NDArray[np.int64]]:
    """The columns ``names`` of a label file as int64, each value in range."""
    try:
        table = pq.read_table(path, columns=list(names))
    except (pa.ArrowInvalid, OSError, KeyError) as error:
        raise StoreError(f"{path}: not a manual label file: {error}") from error
    columns: dict[str, npt.NDArray[np.int64]] = {}
    for name in names:
        column = table.column(name)
        if column.null_count:
            raise StoreError(f"{path}: column {name} has {column.null_count} empty values")
        try:
            columns[name] = column.to_numpy().astype(np.int64, casting="same_kind")
        except TypeError as error:
            raise StoreError(f"{path}: column {name} is {column.type}, not integers") from error
    label = columns["label"]
    bad = ~np.isin(label, LABEL_VALUES)
    if bad.any():
        row = int(np.argmax(bad))
        raise StoreError(
            f"{path}: row {row}: label {int(label[row])} is not 0 (not dust), 1 (dust) or 255 (unlabeled)"
            f"{f' ({int(np.count_nonzero(bad))} such rows)' if np.count_nonzero(bad) > 1 else ''}"
        )
    for name in names[:-1]:
        limit = _KEY_LIMITS["source_frame" if name == OLD_FRAME_COLUMN else name]
        values = columns[name]
        outside = (values < 0) | (values > limit)
        if outside.any():
            row = int(np.argmax(outside))
            raise StoreError(f"{path}: row {row}: {name} {int(values[row])} is outside 0..{limit}")
    return columns
