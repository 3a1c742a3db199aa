"""Ground truth: its Parquet schemas, their writers, and the lookup that evaluates pre-labels.

A truth file (the simulator writes one per recording) has one row per return
keyed by (``recording``, ``frame``, ``ring``, ``column``, ``echo``) with
``label`` 1 for dust; ``frame`` is the source's sweep index, before the
config's ``frames`` slice renumbered the dataset's frames, and ``column`` the
destaggered image column, as the sources lay points out. A truth trajectory
file holds the true ``world <- base_link`` poses of a moving recording. Files
are written through a temporary name and renamed when complete; the lookup
holds only the dust keys of the wanted recording, read batch by batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Self

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from dustdata.dataset.labels import point_keys
from dustdata.errors import BuildError
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST
from dustdata.steps.extract import source_frame

if TYPE_CHECKING:
    from pathlib import Path
    from types import TracebackType

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.poses import Trajectory

TRUTH_FIELD_DOCS: dict[str, str] = {
    "recording": "recording name (a file without this column holds one recording)",
    "frame": "0-based sweep index as the source yields it (before the config's frames slice)",
    "ring": "beam row in the vendor's order (0 = top)",
    "column": "destaggered image column",
    "echo": "0 = first return, 1 = second return",
    "label": "1 dust, 0 not dust",
}
_TRUTH_FIELDS: list[pa.Field[Any]] = [
    pa.field("recording", pa.string(), nullable=False),
    pa.field("frame", pa.uint32(), nullable=False),
    pa.field("ring", pa.uint16(), nullable=False),
    pa.field("column", pa.uint16(), nullable=False),
    pa.field("echo", pa.uint8(), nullable=False),
    pa.field("label", pa.uint8(), nullable=False),
]
#: Schema of a truth file (``truth/<name>.parquet`` of a simulation).
TRUTH_SCHEMA = pa.schema(_TRUTH_FIELDS)
TRAJECTORY_FIELD_DOCS: dict[str, str] = {
    "t_ns": "time on the recording's clock (the bag's), ns",
    "x": "base_link position in the world, metres",
    "y": "base_link position in the world, metres",
    "z": "base_link position in the world, metres",
    "qx": "base_link orientation in the world, unit quaternion x",
    "qy": "base_link orientation in the world, unit quaternion y",
    "qz": "base_link orientation in the world, unit quaternion z",
    "qw": "base_link orientation in the world, unit quaternion w",
}
_TRAJECTORY_FIELDS: list[pa.Field[Any]] = [
    pa.field("t_ns", pa.int64(), nullable=False),
    *(pa.field(name, pa.float64(), nullable=False) for name in ("x", "y", "z", "qx", "qy", "qz", "qw")),
]
#: Schema of a truth trajectory file (``truth/<name>_trajectory.parquet`` of a moving recording).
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

    def add(
        self,
        frame: int,
        ring: npt.ArrayLike,
        column: npt.ArrayLike,
        echo: npt.ArrayLike,
        label: npt.ArrayLike,
    ) -> None:
        """Add the returns of one sweep: their image keys and labels, one entry per return."""
        labels = np.asarray(label).astype(np.uint8)
        self._pending.append(
            {
                "frame": np.full(len(labels), frame, dtype=np.uint32),
                "ring": np.asarray(ring).astype(np.uint16),
                "column": np.asarray(column).astype(np.uint16),
                "echo": np.asarray(echo).astype(np.uint8),
                "label": labels,
            }
        )
        self.rows += len(labels)
        self.dust += int(np.count_nonzero(labels == LABEL_DUST))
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


def write_trajectory(path: Path, trajectory: Trajectory) -> int:
    """Write the samples of a ``world <- base_link`` trajectory (no tail) as a truth trajectory file; rows written."""
    if not np.array_equal(trajectory.tail, np.eye(4)):
        raise ValueError(f"{trajectory.origin}: a truth trajectory holds base_link poses, without a tail")
    translations, quaternions = trajectory.translations, trajectory.quaternions
    columns: dict[str, npt.NDArray[Any]] = {"t_ns": trajectory.times_ns}
    columns |= {name: translations[:, axis] for axis, name in enumerate(("x", "y", "z"))}
    columns |= {name: quaternions[:, axis] for axis, name in enumerate(("qx", "qy", "qz", "qw"))}
    table = pa.table(columns, schema=TRAJECTORY_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return table.num_rows


@dataclass(frozen=True, slots=True)
class TruthLookup:
    """Sorted keys of the ground-truth dust points of one recording (source frame indices)."""

    dust_keys: npt.NDArray[np.int64]

    @classmethod
    def load(cls, path: Path, recording: str) -> TruthLookup:
        """Read the dust keys of ``recording`` (all rows when the file has no ``recording`` column)."""
        try:
            schema = pq.read_schema(path)
        except (OSError, ValueError) as error:
            raise BuildError(f"{path}: cannot read ground truth: {error}") from error
        needed = [name for name in TRUTH_SCHEMA.names if name != "recording"]
        missing = [name for name in needed if name not in schema.names]
        if missing:
            raise BuildError(f"{path}: ground truth lacks columns {missing}")
        parts: list[npt.NDArray[np.int64]] = []
        dataset = ds.dataset(path, format="parquet")
        # batch by batch (row groups of other recordings skipped by their statistics): only dust keys are kept
        where = (pc.field("label") == LABEL_DUST) & (
            (pc.field("recording") == recording) if "recording" in schema.names else pc.scalar(value=True)
        )
        batches = dataset.to_batches(
            columns=needed, filter=where, batch_size=1 << 18, batch_readahead=0, fragment_readahead=0, use_threads=False
        )
        for batch in batches:
            values = {name: batch.column(name).to_numpy(zero_copy_only=False) for name in needed}
            parts.append(point_keys(values["frame"], values["ring"], values["column"], values["echo"]))
        keys = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return cls(np.sort(keys))

    def dust(self, frame: Frame) -> npt.NDArray[np.bool_]:
        """True for the frame's points that are dust in the ground truth."""
        if len(self.dust_keys) == 0:
            return np.zeros(frame.n_points, dtype=bool)
        index = np.full(frame.n_points, source_frame(frame), dtype=np.int64)
        keys = point_keys(index, frame.points["ring"], frame.points["column"], frame.points["echo"])
        slot = np.minimum(np.searchsorted(self.dust_keys, keys), len(self.dust_keys) - 1)
        hit: npt.NDArray[np.bool_] = self.dust_keys[slot] == keys
        return hit
