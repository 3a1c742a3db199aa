"""The manual labels layer: human labels that survive rebuilds and override pre-labels.

Layout inside a build directory::

    labels/recording=<name>/<anything>.parquet   columns frame, ring, column, echo, label

Rows are keyed by (recording, frame, ring, column, echo) with ``frame`` the
dataset frame index. Files are applied in name order, so a later file
overrides an earlier one for the same key. ``dustdata build`` never writes or
deletes this directory; it only reads it and sets ``label_source = 2`` where
a manual label applies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.errors import StoreError
from dustdata.files import atomic_path
from dustdata.frame import SOURCE_MANUAL

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

LABELS_DIR = "labels"
LABEL_KEY_COLUMNS = ("frame", "ring", "column", "echo")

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
class ManualLabels:
    """Sorted keys and labels of one recording's manual labels."""

    keys: npt.NDArray[np.int64]
    labels: npt.NDArray[np.uint8]

    @classmethod
    def load(cls, store: Path, recording: str) -> ManualLabels:
        """Read all label files of ``recording`` (later files win)."""
        key_parts: list[npt.NDArray[np.int64]] = []
        label_parts: list[npt.NDArray[np.uint8]] = []
        for path in label_files(store, recording):
            try:
                table = pq.read_table(path, columns=[*LABEL_KEY_COLUMNS, "label"])
            except (pa.ArrowInvalid, OSError, KeyError) as error:
                raise StoreError(f"{path}: not a manual label file: {error}") from error
            columns = {name: table.column(name).to_numpy() for name in table.column_names}
            key_parts.append(point_keys(columns["frame"], columns["ring"], columns["column"], columns["echo"]))
            label_parts.append(columns["label"].astype(np.uint8))
        if not key_parts:
            return cls(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8))
        keys = np.concatenate(key_parts)
        labels = np.concatenate(label_parts)
        # keep the last occurrence of each key: unique over the reversed arrays keeps the first seen.
        unique, first_from_end = np.unique(keys[::-1], return_index=True)
        return cls(unique, labels[::-1][first_from_end])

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
        label = points["label"].copy()
        source = points["label_source"].copy()
        label[hit] = self.labels[slot[hit]]
        source[hit] = SOURCE_MANUAL
        return frame.with_points(label=label, label_source=source)
