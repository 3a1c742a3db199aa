"""Per-frame sidecars: which point of the dataset every exported point is.

A sidecar is a Parquet file beside the project's clouds, one row per exported point in
the cloud's order: the point's identity (recording, source frame, ring, column, echo),
the label and label source it had in the build when exported (255 = the pre-labeler left
it unlabeled: its class in the segmentation file is only the score's lean) and the class
written to the segmentation file. The points' digest (identity and coordinates) tells at
import time whether the build still holds the same points.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.labels import LABEL_KEY_COLUMNS, point_keys
from dustdata.files import atomic_path
from dustdata.steps.extract import source_frame
from dustdata.views.labelcloud.project import ProjectError

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

SIDECAR_SCHEMA = pa.schema(
    [
        pa.field("recording", pa.dictionary(pa.int32(), pa.string()), nullable=False),
        pa.field("source_frame", pa.uint32(), nullable=False),
        pa.field("ring", pa.uint16(), nullable=False),
        pa.field("column", pa.uint16(), nullable=False),
        pa.field("echo", pa.uint8(), nullable=False),
        pa.field("label", pa.uint8(), nullable=False),
        pa.field("label_source", pa.uint8(), nullable=False),
        pa.field("class", pa.int8(), nullable=False),
    ]
)


@dataclass(frozen=True, slots=True)
class Sidecar:
    """The exported points of one frame: identity, labels at export, class written."""

    recording: str
    source_frame: int
    ring: npt.NDArray[np.uint16]
    column: npt.NDArray[np.uint16]
    echo: npt.NDArray[np.uint8]
    label: npt.NDArray[np.uint8]
    label_source: npt.NDArray[np.uint8]
    classes: npt.NDArray[np.int8]

    @classmethod
    def of(cls, frame: Frame, classes: npt.NDArray[np.int8]) -> Sidecar:
        """The sidecar of an (already filtered) frame."""
        points = frame.points
        return cls(
            frame.recording,
            source_frame(frame),
            points["ring"],
            points["column"],
            points["echo"],
            points["label"],
            points["label_source"],
            classes,
        )

    def __len__(self) -> int:
        return len(self.ring)

    def keys(self) -> npt.NDArray[np.int64]:
        """The manual-label keys of the points."""
        index = np.full(len(self), self.source_frame, dtype=np.int64)
        return point_keys(index, self.ring, self.column, self.echo)

    def label_table(self, labels: npt.NDArray[np.uint8]) -> pa.Table:
        """A manual-label table giving the points ``labels``; ``previous`` is the class they were shown with."""
        index = np.full(len(self), self.source_frame, dtype=np.uint32)
        return pa.table(
            dict(zip(LABEL_KEY_COLUMNS, (index, self.ring, self.column, self.echo), strict=True))
            | {"label": labels.astype(np.uint8), "previous": self.classes.astype(np.uint8)}
        )

    def write(self, path: Path) -> None:
        """Write the sidecar atomically."""
        count = len(self)
        table = pa.table(
            [
                pa.DictionaryArray.from_arrays(np.zeros(count, dtype=np.int32), pa.array([self.recording])),
                pa.array(np.full(count, self.source_frame, dtype=np.uint32)),
                self.ring,
                self.column,
                self.echo,
                self.label,
                self.label_source,
                self.classes,
            ],
            schema=SIDECAR_SCHEMA,
        )
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp, compression="zstd", store_schema=False)

    @classmethod
    def read(cls, path: Path) -> Sidecar:
        """Read a sidecar.

        Raises:
            ProjectError: not a sidecar, or one of several frames.
        """
        try:
            table = pq.read_table(path, schema=SIDECAR_SCHEMA)
        except (OSError, pa.ArrowInvalid, pa.ArrowTypeError, KeyError) as error:
            raise ProjectError(f"{path}: not a sidecar: {error}") from error
        recordings = table.column("recording").cast(pa.string()).unique().to_pylist()
        frames = np.unique(table.column("source_frame").to_numpy())
        if len(recordings) > 1 or len(frames) > 1:
            raise ProjectError(f"{path}: holds points of several frames")
        column = {name: table.column(name).to_numpy() for name in SIDECAR_SCHEMA.names[2:]}
        return cls(
            str(recordings[0]) if recordings else "",
            int(frames[0]) if len(frames) else 0,
            column["ring"],
            column["column"],
            column["echo"],
            column["label"],
            column["label_source"],
            column["class"],
        )


def points_digest(frame: Frame) -> str:
    """SHA-256 of an (already filtered) frame's point identities and coordinates."""
    points = frame.points
    digest = hashlib.sha256(f"{frame.recording}\0{source_frame(frame)}\0{frame.n_points}\0".encode())
    for name in ("ring", "column", "echo", "x", "y", "z"):
        digest.update(np.ascontiguousarray(points[name]).tobytes())
    return digest.hexdigest()


def check_unique(frame: Frame) -> None:
    """Refuse a frame whose points share a (ring, column, echo): manual labels could not tell them apart.

    Raises:
        ProjectError: two points have the same identity (an unorganized cloud).
    """
    points = frame.points
    keys = point_keys(np.zeros(frame.n_points, dtype=np.int64), points["ring"], points["column"], points["echo"])
    if len(np.unique(keys)) != len(keys):
        raise ProjectError(
            f"recording {frame.recording} frame {frame.frame}: points share a (ring, column, echo) (an unorganized "
            "cloud?): manual labels address points by it, so this recording cannot be labeled in labelCloud"
        )
