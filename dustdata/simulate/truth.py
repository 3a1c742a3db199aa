"""Ground truth files: one row per simulated return, and the robot's true trajectory.

Rows are keyed by (recording, frame, ring, column, echo) exactly as the
sources lay points out: ``frame`` is the sweep index as the source yields it,
``column`` the destaggered image column. Files are streamed sweep by sweep
into a temporary name and renamed when complete.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.files import atomic_path
from dustdata.simulate.trajectory import yaw_quaternion

if TYPE_CHECKING:
    from pathlib import Path
    from types import TracebackType

    from dustdata.simulate.sweep import Sweep
    from dustdata.simulate.trajectory import Trajectory

_TRUTH_FIELDS: list[pa.Field[Any]] = [
    pa.field("recording", pa.string(), nullable=False),
    pa.field("frame", pa.uint32(), nullable=False),
    pa.field("ring", pa.uint16(), nullable=False),
    pa.field("column", pa.uint16(), nullable=False),
    pa.field("echo", pa.uint8(), nullable=False),
    pa.field("label", pa.uint8(), nullable=False),
]
TRUTH_SCHEMA = pa.schema(_TRUTH_FIELDS)

_TRAJECTORY_FIELDS: list[pa.Field[Any]] = [
    pa.field("t_ns", pa.int64(), nullable=False),
    *(pa.field(name, pa.float64(), nullable=False) for name in ("x", "y", "z", "qx", "qy", "qz", "qw")),
]
TRAJECTORY_SCHEMA = pa.schema(_TRAJECTORY_FIELDS)

#: Sweeps buffered per Parquet row group.
SWEEPS_PER_GROUP = 16


class TruthWriter:
    """Streams the true labels of a recording's sweeps into one Parquet file."""

    def __init__(self, path: Path, recording: str) -> None:
        """Open ``path`` (via a temporary name) for ``recording``."""
        self.path = path
        self.recording = recording
        self.rows = 0
        self.dust = 0
        self._atomic = atomic_path(path)
        self._tmp = self._atomic.__enter__()
        self._writer = pq.ParquetWriter(self._tmp, TRUTH_SCHEMA, compression="zstd")
        self._pending: list[dict[str, np.ndarray[Any, Any]]] = []

    def add(self, sweep: Sweep) -> None:
        """Add the returns (range > 0) of one sweep."""
        echo, ring, column = np.nonzero(sweep.range_mm)
        labels = sweep.label[echo, ring, column]
        self._pending.append(
            {
                "frame": np.full(len(echo), sweep.index, dtype=np.uint32),
                "ring": ring.astype(np.uint16),
                "column": column.astype(np.uint16),
                "echo": echo.astype(np.uint8),
                "label": labels.astype(np.uint8),
            }
        )
        self.rows += len(echo)
        self.dust += int(labels.sum())
        if len(self._pending) >= SWEEPS_PER_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        columns = {name: np.concatenate([part[name] for part in self._pending]) for name in self._pending[0]}
        count = len(columns["frame"])
        recording = pa.DictionaryArray.from_arrays(np.zeros(count, dtype=np.int32), pa.array([self.recording])).cast(
            pa.string()
        )
        table = pa.table({"recording": recording, **columns}, schema=TRUTH_SCHEMA)
        self._writer.write_table(table)
        self._pending = []

    def close(self) -> None:
        """Write what is buffered and rename the file into place."""
        self._flush()
        self._writer.close()
        self._atomic.__exit__(None, None, None)

    def abort(self, error: BaseException) -> None:
        """Drop the temporary file after a failure."""
        self._writer.close()
        self._atomic.__exit__(type(error), error, error.__traceback__)

    def __enter__(self) -> Self:
        """Use as a context manager: closed on success, discarded on error."""
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        """Close, or abort when the block raised."""
        if error is None:
            self.close()
        else:
            self.abort(error)


def write_trajectory(
    path: Path, trajectory: Trajectory, times_s: np.ndarray[Any, Any], t_ns: np.ndarray[Any, Any]
) -> int:
    """Write base_link-in-world poses at simulated ``times_s``, stamped ``t_ns``; rows written."""
    x, y, yaw = trajectory.planar(times_s)
    quaternion = yaw_quaternion(yaw)
    table = pa.table(
        {
            "t_ns": np.asarray(t_ns, dtype=np.int64),
            "x": x,
            "y": y,
            "z": np.zeros_like(x),
            "qx": quaternion[:, 0],
            "qy": quaternion[:, 1],
            "qz": quaternion[:, 2],
            "qw": quaternion[:, 3],
        },
        schema=TRAJECTORY_SCHEMA,
    )
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return len(x)
