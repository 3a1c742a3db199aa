"""Ground truth for evaluating pre-labels: which points of a recording are dust.

The truth file (the simulator writes one per recording) has one row per
return keyed by (``recording``, ``frame``, ``ring``, ``column``, ``echo``)
with ``label`` 1 for dust; ``frame`` is the source's sweep index, before the
config's ``frames`` slice renumbered the dataset's frames. Only the dust keys
of the wanted recording are held, read batch by batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from dustdata.dataset.labels import point_keys
from dustdata.errors import BuildError
from dustdata.frame import LABEL_DUST
from dustdata.steps.extract import source_frame

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame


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
        needed = ["frame", "ring", "column", "echo", "label"]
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
