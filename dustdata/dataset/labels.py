"""The manual labels layer: human labels that survive rebuilds and override pre-labels.

Layout inside a build directory::

    labels/recording=<name>/<anything>.parquet   columns frame, ring, column, echo, label

Rows are keyed by (recording, frame, ring, column, echo) with ``frame`` the
dataset frame index. Files are applied in name order, so a later file
overrides an earlier one for the same key. ``dustdata build`` never writes or
deletes this directory; it only reads it and sets ``label_source = 2`` where
a manual label applies. A label other than 0 (not dust), 1 (dust) or 255
(unlabeled) is an error naming the file; rows that match no point of the
built recording are reported in one warning per file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.errors import StoreError
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

LABELS_DIR = "labels"
LABEL_KEY_COLUMNS = ("frame", "ring", "column", "echo")
#: The label values a manual label file may hold.
LABEL_VALUES = (LABEL_NONDUST, LABEL_DUST, LABEL_UNLABELED)
#: The largest value each key column may hold (what :func:`point_keys` packs without overlap).
_KEY_LIMITS = {"frame": (1 << 23) - 1, "ring": (1 << 16) - 1, "column": (1 << 16) - 1, "echo": (1 << 8) - 1}

LABELS_SCHEMA = pa.schema(
    [
        pa.field("frame", pa.uint32(), nullable=False),
        pa.field("ring", pa.uint16(), nullable=False),
        pa.field("column", pa.uint16(), nullable=False),
        pa.field("echo", pa.uint8(), nullable=False),
        pa.field("label", pa.uint8(), nullable=False),
    ]
)


def labels_dir(store: Path, recording: str) -> Path:
    """Directory of one recording's manual label files."""
    return store / LABELS_DIR / f"recording={recording}"


def label_files(store: Path, recording: str) -> list[Path]:
    """The recording's label files in application order."""
    directory = labels_dir(store, recording)
    if not directory.is_dir():
        return []
    return sorted(path for path in directory.glob("*.parquet") if not path.name.startswith("."))


def point_keys(
    frame: npt.NDArray[np.integer],
    ring: npt.NDArray[np.integer],
    column: npt.NDArray[np.integer],
    echo: npt.NDArray[np.integer],
) -> npt.NDArray[np.int64]:
    """Pack (frame, ring, column, echo) into one sortable int64."""
    keys: npt.NDArray[np.int64] = (
        (frame.astype(np.int64) << 40)
        | (ring.astype(np.int64) << 24)
        | (column.astype(np.int64) << 8)
        | echo.astype(np.int64)
    )
    return keys


def write_manual_labels(store: Path, recording: str, table: pa.Table, name: str = "manual") -> Path:
    """Write a label file atomically (what a labeling tool calls)."""
    path = labels_dir(store, recording) / f"{name}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        pq.write_table(table.select(LABELS_SCHEMA.names).cast(LABELS_SCHEMA), tmp)
    return path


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
    def load(cls, store: Path, recording: str) -> ManualLabels:
        """Read all label files of ``recording`` (later files win).

        Raises:
            StoreError: a file is not a label file, or holds a label or key out of range.
        """
        files: list[_LabelFile] = []
        label_parts: list[npt.NDArray[np.uint8]] = []
        for path in label_files(store, recording):
            keys, labels = _read_label_file(path)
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

    def apply(self, frame: Frame) -> Frame:
        """Override labels of points that have a manual label (``label_source = 2``)."""
        if len(self.keys) == 0 or frame.n_points == 0:
            return frame
        points = frame.points
        frame_column = np.full(frame.n_points, frame.frame, dtype=np.int64)
        keys = point_keys(frame_column, points["ring"], points["column"], points["echo"])
        slot = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        hit = self.keys[slot] == keys
        if not hit.any():
            return frame
        self.matched[slot[hit]] = True
        label = points["label"].copy()
        source = points["label_source"].copy()
        label[hit] = self.labels[slot[hit]]
        source[hit] = SOURCE_MANUAL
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
                    f"{self.recording!r} and were ignored (frame is the dataset frame index, after the "
                    "frames slice; points dropped by the range and crop filters have no label)",
                    stacklevel=2,
                )


def _read_label_file(path: Path) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
    """The packed keys and labels of one file, in its row order, checked."""
    try:
        table = pq.read_table(path, columns=[*LABEL_KEY_COLUMNS, "label"])
    except (pa.ArrowInvalid, OSError, KeyError) as error:
        raise StoreError(f"{path}: not a manual label file: {error}") from error
    columns: dict[str, npt.NDArray[np.int64]] = {}
    for name in (*LABEL_KEY_COLUMNS, "label"):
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
    for name, limit in _KEY_LIMITS.items():
        values = columns[name]
        outside = (values < 0) | (values > limit)
        if outside.any():
            row = int(np.argmax(outside))
            raise StoreError(f"{path}: row {row}: {name} {int(values[row])} is outside 0..{limit}")
    keys = point_keys(columns["frame"], columns["ring"], columns["column"], columns["echo"])
    return keys, label.astype(np.uint8)
