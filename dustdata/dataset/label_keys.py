"""Old, frame-keyed manual label files converted to source-frame keys, once.

Label files used to be keyed by the dataset frame index, which a change of the config's
``frames`` slice moves onto other frames. The mapping from those indices to source frames
is the one of the build the labels were made against: the ``frames.parquet`` present
when the file is first seen (a build writes its new ``frames.parquet`` only at its end).
:func:`migrate_label_files` rewrites every frame-keyed file in place with a
``source_frame`` column and keeps the original under ``frame-keyed/`` beside it (which
the layer does not read). Indices past the built frames are extended with the slice's
step. A recording without built frames cannot be converted; the build then fails it,
naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.labels import (
    OLD_FRAME_COLUMN,
    ManualLabels,
    is_frame_keyed,
    label_files,
    labeled_recordings,
)
from dustdata.dataset.store import FRAMES_FILE, read_frames
from dustdata.errors import StoreError
from dustdata.files import atomic_path
from dustdata.steps.extract import SOURCE_FRAME_ATTR

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

#: Where the original of a converted file is kept, inside its recording's label folder.
FRAME_KEYED_DIR = "frame-keyed"


@dataclass(frozen=True, slots=True)
class SourceFrames:
    """Dataset frame index -> source frame index of one built recording."""

    sources: npt.NDArray[np.int64]

    @classmethod
    def from_frames(cls, frames: pa.Table, recording: str) -> SourceFrames | None:
        """The mapping of ``recording`` in a ``frames.parquet`` table, or None when it has no frames."""
        import pyarrow.compute as pc  # noqa: PLC0415 - only to convert old label files (0.08 s at every build's start)

        rows = frames.filter(pc.field("recording") == recording).select(["frame", "attrs"]).to_pylist()
        if not rows:
            return None
        rows.sort(key=lambda row: row["frame"])
        sources = [int(json.loads(row["attrs"]).get(SOURCE_FRAME_ATTR, row["frame"])) for row in rows]
        return cls(np.asarray(sources, dtype=np.int64))

    def __call__(self, frames: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """Source frames of dataset ``frames``; those past the end continue with the last step."""
        last = len(self.sources) - 1
        step = int(self.sources[-1] - self.sources[-2]) if last > 0 else 1
        inside = np.minimum(frames, last)
        mapped: npt.NDArray[np.int64] = self.sources[inside] + np.maximum(frames - last, 0) * step
        return mapped


def store_source_frames(store: Path) -> dict[str, SourceFrames]:
    """The mapping of every recording built in ``store`` (none when it has no ``frames.parquet``)."""
    if not (store / FRAMES_FILE).is_file():
        return {}
    frames = read_frames(store)
    names = sorted({str(name) for name in frames.column("recording").to_pylist()})
    found = {name: SourceFrames.from_frames(frames, name) for name in names}
    return {name: mapping for name, mapping in found.items() if mapping is not None}


def load_manual_labels(store: Path, recording: str) -> ManualLabels:
    """The recording's manual labels, frame-keyed files converted in memory with the build's frames.

    Raises:
        StoreError: a label file is invalid, or frame-keyed and the build has no frames to convert it.
    """
    mapping = store_source_frames(store).get(recording) if _has_frame_keyed(store, recording) else None
    return ManualLabels.load(store, recording, mapping)


def _has_frame_keyed(store: Path, recording: str) -> bool:
    return any(is_frame_keyed(path) for path in label_files(store, recording))


def migrate_label_files(store: Path) -> list[Path]:
    """Rewrite every frame-keyed label file of ``store`` with source-frame keys; return them.

    Files whose frame column is not valid, and recordings without built frames, are left
    as they are: reading them names the problem.
    """
    candidates = {
        name: [path for path in label_files(store, name) if is_frame_keyed(path)] for name in labeled_recordings(store)
    }
    if not any(candidates.values()):
        return []
    mappings = store_source_frames(store)
    converted: list[Path] = []
    for recording, paths in candidates.items():
        mapping = mappings.get(recording)
        if mapping is None:
            continue
        converted.extend(path for path in paths if _convert(path, mapping))
    return converted


def _convert(path: Path, mapping: SourceFrames) -> bool:
    """Rewrite one file keyed by ``source_frame``, original kept; False when its frame column is invalid."""
    table = pq.read_table(path)
    frame = table.column(OLD_FRAME_COLUMN)
    try:
        values = frame.to_numpy().astype(np.int64, casting="same_kind")
    except (TypeError, pa.ArrowInvalid):
        return False
    if frame.null_count or (values < 0).any():
        return False
    source = pa.array(mapping(values).astype(np.uint32), type=pa.uint32())
    position = table.schema.get_field_index(OLD_FRAME_COLUMN)
    rewritten = table.set_column(position, pa.field("source_frame", pa.uint32(), nullable=False), source)
    rewritten = rewritten.replace_schema_metadata(table.schema.metadata)
    keep = _backup_path(path)
    keep.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(keep) as tmp:
            tmp.write_bytes(path.read_bytes())
        with atomic_path(path) as tmp:
            pq.write_table(rewritten, tmp)
    except OSError as error:
        raise StoreError(f"{path}: cannot convert the frame-keyed label file: {error.strerror or error}") from error
    return True


def _backup_path(path: Path) -> Path:
    """A name under ``frame-keyed/`` that no earlier conversion used."""
    folder = path.parent / FRAME_KEYED_DIR
    candidate = folder / path.name
    counter = 1
    while candidate.exists():
        counter += 1
        candidate = folder / f"{path.stem}-{counter}{path.suffix}"
    return candidate
