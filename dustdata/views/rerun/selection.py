"""What one ``dustdata qa`` call shows: which recordings of a build, which of their frames, what kind.

Everything here comes from ``frames.parquet`` (one row per frame: index, time, pose), when the
build has one ``manifest.json`` (each recording's kind), and the footer of each recording's
point file (whether it has the optional ``prelabel_cue`` column). A store without a manifest
(the output of ``dustdata ingest``) is static when every pose is the identity, moving otherwise.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.store import FRAMES_FILE, PART_NAME, POINTS_DIR, read_frames
from dustdata.errors import StoreError

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt
    import pyarrow as pa

Kind = Literal["static", "moving"]

#: Sensor times at or after 2000-01-01 are wall-clock (ROS stamps); earlier ones count from the
#: sensor's power-up (Ouster captures) and are shown as durations.
EPOCH_TIME_FROM_NS = 946_684_800 * 10**9


@dataclass(frozen=True, slots=True)
class RecordingSelection:
    """One recording's frames to show: dataset frame indices, start times and poses, in order."""

    name: str
    kind: Kind
    n_frames: int
    frames: npt.NDArray[np.int64]
    t_start_ns: npt.NDArray[np.int64]
    poses: npt.NDArray[np.float64]
    #: The store has the deciding cue of every point (``prelabel_cue``; older builds do not).
    has_cue: bool = False


@dataclass(frozen=True, slots=True)
class Selection:
    """The recordings of one call and how their sensor time is shown."""

    build: Path
    recordings: tuple[RecordingSelection, ...]
    epoch_time: bool
    recording_id: str

    @property
    def n_frames(self) -> int:
        """Frames shown, over all recordings."""
        return sum(len(recording.frames) for recording in self.recordings)


def _manifest_kinds(build: Path) -> dict[str, str]:
    path = build / MANIFEST_FILE
    if not path.is_file():
        return {}
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        return {entry["name"]: entry["kind"] for entry in document["recordings"]}
    except (ValueError, KeyError, TypeError) as error:
        raise StoreError(f"{path}: not a dustdata manifest: {error}") from error


def _has_cue(build: Path, name: str) -> bool:
    """Whether the recording's point file has the ``prelabel_cue`` column (its footer only)."""
    try:
        return "prelabel_cue" in pq.read_schema(build / POINTS_DIR / f"recording={name}" / PART_NAME).names
    except (OSError, ValueError):
        return False  # a missing or unreadable point file is reported when its frames are read


def _recording(table: pa.Table, name: str, kind: str | None, frames: slice) -> RecordingSelection:
    rows = table.filter(pc.field("recording") == name)
    index = rows.column("frame").to_numpy().astype(np.int64)
    order = np.argsort(index, kind="stable")
    picked = order[frames]
    poses = np.asarray(pc.list_flatten(rows.column("pose")), dtype=np.float64).reshape(-1, 4, 4)
    if kind not in {"static", "moving"}:
        kind = "static" if np.allclose(poses, np.eye(4)) else "moving"
    return RecordingSelection(
        name=name,
        kind="static" if kind == "static" else "moving",
        n_frames=len(index),
        frames=index[picked],
        t_start_ns=rows.column("t_start_ns").to_numpy().astype(np.int64)[picked],
        poses=poses[picked],
    )


def select(build: Path, recordings: Sequence[str] = (), frames: slice | None = None) -> Selection:
    """The recordings of ``build`` to show (all when none are named) and their frames ``frames``.

    Raises:
        StoreError: ``build`` is not a store, holds no frames, lacks a named recording, or
            ``frames`` selects no frame of any recording.
    """
    build = Path(build)
    table = read_frames(build)
    names = sorted({str(name) for name in table.column("recording").to_pylist()})
    if not names:
        raise StoreError(f"{build}: the build holds no frames (nothing to check)")
    unknown = [name for name in recordings if name not in names]
    if unknown:
        raise StoreError(f"{build}: no recording {unknown[0]!r}; it has {', '.join(names)}")
    wanted = list(dict.fromkeys(recordings)) or names
    kinds = _manifest_kinds(build)
    chosen = [_recording(table, name, kinds.get(name), frames or slice(None)) for name in wanted]
    chosen = [replace(recording, has_cue=_has_cue(build, recording.name)) for recording in chosen]
    shown = tuple(recording for recording in chosen if len(recording.frames))
    if not shown:
        counts = ", ".join(f"{recording.name} has {recording.n_frames}" for recording in chosen)
        raise StoreError(f"{build}: the frame selection selects no frames ({counts})")
    starts = np.concatenate([recording.t_start_ns for recording in shown])
    digest = hashlib.sha256((build / FRAMES_FILE).read_bytes())
    digest.update(repr([(recording.name, recording.frames.tolist()) for recording in shown]).encode())
    return Selection(
        build=build,
        recordings=shown,
        epoch_time=bool((starts >= EPOCH_TIME_FROM_NS).all()),
        # the same build and selection give the same recording id (the viewer merges their data)
        recording_id=str(uuid.UUID(bytes=digest.digest()[:16], version=4)),
    )
